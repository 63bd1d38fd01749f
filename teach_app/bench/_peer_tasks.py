"""The tasks of ``teach-app bench peers``, each giving every peer the same demonstrations.

Each task returns ``{method: {measure: value}}`` (lengths in the data's units: mm for LASA,
m elsewhere; times in s). Generated data come from :mod:`teach_app.bench._synthetic`
(dt = 0.01 s, metres); the LASA protocol is the one of ``teach-app bench lasa``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.spatial import cKDTree

from teach_app.bench import _lasa
from teach_app.bench._peers import METHODS, LibraryDMP, LibraryProMP, OwnDMP, build_peers, positions
from teach_app.bench._synthetic import DT, alternatives, reaching, two_landmarks
from teach_app.bench.lasa import FAIL_UNITS, until_rest
from teach_app.model import HMM, PAPER, Reproducer, TaskFrame, dtw_distance, resample, select_n_states

#: Reproductions run this long on LASA (1.5 demonstration durations, as ``bench lasa``).
LASA_STEPS = 150
#: Push sizes (m), at these fractions of the mean demonstration's duration.
PUSH_SIZES = (0.02, 0.05, 0.10)
PUSH_AT = (0.3, 0.45, 0.6)
#: "Back on the demonstrated path": within this distance (m) of a demonstration, for good.
BACK_WITHIN = 0.01
#: A start this far (m) from every demonstrated position is outside the demonstrations.
OUTSIDE = 0.05
REACHED = 0.02       # an end within this (m) of the goal reached it
VARIANT_WITHIN = 0.1  # a path within this (m) of a variant's via point took that variant
VIA_WITHIN = 0.03     # ... and passed its via point (the criterion of ``bench fidelity``)


def fit_by_bic(demos: Sequence[np.ndarray]) -> HMM:
    """K by the paper's BIC over 2..12 (the teaching page's default choice of K until issue 13)."""
    return select_n_states(demos, range(2, 13), criterion="bic")[0]


# -- LASA ------------------------------------------------------------------------------------

def lasa_shape(path, name: str, n_states: int | None) -> dict[str, dict]:
    """One LASA shape: per method the median DTW (own horizon, until rest, 100 samples), the
    worst final error at its own horizon and after :data:`LASA_STEPS` steps, and the floor."""
    demos = [_lasa.downsample(d, 100) for d in _lasa.load_shape(path, name)]
    train, test = demos[:4], demos[4:]
    data, dt = [d.data for d in train], train[0].dt
    model = HMM(n_states).fit(data) if n_states else fit_by_bic(data)
    floor = float(np.median([min(dtw_distance(t.pos, d.pos) for d in train) for t in test]))
    starts = np.stack([t.pos[0] for t in test])
    out = {}
    for method, peer in build_peers(data, dt, model).items():
        x = peer.rollout(starts, LASA_STEPS)
        own = x[:, : (peer.horizon or LASA_STEPS) + 1]
        dx = np.gradient(own, dt, axis=1)
        part = [resample(until_rest(a, da), 100) for a, da in zip(own, dx)]
        out[method] = {"shape": name, "K": model.n_states, "floor": floor,
                       "dtw": float(np.median([dtw_distance(p, t.pos) for p, t in zip(part, test)])),
                       "final": float(np.linalg.norm(own[:, -1], axis=1).max()),
                       "final 1.5T": float(np.linalg.norm(x[:, -1], axis=1).max()),
                       "finite": bool(np.all(np.isfinite(x)))}
    return out


def lasa_summary(rows: dict[str, list[dict]]) -> dict[str, dict]:
    """Failed shapes (end further than 5 mm at the method's own horizon, or not finite; and
    after 1.5 durations), median DTW, and its ratio to the median floor."""
    out = {}
    for method, shapes in rows.items():
        dtw, floor = np.median([r["dtw"] for r in shapes]), np.median([r["floor"] for r in shapes])
        out[method] = {
            "failed": int(sum(r["final"] > FAIL_UNITS or not r["finite"] for r in shapes)),
            "failed at 1.5T": int(sum(r["final 1.5T"] > FAIL_UNITS or not r["finite"] for r in shapes)),
            "median dtw": float(dtw), "dtw / floor": float(dtw / floor)}
    return out


# -- generated data --------------------------------------------------------------------------

class _Path:
    """Distance to the demonstrated paths (every demonstration, densified 4x)."""

    def __init__(self, demos: Sequence[np.ndarray]) -> None:
        self.tree = cKDTree(np.concatenate([resample(p, 4 * len(p)) for p in positions(demos)]))

    def distance(self, x: np.ndarray) -> np.ndarray:
        return self.tree.query(x.reshape(-1, x.shape[-1]))[0].reshape(x.shape[:-1])


def _length(x: np.ndarray, skip: np.ndarray | None = None) -> np.ndarray:
    """Path lengths ``(B,)`` of ``x (B, T, P)``; ``skip (B,)`` drops the step into that sample
    (the push's own jump is not travelled by the controller)."""
    seg = np.linalg.norm(np.diff(x, axis=1), axis=2)
    if skip is not None:
        seg[np.arange(len(x)), skip - 1] = 0.0
    return seg.sum(1)


def recovery(dist: np.ndarray, at: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Seconds from the push (step ``at (B,)``) until ``dist (B, T)`` is first below
    :data:`BACK_WITHIN`, and until it stays below to the end; ``inf`` where it never is."""
    n = dist.shape[1]
    after = np.arange(n) >= at[:, None]
    on = (dist < BACK_WITHIN) & after
    first = np.where(on.any(1), (np.argmax(on, axis=1) - at) * dt, np.inf)
    off = ~on & after
    back = np.where(off.any(1), n - np.argmax(off[:, ::-1], axis=1), at)
    return first, np.where(back >= n, np.inf, (back - at) * dt)


def push_cases(demos: Sequence[np.ndarray], sizes: Sequence[float] = PUSH_SIZES, fractions: Sequence[float] = PUSH_AT,
               n_starts: int | None = None) -> tuple[np.ndarray, dict[float, tuple[np.ndarray, np.ndarray]]]:
    """Starts (the first ``n_starts`` demonstrations', default all) and, per size, push steps
    ``(B,)`` and displacements ``(B, P)``: at each fraction of the mean duration, across the
    mean path (both sides)."""
    mean = np.mean([resample(p, 200) for p in positions(demos)], axis=0)
    n_mean = np.mean([len(d) for d in demos])
    starts, steps, dirs = [], [], []
    for d in positions(demos)[:n_starts]:
        for f in fractions:
            tangent = np.gradient(mean, axis=0)[int(f * 199)]
            normal = np.array([-tangent[1], tangent[0]]) / np.linalg.norm(tangent)
            for side in (1.0, -1.0):
                starts.append(d[0])
                steps.append(int(round(f * n_mean)))
                dirs.append(side * normal)
    steps, dirs = np.array(steps), np.array(dirs)
    return np.array(starts), {s: (steps, s * dirs) for s in sizes}


def pushes(demos: Sequence[np.ndarray] | None = None, sizes: Sequence[float] = PUSH_SIZES, *,
           model: HMM | None = None, n_starts: int | None = None) -> dict[str, dict]:
    """Pushes across the path mid-motion on the reaching task: per method and size, the median
    and worst final error (m); the median time (s) until first back within :data:`BACK_WITHIN`
    of a demonstration (the recovery) and until it stays there (settled), with the number of
    cases never back / never settled; the median extra path length (m) against the unpushed
    reproduction from the same start (the push's own jump not counted). ``demos`` default to
    ``reaching(4, seed=11)`` (the push of ``bench fidelity``), ``model`` to K by BIC on them."""
    demos = reaching(4, seed=11) if demos is None else demos
    model = fit_by_bic(demos) if model is None else model
    path = _Path(demos)
    goal = np.mean([p[-1] for p in positions(demos)], axis=0)
    n_steps = 2 * int(np.mean([len(d) for d in demos]))
    starts, cases = push_cases(demos, sizes, n_starts=n_starts)
    out = {}
    for method, peer in build_peers(demos, DT, model).items():
        clean = peer.rollout(starts, n_steps)
        row = {"K": model.n_states, "no push: final": float(np.median(np.linalg.norm(clean[:, -1] - goal, axis=1)))}
        for size, (at, push) in cases.items():
            table = {int(t): np.where((at == t)[:, None], push, 0.0) for t in np.unique(at)}
            x = peer.rollout(starts, n_steps, perturb=table)
            final = np.linalg.norm(x[:, -1] - goal, axis=1)
            first, settled = recovery(path.distance(x), at, DT)
            extra = _length(x, at) - _length(clean)
            key = f"{100 * size:g} cm"
            row.update({f"{key}: final": float(np.median(final)), f"{key}: final worst": float(final.max()),
                        f"{key}: recovery": float(np.median(first)), f"{key}: never back": int(np.sum(np.isinf(first))),
                        f"{key}: settled": float(np.median(settled)),
                        f"{key}: never settled": int(np.sum(np.isinf(settled))),
                        f"{key}: extra path": float(np.median(extra)), "cases": len(x)})
        out[method] = row
    return out


def outside_starts(demos: Sequence[np.ndarray] | None = None, radii: Sequence[float] = (0.1, 0.2), *,
                   model: HMM | None = None) -> dict[str, dict]:
    """Starts 10-20 cm from the mean start, kept where at least :data:`OUTSIDE` from every
    demonstrated position: per method the median and worst final error (m), the number
    reaching the goal within :data:`REACHED`, and the median path length over the mean
    demonstration's (``demos`` and ``model`` as for :func:`pushes`)."""
    demos = reaching(4, seed=11) if demos is None else demos
    model = fit_by_bic(demos) if model is None else model
    pos = positions(demos)
    goal, start = np.mean([p[-1] for p in pos], axis=0), np.mean([p[0] for p in pos], axis=0)
    angles = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    ring = np.concatenate([start + r * np.stack([np.cos(angles), np.sin(angles)], 1) for r in radii])
    starts = ring[_Path(demos).distance(ring) >= OUTSIDE]
    n_steps = 2 * int(np.mean([len(d) for d in demos]))
    demo_length = float(np.mean(_length(np.stack([resample(p, 200) for p in pos]))))
    out = {}
    for method, peer in build_peers(demos, DT, model).items():
        x = peer.rollout(starts, n_steps)
        final = np.linalg.norm(x[:, -1] - goal, axis=1)
        out[method] = {"starts": len(starts), "final": float(np.median(final)), "final worst": float(final.max()),
                       "reached": int(np.sum(final < REACHED)),
                       "path / demo": float(np.median(_length(x)) / demo_length)}
    return out


def motion_alternatives(seeds: Sequence[int] = (0, 1), n_starts: int = 8) -> dict[str, dict]:
    """Two unlabelled variants (up or down, by start region; via points 90 cm apart): per
    method the starts whose path took their own variant (passed its via point within
    :data:`VARIANT_WITHIN`), those that passed it within :data:`VIA_WITHIN`, those that took
    neither variant, and the median distance (m) by which the path misses the nearer via."""
    counts = {m: {"took": 0, "on via": 0, "neither": 0, "total": 0, "miss": []} for m in METHODS}
    for seed in seeds:
        data = alternatives(4, seed=seed)
        model = fit_by_bic(data.demos)
        rng = np.random.default_rng(3)
        starts = np.concatenate([data.starts[v] + rng.normal(0, 0.01, (n_starts, 2)) for v in (0, 1)])
        variant = np.repeat([0, 1], n_starts)
        for method, peer in build_peers(data.demos, DT, model).items():
            x = peer.rollout(starts, 300)
            to_via = np.linalg.norm(x[:, :, None] - data.vias[None, None], axis=3).min(1)   # (B, 2)
            own = to_via[np.arange(len(x)), variant]
            c = counts[method]
            c["took"] += int(np.sum(own < VARIANT_WITHIN))
            c["on via"] += int(np.sum(own < VIA_WITHIN))
            c["neither"] += int(np.sum(to_via.min(1) >= VARIANT_WITHIN))
            c["total"] += len(x)
            c["miss"] += list(to_via.min(1))
    return {m: {"took": c["took"], "on via": c["on via"], "neither": c["neither"], "total": c["total"],
                "nearer via missed by": float(np.median(c["miss"]))} for m, c in counts.items()}


def moved_landmark(n_layouts: int | None = None, n_steps: int = 400) -> dict[str, dict]:
    """Pass landmark A, end on landmark B, both moved to 10 layouts within the demonstrated
    range (the layouts of ``teach-app bench fidelity``): ours with one HMM per landmark frame
    (K = 12), the primitives learned in the world with their goal set to B (the ProMP also
    conditioned on it). Per method the worst and median end distance to B and the worst
    distance by which the path misses A (m), and how many layouts end within 2 cm of B."""
    from teach_app.bench.fidelity import landmark_cases

    data = two_landmarks(6, seed=0)
    models, cases, _ = landmark_cases()
    frames_models = models[12]
    world = data.world
    k = frames_models["A"].n_states
    time_peers = {"mp DMP": LibraryDMP(world, DT), "mp ProMP": LibraryProMP(world, DT), "our DMP": OwnDMP(world, DT, k)}
    ends, misses = {m: [] for m in METHODS}, {m: [] for m in METHODS}
    cases = cases[:n_layouts]
    for layout, x0 in cases:
        b, a = layout["B"][0], layout["A"][0]
        frames = {n: TaskFrame(*layout[n]) for n in "AB"}
        paths = {method: Reproducer(frames_models, pos_dims=[0, 1], vel_dims=[2, 3], dt=DT, frames=frames,
                                    **kwargs).rollout(x0, n_steps).x[None]
                 for method, kwargs in (("ours", {}), ("paper", PAPER))}
        paths.update({m: p.rollout(x0, n_steps, goal=b) for m, p in time_peers.items()})
        for method, x in paths.items():
            ends[method].append(float(np.linalg.norm(x[0, -1] - b)))
            misses[method].append(float(np.linalg.norm(x[0] - a, axis=1).min()))
    return {m: {"B worst": max(ends[m]), "B median": float(np.median(ends[m])), "A worst": max(misses[m]),
                "within 2 cm": int(np.sum(np.array(ends[m]) < 0.02)), "layouts": len(cases)} for m in METHODS}
