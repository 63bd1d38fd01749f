"""The goal attractor of a reproduction (``Reproducer(goal_attractor=True)``, the default with one model).

HMM-GMR has no convergence guarantee (docs/method.md section 3): the states where the
demonstrations end are turned, in proportion to how often they do, into a stable attractor on
where they ended, so a reproduction ends on the end of the chain its forward variable
follows (motion alternatives end in their own states, on their own goals). Computed once per
model; a control step sees only the blended per-state regressions.
"""

from __future__ import annotations

import numpy as np

from teach_app.model.gaussian import regression
from teach_app.model.hmm import HMM


def state_goals(model: HMM, pos: list[int], vel: list[int]) -> np.ndarray:
    """``(K, P)``: where each state's motion ends: ``HMM.ends`` (the demonstrations' last
    positions), or, for a model without them, the state's position given zero velocity,
    ``E[x | dx = 0]`` (the velocity regression's rest point)."""
    ends = getattr(model, "ends", None)
    if ends is not None:
        return np.asarray(ends)[:, pos]
    return regression(model.means, model.covs, vel, pos)[1]


def goal_attractor(model: HMM, pos: list[int], vel: list[int], a: np.ndarray, b: np.ndarray, cov: np.ndarray,
                   finals: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The states where the demonstrations end made to attract to the goal.

    HMM-GMR has no convergence guarantee: a final state's regression may leave the goal, or
    settle beside it. Its linear system is blended, by how often the demonstrations end there
    (``finals`` over their largest), into ``dx = (g - x) / tau`` with ``g`` the state's goal
    (:func:`state_goals`) and ``tau`` the time the state's mean speed (at least a fifth of the
    fastest state's) takes from its centre to the goal (at least two steps): at the centre the
    pull matches the demonstrated speed. Its position target moves to ``g`` alike. The pull is
    only as certain as the goal: its velocity covariance is ``Sigma_x / tau^2``, so when
    landmark frames are fused, the frame in which the demonstrations ended consistently decides
    where to stop. Returns the blended ``a (K, P, P)``, ``b (K, P)``, ``cov (K, P, P)`` and the
    position targets ``(K, P)``.
    """
    mu_x, mu_dx = model.means[:, pos], model.means[:, vel]
    goal = state_goals(model, pos, vel)
    speed = np.linalg.norm(mu_dx, axis=1)
    speed = np.maximum(speed, 0.2 * speed.max() + 1e-300)
    tau = np.maximum(np.linalg.norm(mu_x - goal, axis=1) / speed, 2.0 * dt)
    weight = finals / finals.max()
    p = a.shape[1]
    pull = -np.eye(p)[None] / tau[:, None, None]
    cov_x = model.covs[:, pos][:, :, pos]
    a = (1 - weight)[:, None, None] * a + weight[:, None, None] * pull
    b = (1 - weight)[:, None] * b + weight[:, None] * goal / tau[:, None]
    cov = (1 - weight)[:, None, None] * cov + weight[:, None, None] * cov_x / tau[:, None, None] ** 2
    target = (1 - weight)[:, None] * mu_x + weight[:, None] * goal
    return a, b, cov, target
