"""How a session's landmark frames are fused, as its model records say.

Two fusions of landmark frames (docs/landmarks.md): ``"tp-hmm"``, one task-parameterized HMM
(one chain of K states, a Gaussian per state in every frame; ``teach_app.model.TPHMM``), and
``"per-frame"``, the paper's one HMM per frame. A session keeps one
:class:`~teach_app.session.data.ModelRecord` per frame in both cases, so every reader of a
frame's model (its ellipsoids at the landmark, its state graph) works unchanged; a TP-HMM's
record holds the model seen from that frame (``TPHMM.frame_model``: the shared ``priors``,
``trans`` and ``finals``, the frame's ``means (K, D)`` and ``covs (K, D, D)``), the frame's goal
``goal_mean (D,)``, ``goal_cov (D, D)`` and the settings ``"fusion": "tp-hmm"`` and ``"frames"``
(every frame of the model, in the order of its frame axis). Records without ``"fusion"`` (files
before it) are per-frame models.

:func:`check_fusion` checks that the records of one TP-HMM agree (raises :class:`SessionError`
naming the frame); a session is read without the model's modules, so this is array-level.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np

from teach_app.session.checks import SessionError

if TYPE_CHECKING:
    from teach_app.session.data import ModelRecord

#: The task-parameterized HMM (the default for landmark frames of one effector).
TP_HMM = "tp-hmm"
#: The paper's one HMM per landmark frame.
PER_FRAME = "per-frame"
#: The fusions a record's ``settings["fusion"]`` may name.
FUSIONS = (TP_HMM, PER_FRAME)


def fusion_of(record: ModelRecord) -> str:
    """The fusion a stored record belongs to (:data:`PER_FRAME` when it does not say)."""
    return TP_HMM if record.settings.get("fusion") == TP_HMM else PER_FRAME


def checked_goal(mean: Any, cov: Any, n_dims: int, where: str) -> tuple[np.ndarray, np.ndarray]:
    """A frame's goal ``mean (D,)``, ``cov (D, D)`` as float64 copies: both given, finite, the
    covariance symmetric positive definite (raises SessionError)."""
    from teach_app.model.hmm import check_params  # the session package opens without scipy

    if mean is None or cov is None:
        have, lack = ("goal_mean", "goal_cov") if cov is None else ("goal_cov", "goal_mean")
        raise SessionError(f"{where} has {have!r} without {lack!r}: store both or neither.")
    if np.shape(mean) != (n_dims,) or np.shape(cov) != (n_dims, n_dims):
        raise SessionError(f"{where} 'goal_mean' {np.shape(mean)} and 'goal_cov' {np.shape(cov)} must have "
                           f"shapes ({n_dims},) and ({n_dims}, {n_dims}) for its D={n_dims} dimensions.")
    try:  # checked as the mean and covariance of one "state"
        _, _, means, covs, _ = check_params(np.ones(1), np.ones((1, 1)), np.reshape(mean, (1, -1)),
                                            np.reshape(cov, (1, n_dims, n_dims)),
                                            label=lambda n: f"{where} {'goal_' + n[:-1]!r}")
    except ValueError as exc:
        raise SessionError(f"{exc}.") from None
    return means[0], covs[0]


def check_fusion(models: Mapping[str, ModelRecord], *, only: bool = False) -> None:
    """Raise :class:`SessionError` unless the TP-HMM records among ``models`` (checked
    records, frame -> record) form one model: every frame it lists has a record that says
    ``"tp-hmm"`` with the same frame list, the same K and D, identical priors, transitions and
    finals, and all or none hold a goal; with ``only``, also no other model beside them (what a
    reproduction needs; a file may hold a stale one, which the next fit removes)."""
    tp = {f: r for f, r in models.items() if fusion_of(r) == TP_HMM}
    if not tp:
        return
    first_frame, first = next(iter(tp.items()))
    frames = first.settings.get("frames")
    if not isinstance(frames, list) or not frames:
        raise SessionError(f"model {first_frame!r} says 'fusion': 'tp-hmm' but its 'settings' have no "
                           "'frames' (the model's frames, in order): fit the model again.")
    for frame in models if only else ():
        if frame not in frames:
            raise SessionError(f"model {frame!r} is not one of the frames {frames} of the task-parameterized "
                               "model beside it: fit the models again.")
    for frame in frames:
        record = models.get(frame)
        if record is None:
            raise SessionError(f"model {frame!r} of the task-parameterized model (frames {frames}) is missing: "
                               "fit the models again.")
        where = f"model {frame!r}"
        if fusion_of(record) != TP_HMM or record.settings.get("frames") != frames:
            raise SessionError(f"{where} does not say it is a frame of the task-parameterized model with frames "
                               f"{frames} ('fusion' and 'frames' in its 'settings'): fit the models again.")
        if record.means.shape != first.means.shape:
            raise SessionError(f"{where} 'means' has shape {record.means.shape} but model {first_frame!r}'s has "
                               f"{first.means.shape}: the frames of one task-parameterized model share K and D.")
        for key in ("priors", "trans", "finals"):
            mine, theirs = getattr(record, key), getattr(first, key)
            if (mine is None) != (theirs is None) or (mine is not None and not np.array_equal(mine, theirs)):
                raise SessionError(f"{where} {key!r} differs from model {first_frame!r}'s: the frames of one "
                                   "task-parameterized model share their states' priors, transitions and finals.")
        if (record.goal_mean is None) != (first.goal_mean is None):
            raise SessionError(f"{where} {'lacks' if record.goal_mean is None else 'has'} a goal ('goal_mean', "
                               f"'goal_cov') where model {first_frame!r} {'has' if first.goal_mean is not None else 'has none'}"
                               ": all frames of a task-parameterized model hold one, or none does.")
