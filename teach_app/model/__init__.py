"""The paper's mathematics: numpy + scipy only (no files, threads or viser).

Public names: :class:`HMM`, :func:`select_n_states`, :func:`gmr`, :class:`TaskFrame`,
:class:`Reproducer` (and its :class:`Rollout`).
"""

from teach_app.model.control import Reproducer, Rollout
from teach_app.model.frames import TaskFrame
from teach_app.model.gmr import gmr
from teach_app.model.hmm import HMM
from teach_app.model.selection import select_n_states

__all__ = ["HMM", "Reproducer", "Rollout", "TaskFrame", "gmr", "select_n_states"]
