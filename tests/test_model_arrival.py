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
