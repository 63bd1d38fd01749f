"""Experiment 1 of the paper: two stroke alternatives in one HMM, chosen by the start point.

``teach-app experiment strokes [--out DIR] [--quick]``: the scripted teacher demonstrates 4
topspin and 4 drive strokes in random order (no labels); one HMM over racket position and
orientation relative to the ball (``training_data(orientation=True)``), K by the default
criterion (:mod:`teach_app.model.selection`), fitted with
the app's own :func:`teach_app.learning.fitting.fit_session`. Then reproductions from new random starts
near the two start regions, through :class:`teach_app.model.Reproducer` and the WAM's IK.

Measured: the Table I analogue (racket position and velocity at the impact, i.e. where it
passes closest to the ball), which reproductions follow the chain of states of their start
region's stroke, whether the two chains share a transition above 0.1, and the poles of every
state under the basic and the extended controller.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from teach_app.experiments.common import fit_models, format_table, mean_std, pm, track
from teach_app.experiments.strokes_scene import (BALL, EFFECTOR, STROKES, StrokeStyle, build_session, racket_reference,
                                                 start_pose, stroke_path)
from teach_app.robot import load_rig
from teach_app.model import CANDIDATES, HMM, PAPER, Reproducer, basic_poles, extended_poles
from teach_app.model.analysis import MIN_EXIT, discrete_matrices, exit_probabilities, state_systems
from teach_app.poses import matrix_to_quat, quat_to_matrix
from teach_app.recording import estimate_velocity
from teach_app.learning.training_data import FrameData, frame_data, orientations, rotation_vectors

#: Reproducer options measured: the defaults (whatever they are), the previous defaults (no
#: start offset, emission weight 0.03), and the paper's exact form.
VARIANTS = {"default": {}, "no start offset": {"start_offset": False, "emission_weight": 0.03}, "paper": dict(PAPER)}
#: A transition above this (once its state is left) is an edge of the state graph (Fig. 5).
EDGE = MIN_EXIT
#: How the app's fit learns the strokes (with the config's candidates): K by the default
#: criterion in the ball frame, position and orientation.
FIT = {"n_states": None, "orientation": True}


@dataclass
class StrokesConfig:
    n_per_stroke: int = 4
    n_reproductions: int = 10
    candidates: tuple[int, ...] = CANDIDATES
    seed: int = 7
    #: Also measured: starts spread wider than the demonstrations' (metres, radians).
    wide_starts: tuple[float, float] = (0.025, 0.05)

    @classmethod
    def quick(cls) -> StrokesConfig:
        return cls(n_per_stroke=2, n_reproductions=4, candidates=(4, 6, 8))


def state_kinds(model: HMM, data: FrameData, kinds: list[str]) -> list[str]:
    """The stroke each state belongs to: the kind whose demonstrations spend most time in it."""
    names = [s.name for s in STROKES]
    mass = np.zeros((len(names), model.n_states))
    for gamma, kind in zip(model.posteriors(data.demos), kinds):
        mass[names.index(kind)] += gamma.sum(0)
    return [names[i] for i in mass.argmax(0)]


def chain_check(model: HMM, per_state: list[str]) -> dict:
    """The largest transition between states of different strokes (both ways), as the state
    graph weighs it (the probability of going there once a state is left,
    :func:`~teach_app.model.analysis.exit_probabilities`): at most :data:`EDGE` means the two
    chains share no edge of the state graph."""
    kind = np.array(per_state)
    cross = kind[:, None] != kind[None, :]
    exits = exit_probabilities(model.trans)
    top = float(exits[cross].max()) if cross.any() else 0.0
    chain = (~cross) & ~np.eye(len(kind), dtype=bool)
    return {"states": {s.name: [int(i) for i in np.flatnonzero(kind == s.name)] for s in STROKES},
            "max_cross_transition": top, "max_cross_a_ij": float(model.trans[cross].max()) if cross.any() else 0.0,
            "separate": top <= EDGE,
            "edges_within_chains": int((exits[chain] > EDGE).sum())}


def impact(x: np.ndarray, dx: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Racket position and velocity ``(3,)`` where it passes closest to the ball (origin)."""
    i = int(np.argmin(np.linalg.norm(x[:, :3], axis=1)))
    return x[i, :3], dx[i, :3], i


def reproduction_starts(rig, n: int, seed: int, spread: tuple[float, float] | None = None
                        ) -> tuple[list[str], np.ndarray]:
    """``n`` start poses ``(n, 4, 4)`` near the two start regions, alternating kinds in random
    order: where a new demonstration of that stroke would start (a fresh
    :meth:`StrokeStyle.draw`: amplitude, start offset, aim and face tilt as a person varies
    them), or with ``spread = (metres, radians)`` the stroke's nominal start moved by that
    much (std per axis) and its face tilted by that much."""
    rng = np.random.default_rng(seed)
    ball = rig.landmarks[BALL].pose
    reference = racket_reference(rig)
    kinds = [STROKES[i % len(STROKES)] for i in rng.permutation(n)]
    if spread is None:
        poses = [stroke_path(k, StrokeStyle.draw(rng), ball, reference)(np.zeros(1))[0] for k in kinds]
    else:
        poses = [start_pose(k, ball, reference, rng.normal(0.0, spread[0], 3), rng.normal(0.0, spread[1]))
                 for k in kinds]
    return [k.name for k in kinds], np.stack(poses)


def _to_model(poses: np.ndarray, ball: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """``(N, 6)`` ball-frame positions and rotation vectors of world racket poses ``(N, 4, 4)``."""
    local = np.linalg.inv(ball) @ poses
    return np.hstack([local[:, :3, 3], rotation_vectors(matrix_to_quat(local[:, :3, :3]), reference)])


def _to_world(x: np.ndarray, ball: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """World racket poses ``(N, 4, 4)`` of model states ``x (N, 6)`` (inverse of :func:`_to_model`)."""
    out = np.repeat(np.eye(4)[None], len(x), axis=0)
    out[:, :3, 3] = x[:, :3]
    out[:, :3, :3] = quat_to_matrix(orientations(x[:, 3:], reference))
    return ball @ out


def reproduce(model: HMM, data: FrameData, starts: np.ndarray, rig, n_steps: int, **options) -> dict:
    """Reproductions from world start poses ``starts (B, 4, 4)`` (reached by IK first): the
    rollout in the ball frame, played through the IK; returns the reached ball-frame states
    (list of ``(T, 6)``), their velocities, the forward variables ``h (B, T, K)`` and the IK's
    worst position error."""
    ball = rig.landmarks[BALL].pose
    reached_starts = []
    for pose in starts:
        rig.reset(rig.ready_q)
        reached_starts.append(rig.solve({EFFECTOR: pose}, restarts=4).poses[EFFECTOR])
    x0 = _to_model(np.stack(reached_starts), ball, data.reference)
    reproducer = Reproducer(model, pos_dims=data.pos_dims, vel_dims=data.vel_dims, dt=data.dt, **options)
    rollout = reproducer.rollout(x0, n_steps)
    states, vels, worst = [], [], 0.0
    for b in range(len(starts)):
        rig.reset(rig.ready_q)
        reached, _, err = track(rig, EFFECTOR, _to_world(rollout.x[b], ball, data.reference))
        x = _to_model(reached, ball, data.reference)
        states.append(x)
        vels.append(estimate_velocity(x, data.dt))
        worst = max(worst, err)
    return {"x": states, "dx": vels, "h": rollout.h, "ik_error": worst, "kp_max": reproducer.kp_max,
            "kv": reproducer.kv, "rollout": rollout, "position_target": reproducer.position_target}


def evaluate(model: HMM, data: FrameData, per_state: list[str], cfg: StrokesConfig, rig, *,
             spread: tuple[float, float] | None = None, **options) -> dict:
    """Reproductions of one controller variant: choices, impacts, per-stroke summaries.
    ``per_state``: the stroke of each state (:func:`state_kinds`)."""
    start_kinds, starts = reproduction_starts(rig, cfg.n_reproductions, cfg.seed + 100, spread)
    n_steps = int(1.3 * max(len(d) for d in data.demos))
    rep = reproduce(model, data, starts, rig, n_steps, **options)
    names = [s.name for s in STROKES]
    state_kind = np.array([names.index(k) for k in per_state])
    chosen = []
    for h in rep["h"]:
        share = np.array([h[:, state_kind == i].sum() for i in range(len(names))])
        chosen.append(names[int(share.argmax())])
    impacts = [impact(x, dx) for x, dx in zip(rep["x"], rep["dx"])]
    return {"start_kinds": start_kinds, "chosen": chosen,
            "correct_choices": int(sum(a == b for a, b in zip(start_kinds, chosen))),
            "impacts": impacts, "ik_error": rep["ik_error"], "kp_max": rep["kp_max"], "kv": rep["kv"],
            "position_target": rep["position_target"],
            "x": rep["x"], "rollout": rep["rollout"]}


def impact_table(data: FrameData, kinds: list[str], ev: dict) -> dict:
    """Per stroke kind: demonstrations' and reproductions' impact position (m, ball frame) and
    velocity (m/s), mean and std; ``within_one_std`` per velocity axis; miss distance."""
    demo_impacts = [impact(d[:, :6], d[:, 6:]) for d in data.demos]
    out = {}
    for stroke in STROKES:
        demos = [im for im, k in zip(demo_impacts, kinds) if k == stroke.name]
        reps = [im for im, k in zip(ev["impacts"], ev["start_kinds"]) if k == stroke.name]
        entry = {"demonstration": {"n": len(demos), "position": mean_std([d[0] for d in demos]),
                                   "velocity": mean_std([d[1] for d in demos])},
                 "reproduction": {"n": len(reps), "position": mean_std([r[0] for r in reps]) if reps else None,
                                  "velocity": mean_std([r[1] for r in reps]) if reps else None}}
        if reps:
            d_mean = np.array(entry["demonstration"]["velocity"]["mean"])
            d_std = np.array(entry["demonstration"]["velocity"]["std"])
            r_mean = np.array(entry["reproduction"]["velocity"]["mean"])
            entry["velocity_within_one_std"] = (np.abs(r_mean - d_mean) <= d_std).tolist()
            entry["reproduction"]["miss_distance"] = mean_std([[np.linalg.norm(r[0])] for r in reps])
        out[stroke.name] = entry
    return out


def table_text(impacts: dict) -> str:
    """Table I analogue as text: position (mm) and velocity (m/s) at impact, mean±std per axis."""
    rows = []
    for name, entry in impacts.items():
        for source in ("demonstration", "reproduction"):
            e = entry[source]
            if e["position"] is None:
                continue
            rows.append([name, source, e["n"], pm(e["position"]["mean"], e["position"]["std"], 1000),
                         pm(e["velocity"]["mean"], e["velocity"]["std"], 1, 2)])
    return format_table(["stroke", "source", "n", "position at impact x,y,z (mm)",
                         "velocity at impact x,y,z (m/s)"], rows)


def run(cfg: StrokesConfig) -> tuple[dict, dict]:
    """The whole experiment; returns ``(results, artefacts)`` (artefacts: arrays for figures)."""
    session, kinds = build_session(cfg.n_per_stroke, seed=cfg.seed)
    fit = fit_models(session, "strokes", candidates=cfg.candidates, **FIT)[BALL]
    data = frame_data(session, BALL, orientation=True)
    model = fit.model()
    rig = load_rig("wam")
    per_state = state_kinds(model, data, kinds)
    variants = {name: evaluate(model, data, per_state, cfg, rig, **opts) for name, opts in VARIANTS.items()}
    tables = {name: impact_table(data, kinds, ev) for name, ev in variants.items()}
    main = variants["default"]
    wide = evaluate(model, data, per_state, cfg, rig, spread=cfg.wide_starts)
    results = {
        "experiment": "strokes", "demonstrations": len(kinds), "demonstration_kinds": kinds,
        "n_states": fit.n_states, "bic": {str(k): v for k, v in fit.bic.items()},
        "criterion": fit.settings.get("criterion", "bic"),
        "chains": chain_check(model, per_state),
        "reproductions": cfg.n_reproductions, "correct_choices": main["correct_choices"],
        "start_kinds": main["start_kinds"], "chosen": main["chosen"], "impact": tables["default"],
        "kp_max": main["kp_max"], "ik_max_error": main["ik_error"],
        "variants": {name: {"options": VARIANTS[name], "correct_choices": ev["correct_choices"],
                            "chosen": ev["chosen"], "impact": tables[name]}
                     for name, ev in variants.items()},
        "wide_starts": {"spread_m_rad": list(cfg.wide_starts), "correct_choices": wide["correct_choices"],
                        "impact": impact_table(data, kinds, wide)},
    }
    artefacts = {"session": session, "model": model, "data": data, "kinds": kinds, "per_state": per_state,
                 "variants": variants, **state_poles(model, data, variants["paper"], main)}
    results["poles"] = {
        "paper_kp_max": variants["paper"]["kp_max"], "default_kp_max": main["kp_max"],
        "default_position_target": main["position_target"],
        "basic_states_with_re_above_0": int((artefacts["basic_poles"].real > 1e-9).any(1).sum()),
        "extended_states_with_re_above_0": int((artefacts["extended_poles"].real > 1e-9).any(1).sum()),
        "discrete_max_modulus": float(np.abs(artefacts["discrete_poles"]).max())}
    return results, artefacts


def state_poles(model: HMM, data: FrameData, paper: dict, default: dict) -> dict[str, np.ndarray]:
    """Per-state poles ``(K, ...)``: the basic system (1/s, the paper's Fig. 1); the paper's
    extended controller at its ``kp_max`` (1/s, Fig. 2); and the default controller as it is
    integrated (semi-implicit Euler, discrete poles, stable inside the unit circle) at its
    ``kp_max``, with x_hat = E[x | dx] or, for ``position_target="mean"``, the state centre."""
    pos, vel = data.pos_dims, data.vel_dims
    m, _, m2, _ = state_systems(model.means, model.covs, pos, vel)
    if default["position_target"] == "mean":
        m2 = np.zeros_like(m2)  # x_hat does not depend on the velocity then
    phi = discrete_matrices(m, m2, default["kp_max"], kv=default["kv"], dt=data.dt)
    return {"basic_poles": basic_poles(model.means, model.covs, pos, vel),
            "extended_poles": extended_poles(model.means, model.covs, pos, vel, kp=paper["kp_max"], kv=paper["kv"]),
            "discrete_poles": np.linalg.eigvals(phi)}
