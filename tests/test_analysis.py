"""Per-state poles, equilibria and the discrete stability limit of the extended controller."""

from __future__ import annotations

import numpy as np
import pytest

from teach_app.model.analysis import (basic_poles, discrete_extended_poles, equilibria, extended_poles,
                                      max_stable_kp, pole_table)

POS, VEL = [0, 1], [2, 3]


def linear_model(flows: list[np.ndarray], targets: list[np.ndarray], rng: np.random.Generator):
    """A (K, 4) model whose state k has velocity | position = flows[k] (x - targets[k])."""
    means, covs = [], []
    for m, x_star in zip(flows, targets):
        root = rng.normal(size=(2, 2))
        s_x = root @ root.T + np.eye(2)
        mu_x = x_star + rng.normal(size=2)
        noise = 0.1 * np.eye(2)
        cov = np.block([[s_x, s_x @ m.T], [m @ s_x, m @ s_x @ m.T + noise]])
        means.append(np.concatenate([mu_x, m @ (mu_x - x_star)]))
        covs.append(cov)
    return np.array(means), np.array(covs)


def reverse_gain(means, covs):
    """M' (position given velocity) straight from the covariance blocks, independently of the module."""
    return np.array([c[:2, 2:] @ np.linalg.inv(c[2:, 2:]) for c in covs])


@pytest.fixture
def model():
    rng = np.random.default_rng(3)
    flows = [np.array([[-2.0, 1.0], [-1.0, -2.0]]), np.array([[0.5, 0.0], [0.0, -3.0]]),
             np.array([[-1.0, 0.3], [0.2, -0.5]])]
    targets = [np.array([1.0, 2.0]), np.array([-3.0, 0.5]), np.array([0.0, 0.0])]
    return flows, targets, *linear_model(flows, targets, rng)


def test_basic_poles_are_the_flow_eigenvalues(model):
    flows, _, means, covs = model
    poles = basic_poles(means, covs, POS, VEL)
    assert poles.shape == (3, 2) and np.iscomplexobj(poles)
    for k, m in enumerate(flows):
        expected = np.linalg.eigvals(m)
        expected = expected[np.argsort(-expected.real, kind="stable")]
        np.testing.assert_allclose(np.sort_complex(poles[k]), np.sort_complex(expected), atol=1e-10)
    assert np.all(np.diff(poles.real, axis=1) <= 0), "least stable pole first"
    np.testing.assert_allclose(np.sort_complex(poles[0]), [-2 - 1j, -2 + 1j], atol=1e-10)
    np.testing.assert_allclose(poles[1], [0.5, -3.0], atol=1e-10)


def test_equilibria_are_the_targets(model):
    _, targets, means, covs = model
    np.testing.assert_allclose(equilibria(means, covs, POS, VEL), np.array(targets), atol=1e-9)


def test_singular_flow_gives_least_squares_equilibrium():
    rng = np.random.default_rng(0)
    m = np.array([[-1.0, 0.0], [0.0, 0.0]])     # no restoring force along y: a line of equilibria
    means, covs = linear_model([m], [np.array([2.0, 5.0])], rng)
    eq = equilibria(means, covs, POS, VEL)
    assert np.all(np.isfinite(eq))
    assert eq[0, 0] == pytest.approx(2.0, abs=1e-8)          # on the line x = 2
    assert eq[0, 1] == pytest.approx(0.0, abs=1e-6)          # minimum norm picks y = 0


def test_extended_poles_solve_the_characteristic_polynomial():
    # One state, P = 1: [[0, 1], [kv m - kp, kp m' - kv]] has s^2 - (kp m' - kv) s - (kv m - kp) = 0.
    means = np.array([[0.3, -0.2]])
    covs = np.array([[[2.0, -0.8], [-0.8, 1.5]]])
    m = -0.8 / 2.0
    m2 = -0.8 / 1.5
    for kp, kv in [(0.0, 10.0), (50.0, 10.0), (400.0, 100.0)]:
        poles = extended_poles(means, covs, [0], [1], kp=kp, kv=kv)
        expected = np.roots([1.0, -(kp * m2 - kv), -(kv * m - kp)])
        np.testing.assert_allclose(np.sort_complex(poles[0]), np.sort_complex(expected), atol=1e-9)


def step_extended(x, dx, m, v, m2, v2, *, kp, kv, dt):
    """The controller as the Reproducer integrates it, for one frozen state (semi-implicit Euler)."""
    ddx = (m @ x + v - dx) * kv + (m2 @ dx + v2 - x) * kp
    dx = dx + dt * ddx
    return x + dt * dx, dx


def test_discrete_poles_match_the_integrated_update(model):
    flows, targets, means, covs = model
    m2s = reverse_gain(means, covs)
    dt, kv, kp = 0.01, 100.0, 37.0
    poles = discrete_extended_poles(means, covs, POS, VEL, kp=kp, kv=kv, dt=dt)
    assert poles.shape == (3, 4)
    for k in range(3):
        v = -flows[k] @ targets[k]
        v2 = means[k, :2] - m2s[k] @ means[k, 2:]
        # The update is affine in (x, dx): its matrix is the difference of images of basis vectors.
        z0 = np.zeros(4)
        base = np.concatenate(step_extended(z0[:2], z0[2:], flows[k], v, m2s[k], v2, kp=kp, kv=kv, dt=dt))
        phi = np.column_stack([
            np.concatenate(step_extended(e[:2], e[2:], flows[k], v, m2s[k], v2, kp=kp, kv=kv, dt=dt)) - base
            for e in np.eye(4)])
        np.testing.assert_allclose(np.sort_complex(poles[k]), np.sort_complex(np.linalg.eigvals(phi)),
                                   atol=1e-9)


def test_kv_one_over_dt_and_kp_zero_is_the_basic_euler_controller(model):
    flows, _, means, covs = model
    dt = 0.02
    poles = discrete_extended_poles(means, covs, POS, VEL, kp=0.0, kv=1 / dt, dt=dt)
    for k, m in enumerate(flows):
        euler = np.linalg.eigvals(np.eye(2) + dt * m)
        np.testing.assert_allclose(np.sort_complex(poles[k, :2]), np.sort_complex(euler), atol=1e-9)
        np.testing.assert_allclose(poles[k, 2:], 0.0, atol=1e-7)


def simulate_growth(means, covs, kp, dt, n=400):
    """max |x - x*| after n steps of the integrated controller of state 0, from a unit offset."""
    cov = covs[0]
    m = cov[1:, :1] @ np.linalg.inv(cov[:1, :1])
    m2 = cov[:1, 1:] @ np.linalg.inv(cov[1:, 1:])
    v = means[0, 1:] - m @ means[0, :1]
    v2 = means[0, :1] - m2 @ means[0, 1:]
    # Zero means: the closed loop's fixed point is the origin.
    x, dx = means[0, :1] + 1.0, np.zeros(1)
    path = []
    for _ in range(n):
        x, dx = step_extended(x, dx, m, v, m2, v2, kp=kp, kv=1 / dt, dt=dt)
        path.append(x[0])
    return float(np.max(np.abs(np.array(path[-50:]))))


def test_max_stable_kp_is_the_boundary_and_rollouts_agree():
    # One stable state (P = 1) whose reverse gain M' makes the loop unstable at high kP.
    means = np.array([[0.0, 0.0]])
    covs = np.array([[[1.0, -0.9], [-0.9, 1.0]]])     # m = -0.9 1/s, m' = -0.9 s
    dt = 0.05
    kp_max = max_stable_kp(means, covs, [0], [1], kv=1 / dt, dt=dt, bound="unit")
    assert 1.0 < kp_max < 1e6
    below = np.abs(discrete_extended_poles(means, covs, [0], [1], kp=kp_max * (1 - 1e-6), kv=1 / dt, dt=dt))
    above = np.abs(discrete_extended_poles(means, covs, [0], [1], kp=kp_max * (1 + 1e-3), kv=1 / dt, dt=dt))
    assert below.max() <= 1 + 1e-8 < above.max()
    # Every gain below the limit is stable (the adaptive kP sweeps [0, kp_max]).
    for kp in np.linspace(0, kp_max, 50):
        assert np.abs(discrete_extended_poles(means, covs, [0], [1], kp=kp, kv=1 / dt, dt=dt)).max() <= 1 + 1e-8
    assert simulate_growth(means, covs, 0.9 * kp_max, dt) < 10.0
    assert simulate_growth(means, covs, 1.2 * kp_max, dt) > 1e3


def test_unit_bound_is_zero_for_a_divergent_state_but_model_bound_is_not(model):
    _, _, means, covs = model                        # state 1 has a pole at +0.5: divergent
    dt = 0.01
    assert max_stable_kp(means, covs, POS, VEL, kv=1 / dt, dt=dt, bound="unit") == 0.0
    kp_model = max_stable_kp(means, covs, POS, VEL, kv=1 / dt, dt=dt, bound="model")
    assert 0.0 < kp_model < 1e6
    rho0 = np.abs(discrete_extended_poles(means, covs, POS, VEL, kp=0.0, kv=1 / dt, dt=dt)).max()
    rho = np.abs(discrete_extended_poles(means, covs, POS, VEL, kp=kp_model * 1.01, kv=1 / dt, dt=dt)).max()
    assert rho0 > 1 and rho > rho0


def test_pole_table_rows(model):
    _, targets, means, covs = model
    rows = pole_table(means, covs, POS, VEL)
    assert [r["state"] for r in rows] == [0, 1, 2]
    assert [r["stable"] for r in rows] == [True, False, True]
    np.testing.assert_allclose(rows[1]["equilibrium"], targets[1], atol=1e-9)
    assert len(rows[0]["poles"]) == 2 and isinstance(rows[0]["poles"][0], complex)
    disc = pole_table(means, covs, POS, VEL, system="discrete", kp=0.0, kv=100.0, dt=0.01)
    assert [r["stable"] for r in disc] == [True, False, True] and len(disc[0]["poles"]) == 4
    with pytest.raises(ValueError, match="needs kv"):
        pole_table(means, covs, POS, VEL, system="extended")
    assert [r["label"] for r in rows] == ["stable", "unstable", "stable"]


def test_a_resting_state_is_neutral_and_the_default_controller_at_full_gain_pulls_every_state_back():
    rng = np.random.default_rng(1)
    # A state where the motion rests across x (velocity independent of it) and one that
    # diverges along x at 0.5 1/s, the way a motion speeding up does.
    flows = [np.array([[-2.0, 0.0], [0.0, 0.02]]), np.array([[0.5, 0.0], [0.0, -1.0]])]
    means, covs = linear_model(flows, [np.zeros(2), np.ones(2)], rng)
    basic = pole_table(means, covs, POS, VEL)
    assert [r["label"] for r in basic] == ["neutral", "unstable"]
    dt = 0.01
    # The default controller: x_hat is the state's centre (M' = 0), kP = 1/dt^2, kV = 1/dt:
    # s^2 + kV s + (kP - kV m) = 0 is stable for every m below kP / kV = 100 1/s.
    ext = pole_table(means, covs, POS, VEL, system="extended", kp=1 / dt**2, kv=1 / dt, position_target="mean")
    assert [r["label"] for r in ext] == ["stable", "stable"]
    for row, m in zip(ext, flows):
        for mi in np.linalg.eigvals(m):
            expected = np.roots([1.0, 1 / dt, 1 / dt**2 - mi / dt])
            for e in expected:
                assert min(abs(complex(p) - e) for p in row["poles"]) < 1e-6
    # At a gain near zero (what the table showed before: the paper's form's tiny default
    # gain), the extended controller only adds a fast pole to the basic ones.
    weak = pole_table(means, covs, POS, VEL, system="extended", kp=1e-5, kv=1 / dt)
    assert [r["label"] for r in weak] == ["neutral", "unstable"]


def test_bad_arguments_say_what_to_change(model):
    _, _, means, covs = model
    with pytest.raises(ValueError, match="equal length"):
        basic_poles(means, covs, [0, 1], [2])
    with pytest.raises(ValueError, match="disjoint"):
        basic_poles(means, covs, [0, 1], [1, 2])
    with pytest.raises(ValueError, match="dt must be"):
        max_stable_kp(means, covs, POS, VEL, kv=1.0, dt=0.0)
    with pytest.raises(ValueError, match="bound"):
        max_stable_kp(means, covs, POS, VEL, kv=1.0, dt=0.1, bound="strict")
