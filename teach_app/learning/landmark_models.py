"""Landmark frames fused by one task-parameterized HMM in the app: fit, store, rebuild, reproduce.

The app's default for a session whose landmark frames all constrain one effector
(docs/landmarks.md: TP-HMM, K = 10, LQR tracking: 100 % of layouts inside the demonstrated range,
96.8 % at 1.5x, no runaway; one HMM per frame: 60 % and 40 %). The paper's fusion, one HMM per
frame, stays selectable as ``fusion="per-frame"``; a session with only the "world" frame learns
one plain HMM either way.

- :func:`tp_frames`: the frames' training data aligned on the demonstrations that every frame
  holds (a TP-HMM sees each demonstration from all frames at once), or why a TP-HMM does not
  apply;
- :func:`fit_tp`: one :class:`~teach_app.model.TPHMM` fit, stored as one
  :class:`~teach_app.session.ModelRecord` per frame (:mod:`teach_app.session.fusion`), as
  :class:`~teach_app.learning.fitting.FitResult` per frame;
- :func:`tp_model`: the TPHMM of such records (None for per-frame models);
- :func:`task_frames`: each frame's :class:`~teach_app.model.TaskFrame` for the landmarks' poses;
- :func:`reach_box` and :func:`demonstrated_region`: the region a reproduction must stay in;
- :func:`per_frame_goal` and :func:`judge`: what a reproduction is held to, and its verdict.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np

from teach_app.learning.training_data import WORLD, FrameData, rotation_vectors
from teach_app.model import TPHMM, Region, TaskFrame
from teach_app.model.guard import GOAL_TOLERANCE, MARGIN
from teach_app.model.selection import DEFAULT_CRITERION
from teach_app.poses import matrix_to_quat, quat_conjugate, quat_multiply, quat_to_matrix
from teach_app.session import ModelRecord, Session, demonstration_in_frame
from teach_app.session.fusion import FUSIONS, PER_FRAME, TP_HMM, check_fusion, fusion_of
from teach_app.session.model_settings import TP_DEFAULT_K

if TYPE_CHECKING:
    from teach_app.learning.fitting import FitResult
    from teach_app.robot import Rig

#: The fusion of landmark frames unless told otherwise (measured: docs/landmarks.md).
DEFAULT_FUSION = TP_HMM
#: K of a TP-HMM unless the person fixes it: K = 10 met every target of the landmark suite;
#: BIC picks 12 there, which leaves the region once at 2x, and costs 3.5 times the fit.
TP_STATES = 10
#: K tried when K is chosen by BIC (``criterion="bic"``), as ``teach-app bench landmarks`` measured it.
TP_CANDIDATES = (4, 6, 8, 10, 12)
#: Joint configurations sampled for the effector's reach box (:func:`reach_box`).
REACH_SAMPLES = 4000

__all__ = ["DEFAULT_FUSION", "FUSIONS", "PER_FRAME", "TP_HMM", "TP_STATES", "check_fusion_name",
           "demonstrated_region", "fit_tp", "is_tp", "judge", "per_frame_goal", "reach_box", "task_frames", "tp_frames",
           "tp_model"]


def check_fusion_name(name: Any) -> str:
    """``name`` if it is a fusion (:data:`FUSIONS`), else a ``ValueError`` saying which there are."""
    if name not in FUSIONS:
        raise ValueError(f"unknown fusion {name!r}: use 'tp-hmm' (one task-parameterized HMM over the landmark "
                         "frames, the default) or 'per-frame' (the paper's one HMM per frame)")
    return str(name)


def tp_frames(frames: Sequence[FrameData]) -> tuple[list[FrameData] | None, str | None]:
    """``(aligned, None)``: the landmark frames' data on the demonstrations every frame holds, in
    one order (each frame's notes say which were left out and why); or ``(None, reason)`` when
    there is nothing to fuse (the "world" frame, or one landmark: its HMM, K chosen as always) or
    one TP-HMM cannot learn them (frames of different effectors, e.g. two hands; no
    demonstration that recorded every landmark)."""
    frames = list(frames)
    if not frames or any(f.frame == WORLD for f in frames):
        return None, "no landmark frames: one HMM in the world"
    if len(frames) == 1:  # nothing to fuse: the frame's HMM, K chosen as for the world
        return None, "one landmark frame: one HMM in it"
    kinds = {(f.effector, len(f.pos_dims), f.orientation, float(f.dt)) for f in frames}
    if len(kinds) > 1:
        effectors = sorted({f.effector for f in frames})
        return None, (f"the landmark frames constrain different effectors ({', '.join(effectors)}) or differ in "
                      "their dimensions: one HMM per frame")
    common = [n for n in frames[0].names if all(n in f.names for f in frames)]
    if not common:
        return None, "no demonstration recorded every landmark: one HMM per frame"
    aligned = []
    for f in frames:
        left = [n for n in f.names if n not in common]
        notes = f.notes + [f"{n!r} left out: it did not record every landmark ({', '.join(g.frame for g in frames)})"
                           for n in left]
        aligned.append(replace(f, demos=[f.demos[f.names.index(n)] for n in common], names=list(common), notes=notes))
    return aligned, None


def fit_tp(frames: Sequence[FrameData], *, n_states: int | None = None, criterion: str | None = None,
           progress: Callable[[dict], None] | None = None, cancel: Callable[[], bool] | None = None,
           **hmm_options: Any) -> dict[str, FitResult]:
    """One TP-HMM on ``frames`` (aligned by :func:`tp_frames`); ``{frame: FitResult}`` holding
    each frame's record (or the fit's error in every frame).

    K: ``n_states`` if given; else with ``criterion="bic"`` (the paper's, asked for by name) the
    lowest BIC over :data:`TP_CANDIDATES`; else :data:`TP_STATES` (the other criteria of
    :mod:`teach_app.model.selection` choose K for one HMM per frame; a note says so).
    ``progress`` gets dicts as :func:`~teach_app.learning.fit_frames` sends; ``cancel()`` is
    polled at every EM iteration (raises ``FitCancelled``)."""
    from teach_app.learning.fitting import FitCancelled, FitResult

    by_bic = n_states is None and criterion == "bic"
    ks = list(TP_CANDIDATES) if by_bic else [TP_STATES if n_states is None else int(n_states)]
    names = [f.frame for f in frames]
    label = " + ".join(names)
    max_iter = max(int(hmm_options.get("max_iter", 100)), 1)
    first = frames[0]
    notes = [] if n_states is not None or criterion in (None, "bic", DEFAULT_CRITERION) else [
        f"K = {TP_STATES}, the task-parameterized default: the criterion {criterion!r} chooses K for one HMM per "
        "landmark frame (fusion 'per-frame')"]
    base = {"effector": first.effector, "pos_dims": list(first.pos_dims), "vel_dims": list(first.vel_dims),
            "dt": float(first.dt), "orientation": first.orientation,
            "chosen_by": "bic" if by_bic else TP_DEFAULT_K if n_states is None else "fixed", "criterion": "bic",
            "candidates": ks, "hmm": dict(hmm_options), "demonstrations": list(first.names),
            "n_samples": first.n_samples, "fusion": TP_HMM, "frames": names}

    def settings(f: FrameData, **more: Any) -> dict[str, Any]:
        reference = None if f.reference is None else np.asarray(f.reference, dtype=float).tolist()
        return {**base, "frame": f.frame, "reference": reference, "notes": [*f.notes, *notes], **more}

    def on_iteration(k: int, done: int, iteration: int, log_likelihood: float) -> None:
        if cancel is not None and cancel():
            raise FitCancelled
        if progress is not None:
            progress(dict(phase="bic" if by_bic else "em", frame=label, K=k, iteration=iteration,
                          log_likelihood=log_likelihood, fraction=min((done + iteration / max_iter) / len(ks), 1.0)))

    start = time.perf_counter()
    framed = {f.frame: f.demos for f in frames}
    fitted, bics, failed = {}, {}, {}
    for i, k in enumerate(ks):
        try:
            fitted[k] = TPHMM(k, **hmm_options).fit(framed, callback=lambda it, ll, k=k, i=i: on_iteration(k, i, it, ll))
            bics[k] = fitted[k].bic(framed)
        except ValueError as exc:
            failed[str(k)] = str(exc)
        if progress is not None:
            progress(dict(phase="bic" if by_bic else "em", frame=label, K=k, iteration=max_iter,
                          fraction=(i + 1) / len(ks), **({"bic": bics[k]} if k in bics else {"error": failed[str(k)]})))
    if not bics:
        reasons = "; ".join(f"K={k}: {m}" for k, m in failed.items())
        return {f.frame: FitResult(f.frame, error=f"no task-parameterized model could be fitted on frames {label} "
                                                  f"({reasons})", context=settings(f, failed=failed)) for f in frames}
    k = min(bics, key=bics.get)
    model = fitted[k]
    seconds = time.perf_counter() - start
    out = {}
    for j, f in enumerate(frames):
        record = ModelRecord(*(np.array(a, dtype=float) for a in (model.priors, model.trans, model.means[:, j],
                                                                  model.covs[:, j])),
                             settings(f, n_states=k, n_iter=int(model.n_iter_), converged=bool(model.converged_),
                                      failed=failed, bic={str(c): float(b) for c, b in bics.items()},
                                      log_likelihoods=list(model.log_likelihoods_), seconds=seconds),
                             np.array(model.finals, dtype=float), None,
                             *(np.array(a, dtype=float) for a in (model.goal_means[j], model.goal_covs[j])))
        out[f.frame] = FitResult(f.frame, record)
    return out


def is_tp(models: Mapping[str, FitResult]) -> bool:
    """True when ``models`` (frame -> fit result) are the frames of one TP-HMM."""
    return any(r.ok and fusion_of(r.learned) == TP_HMM for r in models.values())


def tp_model(models: Mapping[str, FitResult]) -> TPHMM | None:
    """The :class:`~teach_app.model.TPHMM` whose frames ``models`` hold (None: per-frame models).
    Raises ``ValueError`` (a :class:`~teach_app.session.SessionError`) naming the frame when the
    records disagree (:func:`teach_app.session.fusion.check_fusion`)."""
    if not is_tp(models):
        return None
    records = {f: r.record() for f, r in models.items()}
    check_fusion(records, only=True)
    frames = next(iter(records.values())).settings["frames"]
    first = records[frames[0]]
    stack = lambda key: np.stack([getattr(records[f], key) for f in frames])  # noqa: E731
    goal = {} if first.goal_mean is None else {"goal_means": stack("goal_mean"), "goal_covs": stack("goal_cov")}
    return TPHMM.from_params(first.priors, first.trans, np.swapaxes(stack("means"), 0, 1),
                             np.swapaxes(stack("covs"), 0, 1), frame_names=frames, finals=first.finals, **goal)


#: :func:`reach_box` per (robot, effector, samples): sampled once per process.
_REACH: dict[tuple[str, str, int], tuple[np.ndarray, np.ndarray]] = {}


def _reach(rig: Rig, effector: str, n_samples: int) -> tuple[np.ndarray, np.ndarray]:
    key = (rig.name, effector, n_samples)
    if key not in _REACH:
        rng = np.random.default_rng(0)
        lo, hi = (np.array([rig.joint_limits[j][i] for j in rig.joint_names]) for i in (0, 1))
        points = np.array([rig.fk(rig.q_dict(q))[effector][:3, 3] for q in rng.uniform(lo, hi, (n_samples, len(lo)))])
        _REACH[key] = points.min(0), points.max(0)
    return _REACH[key]


def reach_box(rig: Rig, effector: str, n_samples: int = REACH_SAMPLES) -> tuple[np.ndarray, np.ndarray]:
    """``(lo (3,), hi (3,))``: the box of ``effector``'s world positions over ``n_samples`` joint
    configurations drawn uniformly within the limits (seeded; once per robot and process). A
    box, so it holds points the arm cannot reach; the IK check of the reproduction says so."""
    lo, hi = _reach(rig, effector, n_samples)
    return lo.copy(), hi.copy()


def demonstrated_region(session: Session, rig: Rig, effector: str, names: Sequence[str],
                        poses: Mapping[str, np.ndarray], n_dims: int, margin: float = MARGIN,
                        start: np.ndarray | None = None) -> Region:
    """The region a reproduction stays in: the world positions of ``effector`` in the
    demonstrations ``names``, the landmarks' origins now (``poses``: frame -> ``(4, 4)``) and the
    ``start (3,)`` (a start off the demonstrations is no reason to stop), grown by ``margin``
    (m), cut to :func:`reach_box`. For an orientation model (``n_dims`` 6) the
    rotation-vector coordinates are bounded by +/- 2 pi only (rotation vectors stay within pi)."""
    wanted = set(names)
    demos = [d for d in session.enabled_demonstrations() if d.name in wanted and effector in d.poses]
    if not demos:
        raise ValueError("no demonstration left to bound the reproduction: record one, or fit the model again")
    positions = [demonstration_in_frame(d, effector)[:, :3] for d in demos]
    points = [m[:3, 3] for m in poses.values()] + ([] if start is None else [np.asarray(start, dtype=float)[:3]])
    region = Region.around(positions, margin, points)
    try:
        region = region.intersection(*reach_box(rig, effector))
    except ValueError:  # the demonstrations lie beyond the sampled box: keep theirs
        pass
    if n_dims == 3:
        return region
    extra = np.full(n_dims - 3, 2.0 * np.pi)
    return Region(np.concatenate([region.lo, -extra]), np.concatenate([region.hi, extra]), region.margin)


def task_frames(models: Mapping[str, FitResult], poses: Mapping[str, np.ndarray]
                ) -> tuple[dict[str, TaskFrame], np.ndarray | None]:
    """Each frame's :class:`TaskFrame` for a reproduction with the landmarks at ``poses``
    (frame -> ``(4, 4)`` world pose), and the base quaternion of the orientation coordinates
    (None for position models).

    Orientation models (P = 6) hold rotation vectors relative to ``q_landmark q_ref`` of their
    frame (:mod:`teach_app.learning.training_data`). All frames are expressed relative to the first
    frame's base ``C``: frame f's block is rotated by ``D = C^-1 q_landmark q_ref`` and shifted by
    ``log D`` (exact for one frame, first order in the rotation vector for the others).
    """
    p = len(next(iter(models.values())).settings["pos_dims"])
    if p == 3:
        return {f: TaskFrame(m[:3, 3], m[:3, :3]) for f, m in poses.items()}, None
    if p != 6:
        raise ValueError(f"playback needs position (P = 3) or position + orientation (P = 6) models, not P = {p}")
    bases = {f: quat_multiply(matrix_to_quat(poses[f][:3, :3]), np.asarray(r.settings["reference"], dtype=float))
             for f, r in models.items()}
    base = next(iter(bases.values()))
    frames = {}
    for f, m in poses.items():
        d = quat_multiply(quat_conjugate(base), bases[f])
        rotation = np.zeros((6, 6))
        rotation[:3, :3], rotation[3:, 3:] = m[:3, :3], quat_to_matrix(d)
        frames[f] = TaskFrame(np.concatenate([m[:3, 3], rotation_vectors(d[None], np.array([1.0, 0, 0, 0]))[0]]),
                              rotation)
    return frames, base


def per_frame_goal(models: Mapping[str, FitResult], frames: Mapping[str, TaskFrame]) -> tuple[str, np.ndarray] | None:
    """Where one HMM per frame should end for landmarks at ``frames``: ``(frame, position (3,))``,
    the end of the frame surest of it (the least spread of its final states' positions, e.g.
    the mouth's), carried to the world; None without finals. The paper's fusion has no goal of
    its own: this is what its reproduction is held to (:attr:`~teach_app.learning.reproduction.Played.problem`)."""
    best = None
    for name, result in models.items():
        record = result.record()
        if record.finals is None or not record.finals.sum() > 0:
            return None
        weight = record.finals / record.finals.sum()
        pos = list(result.settings["pos_dims"][:3])
        ends = record.ends if record.ends is not None else record.means
        spread = np.einsum("k,kij->ij", weight, record.covs[:, pos][:, :, pos])
        size = float(np.linalg.slogdet(spread)[1])
        if best is None or size < best[0]:
            best = (size, name, weight @ ends[:, pos])
    _, name, local = best
    frame = frames[name]
    return name, frame.rotation[:3, :3] @ local + frame.origin[:3]


def judge(end: np.ndarray, message: str | None, note: str | None, goal: tuple[str, np.ndarray] | None
          ) -> tuple[str | None, bool]:
    """``(message, failed)`` of a rollout ending at ``end (3,)`` (world, m): the guard's
    ``message`` (:mod:`teach_app.model.guard`), or for one HMM per frame held to its ``goal``
    (:func:`per_frame_goal`) a sentence when it ends more than the guard's 2 cm away; ``failed``
    unless all is well or the message is only the fused model's ``note`` (frames that disagree
    about a layout the reproduction still finishes)."""
    if message is None and goal is not None:  # the paper's fusion: no goal of the model's own
        miss = float(np.linalg.norm(end - goal[1]))
        if miss > GOAL_TOLERANCE:
            message = (f"ended {100 * miss:.1f} cm from where the demonstrations end relative to landmark "
                       f"{goal[0]!r} (more than {100 * GOAL_TOLERANCE:.0f} cm): one HMM per landmark frame cannot "
                       "bring the hand there for this layout; try the task-parameterized model")
    return message, message is not None and message != note
