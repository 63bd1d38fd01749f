"""Experiment 2 of the paper: feeding Robota, two landmarks, the plate's frame and the mouth's.

``teach-app experiment feeding [--out DIR] [--quick]``: the scripted teacher feeds Robota 4
times with the plate and Robota moved between the demonstrations; the app's
:func:`teach_app.learning.fitting.fit_session` learns its default model, one task-parameterized
HMM over both frames (docs/landmarks.md), and reproductions for new layouts go through the
app's own reproducer (:func:`teach_app.learning.reproduction.reproducer`: the states fused for
the layout, LQR tracking inside the region the demonstrations cover), played through HOAP-3's
IK. The paper's fusion is measured beside it: one HMM in each frame, K chosen by the default
criterion (and with the paper's 4 states per frame), their regressions fused at every step.

Measured per layout: the distance of the spoon to the plate at the scooping phase (closest
approach to the plate's centre in the first half of the motion) and to the mouth at the end
(last sample), for layouts inside the demonstrated range and, to show how it degrades,
for layouts from a box 2 and 3 times as large.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from teach_app.experiments.common import fit_models, format_table, track
from teach_app.experiments.feeding_scene import (EFFECTOR, LANDMARKS, Layout, build_session, demonstrated_range,
                                                 random_layout, waypoint_positions)
from teach_app.robot import load_rig
from teach_app.model import HMM, PAPER, Reproducer, TaskFrame
from teach_app.session import Session
from teach_app.learning import reproduction
from teach_app.learning.fitting import FitResult, fit_frames
from teach_app.learning.landmark_models import demonstrated_region, is_tp
from teach_app.learning.training_data import FrameData, training_data

#: What is measured: the app's default model and reproduction ("default"); the paper's one HMM
#: per frame with the Reproducer's defaults, with the gain following the best-explaining frame,
#: and in the paper's exact form (Reproducer options).
VARIANTS = {"default": None, "per-frame": {}, "frame_gain=min": {"frame_gain": "min"}, "paper": dict(PAPER)}
#: The issue's target: the spoon passes within this of the plate and ends within it of the mouth.
TARGET = 0.02
#: The paper's number of states per frame (measured beside the default choice of K).
N_STATES = 4
#: How the app's fit learns the feeding: its defaults (one TP-HMM over both frames, K = 10).
FIT: dict = {}
#: The paper's fusion, measured beside it: one HMM per frame, K by the default criterion.
PER_FRAME_FIT: dict = {"fusion": "per-frame"}


@dataclass
class FeedingConfig:
    n_demonstrations: int = 4
    n_layouts: int = 10
    outside_scales: tuple[float, ...] = (2.0, 3.0)
    n_outside: int = 5
    seed: int = 11

    @classmethod
    def quick(cls) -> FeedingConfig:
        return cls(n_layouts=3, outside_scales=(2.0,), n_outside=2)


def frames_of(poses: dict[str, np.ndarray]) -> dict[str, TaskFrame]:
    return {name: TaskFrame(poses[name][:3, 3], poses[name][:3, :3]) for name in LANDMARKS}


def app_reproducer(session: Session, fits: dict[str, FitResult], rig) -> Callable[[dict], Reproducer]:
    """The app's reproducer of ``fits`` for a layout's poses (frame -> ``(4, 4)``), as the page's
    Reproduce makes it: its default controller, inside the region the demonstrations cover."""
    def make(poses: dict[str, np.ndarray]) -> Reproducer:
        first = next(iter(fits.values())).settings
        region = demonstrated_region(session, rig, EFFECTOR, first["demonstrations"], poses, 3) \
            if is_tp(fits) else None
        return reproduction.reproducer(fits, frames_of(poses), None, region)
    return make


def reproduce_layouts(models: dict[str, HMM] | Callable[[dict], Reproducer], data: dict[str, FrameData],
                      layouts: list[Layout], rig, seed: int, **options) -> dict:
    """One reproduction per layout: start above the plate as the demonstrations did (moved by up
    to 1 cm), roll out (``models``: one HMM per frame, fused with Reproducer ``options``; or a
    function of the layout's poses giving the reproducer), play it through the IK. Returns per
    layout the reached spoon path ``(T, 3)`` and the two distances (m)."""
    rng = np.random.default_rng(seed)
    first = data[LANDMARKS[0]]
    n_steps = int(1.3 * max(len(d) for d in first.demos))
    out = {"paths": [], "plate_distances": [], "mouth_distances": [], "mouth_closest": [], "ik_error": 0.0,
           "layouts": [], "start_errors": []}
    for layout in layouts:
        poses = layout.poses(rig)
        _, points = waypoint_positions(poses, start=rng.uniform(-0.01, 0.01, 3))
        rig.reset(rig.ready_q)
        start = rig.solve({EFFECTOR: points[0]}, restarts=4)
        x0 = start.poses[EFFECTOR][:3, 3]
        reproducer = models(poses) if callable(models) else Reproducer(
            models, pos_dims=first.pos_dims, vel_dims=first.vel_dims, dt=first.dt, frames=frames_of(poses), **options)
        rollout = reproducer.rollout(x0, n_steps)
        reached, _, err = track(rig, EFFECTOR, rollout.x, start.q)
        spoon = reached[:, :3, 3]
        half = len(spoon) // 2
        plate, mouth = poses["plate"][:3, 3], poses["mouth"][:3, 3]
        out["paths"].append(spoon)
        out["plate_distances"].append(float(np.linalg.norm(spoon[:half] - plate, axis=1).min()))
        out["mouth_distances"].append(float(np.linalg.norm(spoon[-1] - mouth)))
        out["mouth_closest"].append(float(np.linalg.norm(spoon - mouth, axis=1).min()))
        out["ik_error"] = max(out["ik_error"], err)
        out["start_errors"].append(float(start.max_error))
        out["layouts"].append({k: list(v) for k, v in layout.offsets.items()})
    return out


def demonstration_distances(session: Session) -> dict[str, list[float]]:
    """The same two distances for the demonstrations themselves (the teacher's own accuracy)."""
    plate, mouth = [], []
    for demo in session.demonstrations:
        spoon = demo.poses[EFFECTOR][:, :3]
        half = len(spoon) // 2
        plate.append(float(np.linalg.norm(spoon[:half] - demo.landmarks["plate"][:3], axis=1).min()))
        mouth.append(float(np.linalg.norm(spoon[-1] - demo.landmarks["mouth"][:3])))
    return {"plate_distances": plate, "mouth_distances": mouth}


def summary(rep: dict) -> dict:
    p, m = np.array(rep["plate_distances"]), np.array(rep["mouth_distances"])
    return {"layouts": len(p), "plate_distances": p.tolist(), "mouth_distances": m.tolist(),
            "mouth_closest": rep["mouth_closest"], "plate_within_target": int((p <= TARGET).sum()),
            "mouth_within_target": int((m <= TARGET).sum()), "plate_max": float(p.max()), "mouth_max": float(m.max()),
            "layout_offsets": rep["layouts"]}


def table_text(results: dict) -> str:
    """Per layout: spoon-plate distance at the scoop and spoon-mouth distance at the end (cm)."""
    rows = []
    for i, (p, m) in enumerate(zip(results["plate_distances"], results["mouth_distances"])):
        rows.append([f"inside {i + 1}", f"{100 * p:.1f}", f"{100 * m:.1f}",
                     "yes" if p <= TARGET and m <= TARGET else "no"])
    for scale, entry in results["outside"].items():
        for i, (p, m) in enumerate(zip(entry["plate_distances"], entry["mouth_distances"])):
            rows.append([f"x{scale} range {i + 1}", f"{100 * p:.1f}", f"{100 * m:.1f}",
                         "yes" if p <= TARGET and m <= TARGET else "no"])
    return format_table(["layout", "plate at scoop (cm)", "mouth at end (cm)", "both within 2 cm"], rows)


def run(cfg: FeedingConfig) -> tuple[dict, dict]:
    """The whole experiment; returns ``(results, artefacts)`` (artefacts: arrays for figures)."""
    session = build_session(cfg.n_demonstrations, seed=cfg.seed)
    rig = load_rig("hoap3")
    per_frame = {frame: fit.model() for frame, fit in fit_frames(session, **PER_FRAME_FIT).items()}
    fits = fit_models(session, "feeding", **FIT)
    models = {frame: fit.model() for frame, fit in fits.items()}  # each frame's states (Fig. 6)
    data = {d.frame: d for d in training_data(session)}
    rng = np.random.default_rng(cfg.seed + 100)
    inside = [random_layout(rng) for _ in range(cfg.n_layouts)]
    outside = {s: [random_layout(rng, s) for _ in range(cfg.n_outside)] for s in cfg.outside_scales}
    variants = {}
    for name, opts in VARIANTS.items():
        how = app_reproducer(session, fits, rig) if opts is None else per_frame
        rep = reproduce_layouts(how, data, inside, rig, cfg.seed + 200, **(opts or {}))
        out = {s: reproduce_layouts(how, data, lays, rig, cfg.seed + 300, **(opts or {})) for s, lays in outside.items()}
        variants[name] = (rep, out)
    rep, out = variants["default"]
    paper_models = {frame: fit.model() for frame, fit in fit_frames(session, n_states=N_STATES,
                                                                     **PER_FRAME_FIT).items()}
    paper_k = reproduce_layouts(paper_models, data, inside, rig, cfg.seed + 200)
    lo, hi = demonstrated_range()
    results = {
        "experiment": "feeding", "demonstrations": len(session.demonstrations),
        "n_states": {frame: m.n_states for frame, m in models.items()},
        "fusion": next(iter(fits.values())).settings.get("fusion", "per-frame"),
        "per_frame_states": {frame: m.n_states for frame, m in per_frame.items()},
        "paper_states": {"n_states": N_STATES, **summary(paper_k)},
        "demonstrated_range": {name: {"lo": lo[k].tolist(), "hi": hi[k].tolist()} for k, name in enumerate(LANDMARKS)},
        "demonstration_distances": demonstration_distances(session),
        **summary(rep), "target": TARGET, "ik_max_error": rep["ik_error"],
        "outside": {str(s): summary(o) for s, o in out.items()},
        "variants": {name: {"options": VARIANTS[name] or {"fusion": "app default"}, **summary(r),
                            "outside": {str(s): summary(o) for s, o in o_.items()}}
                     for name, (r, o_) in variants.items()},
    }
    artefacts = {"session": session, "models": models, "data": data, "inside": inside, "variants": variants,
                 "rig": rig}
    return results, artefacts
