"""model.start_state: a start given by position only, completed with what the model expects."""

from __future__ import annotations

import numpy as np
import pytest

from teach_app.model import HMM, Reproducer, TaskFrame
from teach_app.model.start_state import MAX_SIGMAS, expected_start


def _reproducer(frames: dict | None = None) -> Reproducer:
    """Two states over [x, r, dx, dr]: the start state at x = 0 where r follows x (r = 0.5 x
    + 0.1, narrow around that as an orientation held still), and the end at x = 1, r = 0.6."""
    means = np.array([[0.0, 0.1, 0.5, 0.0], [1.0, 0.6, 0.0, 0.0]])
    cov = np.diag([0.01, 0.0, 0.01, 0.01])
    cov[0, 1] = cov[1, 0] = 0.5 * 0.01  # r = 0.5 x + 0.1 within the state ...
    cov[1, 1] = 0.25 * 0.01 + 1e-6      # ... with a residual of 1 mrad
    covs = np.stack([cov, np.diag([0.01, 1e-4, 0.01, 0.01])])
    hmm = HMM.from_params(np.array([1.0, 0.0]), np.array([[0.95, 0.05], [0.0, 1.0]]), means, covs,
                          finals=np.array([0.0, 1.0]))
    if frames is None:
        return Reproducer(hmm, pos_dims=[0, 1], vel_dims=[2, 3], dt=0.01)
    return Reproducer({"f": hmm}, pos_dims=[0, 1], vel_dims=[2, 3], dt=0.01, frames=frames)


def test_near_the_start_states_the_other_coordinates_follow_the_regression():
    rep = _reproducer()
    x = expected_start(rep, np.array([0.05]))
    assert x.shape == (2,) and x[0] == 0.05 and x[1] == pytest.approx(0.5 * 0.05 + 0.1, abs=1e-9)
    batch = expected_start(rep, np.array([[0.0], [0.1]]))
    assert batch.shape == (2, 2) and np.allclose(batch[:, 1], [0.1, 0.15])
    # Where only another state is near (10 standard deviations from the start state), that
    # state's coordinates: a start made of data that lie far apart is what goes wrong.
    assert expected_start(rep, np.array([1.0]))[1] == pytest.approx(0.6, abs=1e-6)


def test_a_far_start_is_not_extrapolated_beyond_the_states_spread():
    rep = _reproducer()
    far = expected_start(rep, np.array([-3.0]))  # 30 standard deviations before the start
    assert far[1] == pytest.approx(0.1 - 0.5 * MAX_SIGMAS * 0.1)


def test_the_landmark_frame_carries_the_model():
    moved = TaskFrame(np.array([2.0, 0.3]), np.eye(2))
    x = expected_start(_reproducer({"f": moved}), np.array([2.05]))
    assert x[1] == pytest.approx(0.3 + 0.5 * 0.05 + 0.1)


def test_a_whole_start_is_kept_and_a_bad_one_refused():
    rep = _reproducer()
    given = np.array([0.2, -0.4])
    out = expected_start(rep, given)
    assert np.array_equal(out, given) and out is not given
    with pytest.raises(ValueError, match="give 1 to 2 start coordinates"):
        expected_start(rep, np.zeros(3))
