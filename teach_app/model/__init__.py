"""The paper's mathematics: numpy + scipy only (no files, threads or viser).

Encoding: :class:`HMM`, :class:`TPHMM` (task-parameterized: states shared by the landmark
frames), :func:`select_n_states`. Regression: :func:`gmr`. Reproduction: :class:`Reproducer`
(with :class:`TaskFrame` for landmarks, :class:`Region` against runaways). Analysis: per-state poles and
equilibria. Baseline: :class:`DMP`. Fidelity: the metrics of docs/method.md section 7.
"""

from teach_app.model.analysis import (StatePoles, basic_poles, discrete_extended_poles, equilibria,
                                      extended_poles, max_stable_kp, pole_table)
from teach_app.model.control import PAPER, Reproducer, Rollout
from teach_app.model.dmp import DMP, DMPRollout
from teach_app.model.frames import TaskFrame
from teach_app.model.gmr import gmr
from teach_app.model.guard import Region
from teach_app.model.hmm import HMM
from teach_app.model.metrics import (direction_error, dtw_distance, final_error, resample, rmse,
                                     swept_error_area, velocity_rmse)
from teach_app.model.selection import CANDIDATES, select_n_states
from teach_app.model.tp_hmm import TPHMM, demos_in_frames

__all__ = [
    "CANDIDATES", "DMP", "DMPRollout", "HMM", "PAPER", "Region", "Reproducer", "Rollout", "StatePoles", "TPHMM",
    "TaskFrame", "basic_poles", "demos_in_frames", "direction_error", "discrete_extended_poles", "dtw_distance",
    "equilibria", "extended_poles",
    "final_error", "gmr", "max_stable_kp", "pole_table", "resample", "rmse", "select_n_states",
    "swept_error_area", "velocity_rmse",
]
