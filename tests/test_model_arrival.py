"""A reproduction arrives and stops: teach_app.model.arrival."""

from __future__ import annotations

import numpy as np
import pytest

from teach_app.bench._synthetic import DT, reaching
from teach_app.model import HMM, Reproducer
from teach_app.model.arrival import end_states, reproduce_until_rest, rest_speed


@pytest.fixture(scope="module")
def reach():
    demos = reaching(4, seed=11)
    model = HMM(6).fit(demos)
    return demos, Reproducer(model, pos_dims=[0, 1], vel_dims=[2, 3], dt=DT)


def test_a_reproduction_ends_when_it_rests_at_the_learned_end(reach):
    demos, rep = reach
    goal = np.mean([d[-1, :2] for d in demos], 0)
    bound = 3 * max(len(d) for d in demos)
    arrival = reproduce_until_rest(rep, demos[0][0, :2], bound)
    assert arrival.at_rest and "came to rest" in arrival.message
    n = arrival.n_steps
    assert len(arrival.rollout.x) == n + 1 and n < 1.5 * len(demos[0])  # it stops, not at the bound
    assert np.linalg.norm(arrival.rollout.x[-1] - goal) < 0.02
    # The rollout it cuts is the plain one, step for step.
    full = rep.rollout(demos[0][0, :2], bound)
    np.testing.assert_allclose(arrival.rollout.x, full.x[:n + 1], atol=1e-9)
    # Resting means slow for a while, with the forward variable on the states where demos end.
    assert np.all(np.linalg.norm(full.dx[n:n + 10], axis=1) < rest_speed(rep))
    assert full.h[n, end_states(rep)].sum() >= 0.5
    assert np.linalg.norm(full.dx[n - 1]) >= rest_speed(rep) or n == 0


def test_one_that_never_rests_stops_at_the_bound_and_says_so(reach):
    demos, rep = reach
    arrival = reproduce_until_rest(rep, demos[0][0, :2], 40)  # far too short to arrive
    assert not arrival.at_rest and arrival.n_steps == 40 and len(arrival.rollout.x) == 41
    assert "never came to rest" in arrival.message and "0.40 s" in arrival.message


def test_a_push_must_be_followed_by_a_new_rest_and_starts_come_in_batches(reach):
    demos, rep = reach
    bound = 3 * max(len(d) for d in demos)
    first = reproduce_until_rest(rep, demos[0][0, :2], bound)
    k = first.n_steps + 20  # pushed after it had come to rest: it must go back and rest again
    pushed = reproduce_until_rest(rep, demos[0][0, :2], bound, perturb={k: np.array([0.05, 0.0])}, min_steps=k)
    assert pushed.at_rest and pushed.n_steps > k
    starts = np.stack([d[0, :2] for d in demos])
    batch = reproduce_until_rest(rep, starts, bound)
    assert len(batch) == len(demos) and all(a.at_rest for a in batch)
    single = reproduce_until_rest(rep, starts[2], bound)
    np.testing.assert_allclose(batch[2].rollout.x, single.rollout.x, atol=1e-9)


def test_a_batch_ends_once_every_reproduction_has_come_to_rest(reach, monkeypatch):
    from teach_app.model.arrival import rest_steps
    from teach_app.model.control import STOP_EVERY

    demos, rep = reach
    starts = np.stack([d[0, :2] for d in demos] + [demos[1][0, :2] + 0.05])
    bound = 3 * max(len(d) for d in demos)
    calls = []

    def stop(t, dx, h):
        calls.append((t, dx.shape, h.shape))
        return False
    full = rep.rollout(starts, bound, stop=stop)  # asked, never stopping: the whole rollout
    assert [c[0] for c in calls] == list(range(STOP_EVERY, bound, STOP_EVERY))
    assert calls[0][1] == (STOP_EVERY + 1, len(starts), 2) and calls[0][2][:2] == (STOP_EVERY + 1, len(starts))
    assert full.x.shape == (len(starts), bound + 1, 2)
    cut = rep.rollout(starts, bound, stop=lambda t, dx, h: t >= 3 * STOP_EVERY)
    assert cut.x.shape == (len(starts), 3 * STOP_EVERY + 1, 2)
    np.testing.assert_array_equal(cut.x, full.x[:, :3 * STOP_EVERY + 1])
    # Until rest: the same arrivals as read off the whole rollout, from a rollout cut short.
    rolled = []
    plain = rep.rollout
    monkeypatch.setattr(rep, "rollout", lambda *a, **kw: rolled.append(plain(*a, **kw)) or rolled[-1])
    arrivals = reproduce_until_rest(rep, starts, bound)
    first = rest_steps(full.dx, full.h, rest_speed(rep), end_states(rep), 10)
    assert all(a.at_rest for a in arrivals) and [a.n_steps for a in arrivals] == first.tolist()
    steps = rolled[0].x.shape[1] - 1
    assert first.max() + 10 - 1 <= steps < first.max() + 10 + STOP_EVERY and steps < bound / 2
    for a, x in zip(arrivals, full.x):
        np.testing.assert_array_equal(a.rollout.x, x[:a.n_steps + 1])
    with pytest.raises(ValueError, match="can_stop"):
        rep.rollout(starts[0], 10, stop=stop)
