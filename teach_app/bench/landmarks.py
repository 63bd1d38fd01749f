"""``teach-app bench landmarks``: landmarks moved inside and beyond the demonstrated range.

Data: the scenes of :mod:`teach_app.bench._landmark_scenes` (2-D: a via and an end landmark;
two vias and an end; 3-D: the feeding task), each with 4, 6 and 8 demonstrations of about 3 s
(two seeds per count), and the shipped session ``sessions/hoap3_feeding.h5`` (4 recorded
demonstrations, layouts of :mod:`teach_app.experiments.feeding_scene`). Test layouts: 10 per
data set and range, drawn inside the demonstrated range of every landmark's offsets and
angle, and from that range 1.5 and 2 times as large (the largest coordinate on the edge;
angles up to 30 degrees in the 2-D scenes). A reproduction starts where a new demonstration
would (the demonstrations' start jitter) and runs 1.5 times the longest demonstration.

Per option (one HMM per landmark frame fused by a product at every step, the paper's
method; or one task-parameterized HMM whose states are fused once per layout, reproduced by
LQR tracking or by the paper's controller) and range: how often the via landmark(s) are
passed within 2 cm and the end landmark reached within 2 cm, the worst distances, the
reproductions ending more than 5 cm from the end landmark, the guard's stops (the region:
the demonstrations and the current landmarks, grown by 5 cm), runaways (leaving the region
without the guard, or not at rest at the end, and no message), and fit times (selection
included, one core, CPU time).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, field

import numpy as np

from teach_app.bench import report
from teach_app.bench._landmark_scenes import SCENES, demonstrate, layout_offsets
from teach_app.model import HMM, Reproducer, TaskFrame, select_n_states
from teach_app.model.guard import MARGIN, REST_SPEED, Region, guard
from teach_app.model.tp_hmm import TPHMM, demos_in_frames

SCALES = (1.0, 1.5, 2.0)
N_LAYOUTS = 10
TARGET, FAR = 0.02, 0.05
#: Options measured: name -> (model kind, K or "bic", Reproducer options, model options). A
#: TP-HMM is reproduced by LQR tracking unless the options say otherwise (the Reproducer's
#: default for it); its reg defaults to teach_app.model.tp_hmm.REG.
OPTIONS: dict[str, tuple[str, int | str, dict, dict]] = {
    "per-frame HMMs, K by the default criterion (today's default)": ("frames", "default", {}, {}),
    "per-frame HMMs, K by BIC (the paper's)": ("frames", "bic", {}, {}),
    "per-frame HMMs, K=4": ("frames", 4, {}, {}),
    "TP-HMM K=10, paper's controller": ("tp", 10, {"controller": "extended", "start_offset": False}, {}),
    "TP-HMM K=6, LQR": ("tp", 6, {}, {}),
    "TP-HMM K=8, LQR": ("tp", 8, {}, {}),
    "TP-HMM K=10, LQR (proposed default)": ("tp", 10, {}, {}),
    "TP-HMM K=12, LQR": ("tp", 12, {}, {}),
    "TP-HMM K by BIC, LQR": ("tp", "bic", {}, {}),
    "TP-HMM K=10, LQR, reg 1e-3 (the HMM's)": ("tp", 10, {}, {"reg": 1e-3}),
    "TP-HMM K=10, LQR, reg 3e-5": ("tp", 10, {}, {"reg": 3e-5}),
    "TP-HMM K=10, LQR, tol 1e-4": ("tp", 10, {}, {"tol": 1e-4}),
    "TP-HMM K=10, LQR, bandwidth 5": ("tp", 10, {"lqr_bandwidth": 5.0}, {}),
    "TP-HMM K=10, LQR, bandwidth 12": ("tp", 10, {"lqr_bandwidth": 12.0}, {}),
    # The app's own path: teach_app.learning.fit_frames with its defaults, the session records
    # per frame, the model rebuilt from them (teach_app.learning.landmark_models.tp_model).
    "the app's default (fit_frames -> records -> model)": ("app", "default", {}, {}),
}
#: Candidates of a BIC selection: per frame as the app does; for the TP-HMM a coarser set
#: (each fit costs F frames' densities).
FRAME_CANDIDATES = range(1, 13)
TP_CANDIDATES = (4, 6, 8, 10, 12)


@dataclass
class Case:
    """One data set: demonstrations per frame and in the world, and test layouts per range
    (``{scale: [(frames, x0)]}``)."""

    family: str
    n_demos: int
    framed: dict[str, list[np.ndarray]]
    world: list[np.ndarray]
    pos: list[int]
    vel: list[int]
    dt: float
    vias: tuple[str, ...]
    end: str
    layouts: dict[float, list] = field(default_factory=dict)

    @property
    def n_steps(self) -> int:
        return int(1.5 * max(len(w) for w in self.world))


def generated_cases(n_demos: tuple[int, ...], seeds: tuple[int, ...], n_layouts: int) -> list[Case]:
    cases = []
    for scene in SCENES:
        p = scene.dim
        pos, vel = list(range(p)), list(range(p, 2 * p))
        for m in n_demos:
            for seed in seeds:
                demos = demonstrate(scene, m, seed=1000 * m + seed)
                case = Case(scene.name, m, demos_in_frames(demos.world, demos.poses, pos, vel),
                            [w[:, :p] for w in demos.world], pos, vel, 0.01, scene.vias, scene.end)
                rng = np.random.default_rng(7 + 1000 * m + seed)
                for scale in SCALES:
                    layouts = []
                    for _ in range(n_layouts):
                        frames = scene.layout(layout_offsets(demos, scale, rng))
                        layouts.append((frames, scene.path(frames, rng, 2)[0]))
                    case.layouts[scale] = layouts
                cases.append(case)
    return cases


def session_case(n_layouts: int) -> Case:
    """The shipped feeding session: its 4 recorded demonstrations and the feeding scene's layouts."""
    from teach_app.resources import SHIPPED_SESSIONS_DIR, require
    from teach_app.experiments.feeding_scene import random_layout, waypoint_positions
    from teach_app.kinematics import load_rig
    from teach_app.session import load_session
    from teach_app.learning.training_data import frame_data, training_data

    session = load_session(require(SHIPPED_SESSIONS_DIR / "hoap3_feeding.h5"))
    data = {d.frame: d for d in training_data(session)}
    first = next(iter(data.values()))
    world = frame_data(session, "world", effector=first.effector)
    case = Case("shipped feeding session", len(first.demos), {n: d.demos for n, d in data.items()},
                [w[:, first.pos_dims] for w in world.demos], first.pos_dims, first.vel_dims, first.dt,
                ("plate",), "mouth")
    rig = load_rig("hoap3")
    rng = np.random.default_rng(11)
    for scale in SCALES:
        layouts = []
        for _ in range(n_layouts):
            poses = random_layout(rng, scale).poses(rig)
            frames = {n: TaskFrame(p[:3, 3], p[:3, :3]) for n, p in poses.items()}
            layouts.append((frames, waypoint_positions(poses, start=rng.uniform(-0.01, 0.01, 3))[1][0]))
        case.layouts[scale] = layouts
    return case


def fit(option: tuple, case: Case):
    """The option's model for ``case`` and the CPU seconds its fit (selection included) took."""
    kind, k, _, options = option
    start = time.process_time()
    if kind == "frames" and k in ("default", "bic"):  # as the app chooses K per frame, or the paper
        criterion = {} if k == "default" else {"criterion": "bic"}
        model = {n: select_n_states(d, FRAME_CANDIDATES, dt=case.dt, **criterion, **options)[0]
                 for n, d in case.framed.items()}
    elif kind == "frames":
        model = {n: HMM(k, **options).fit(d) for n, d in case.framed.items()}
    elif kind == "app":
        from teach_app.learning.fitting import fit_frames
        from teach_app.learning.landmark_models import tp_model
        from teach_app.learning.training_data import FrameData

        names = [f"demonstration {i + 1}" for i in range(case.n_demos)]
        results = fit_frames([FrameData(n, d, case.pos, case.vel, case.dt, "hand", names=names)
                              for n, d in case.framed.items()], **options)
        if not all(r.ok for r in results.values()):
            raise RuntimeError(f"the app's fit failed on {case.family}: {[r.error for r in results.values()]}")
        model = tp_model(results) or {f: r.model() for f, r in results.items()}
    elif k == "bic":  # the lowest BIC over the candidates, as select_n_states does for an HMM
        model = min((TPHMM(c, **options).fit(case.framed) for c in TP_CANDIDATES), key=lambda m: m.bic(case.framed))
    else:
        model = TPHMM(k, **options).fit(case.framed)
    return model, time.process_time() - start


def reproduce(option: tuple, model, case: Case, frames: dict[str, TaskFrame], x0: np.ndarray) -> dict:
    """One reproduction, guarded and unguarded: the numbers of a row."""
    region = Region.around(case.world, MARGIN, [f.origin for f in frames.values()])
    rep = Reproducer(model, pos_dims=case.pos, vel_dims=case.vel, dt=case.dt, frames=frames, **option[2])
    raw = rep.rollout(x0, case.n_steps)
    # What Reproducer(region=region) returns, from the same rollout.
    goal, note = (None, None) if rep.fused is None else (rep.fused.goal_position, rep.fused.note)
    x, dx, verdict = guard(raw.x, raw.dx, region, goal, note=note)
    via = max(float(np.linalg.norm(x - frames[v].origin, axis=1).min()) for v in case.vias)
    end = float(np.linalg.norm(x[-1] - frames[case.end].origin))
    left = bool(np.any(~region.contains(raw.x)))
    at_rest = bool(np.linalg.norm(dx[-1]) <= REST_SPEED)
    return {"via": via, "end": end, "left": left, "stopped": verdict.stop_step is not None,
            "message": verdict.message, "runaway": (left or not at_rest) and verdict.message is None}


def summarise(results: list[dict]) -> dict:
    via = np.array([r["via"] for r in results])
    end = np.array([r["end"] for r in results])
    n = len(results)
    return {
        "layouts": n,
        "via & end < 2 cm %": 100.0 * np.mean((via < TARGET) & (end < TARGET)),
        "via < 2 cm %": 100.0 * np.mean(via < TARGET), "end < 2 cm %": 100.0 * np.mean(end < TARGET),
        "worst via cm": 100 * via.max(), "worst end cm": 100 * end.max(),
        "end > 5 cm": int(np.sum(end > FAR)), "left region unguarded": int(sum(r["left"] for r in results)),
        "guard stops": int(sum(r["stopped"] for r in results)), "runaways": int(sum(r["runaway"] for r in results)),
        "messages": int(sum(r["message"] is not None for r in results)),
    }


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="teach-app bench landmarks", description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one seed, 6 demonstrations, 4 layouts per range")
    parser.add_argument("--options", default=None, help="comma-separated indices of OPTIONS to run (default all)")
    parser.add_argument("--json", default=None, help="also write the JSON result to this file")
    args = parser.parse_args(argv)
    n_layouts = 4 if args.quick else N_LAYOUTS
    cases = generated_cases((6,) if args.quick else (4, 6, 8), (0,) if args.quick else (0, 1), n_layouts)
    cases.append(session_case(n_layouts))
    names = list(OPTIONS)
    if args.options:
        names = [names[int(i)] for i in args.options.split(",")]
    rows, per_family, fit_times = [], [], {}
    for name in names:
        option = OPTIONS[name]
        by_scale: dict[float, list[dict]] = {s: [] for s in SCALES}
        by_family: dict[tuple[str, float], list[dict]] = {}
        seconds, big = [], []
        for case in cases:
            model, s = fit(option, case)
            seconds.append(s)
            if case.n_demos == 8 and len(case.framed) == 2:
                big.append(s)
            for scale, layouts in case.layouts.items():
                results = [reproduce(option, model, case, frames, x0) for frames, x0 in layouts]
                by_scale[scale] += results
                by_family.setdefault((case.family, scale), []).extend(results)
        fit_times[name] = {"median s": float(np.median(seconds)), "max s": float(np.max(seconds)),
                           "8 demos x 3 s, 2 landmarks: max s": float(max(big)) if big else float("nan")}
        for scale in SCALES:
            rows.append({"option": name, "range": f"x{scale:g}", **summarise(by_scale[scale]),
                         "fit median s": fit_times[name]["median s"],
                         "fit 8x3s 2 landmarks max s": fit_times[name]["8 demos x 3 s, 2 landmarks: max s"]})
        for (family, scale), results in by_family.items():
            sm = summarise(results)
            per_family.append({"option": name, "family": family, "range": f"x{scale:g}",
                               "via & end < 2 cm %": sm["via & end < 2 cm %"], "worst via cm": sm["worst via cm"],
                               "worst end cm": sm["worst end cm"], "runaways": sm["runaways"],
                               "guard stops": sm["guard stops"]})
        print(f"done: {name}", flush=True)
    report("teach-app bench landmarks: per family", per_family)
    report("teach-app bench landmarks", rows, extra={"cases": len(cases), "margin m": MARGIN,
                                                     "fit_times": fit_times, "per_family": per_family},
           json_path=args.json)
    return 0
