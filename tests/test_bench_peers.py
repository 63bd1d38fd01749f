"""``teach-app bench peers``: the peers' adapters, the task measures, and our DMP against
movement_primitives' on the same inputs (LASA parts skipped when the data folder is absent)."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("movement_primitives", reason="movement_primitives is pinned in the test extra: "
                    "pip install -e '.[test]'")

from movement_primitives.dmp import DMP as LibDMP  # noqa: E402
from movement_primitives.dmp._canonical_system import phase as lib_phase  # noqa: E402

from teach_app.bench import _peer_tasks as tasks  # noqa: E402
from teach_app.bench import peers  # noqa: E402
from teach_app.bench._lasa import DEFAULT_PATH  # noqa: E402
from teach_app.bench._peers import (METHODS, LibraryDMP, LibraryProMP, Ours, OwnDMP, build_peers,  # noqa: E402
                                   sample_mean)
from teach_app.bench._synthetic import DT, reaching  # noqa: E402
from teach_app.model import DMP, HMM  # noqa: E402

needs_lasa = pytest.mark.skipif(not DEFAULT_PATH.is_dir(), reason=f"LASA dataset not found at {DEFAULT_PATH} "
                                "(never copied into the project)")


@pytest.fixture(scope="module")
def demos() -> list[np.ndarray]:
    return reaching(4, seed=11)


@pytest.fixture(scope="module")
def model(demos) -> HMM:
    return HMM(6).fit(demos)


def _same_primitive(demo: np.ndarray, dt: float, n: int) -> tuple[np.ndarray, np.ndarray, DMP, LibDMP]:
    """Our DMP and the library's with the same demonstration, kernels, gains and phase decay:
    the library's alpha_y = 25, beta_y = 6.25 over tau = the duration are our kv = 25 / tau,
    kp = kv^2 / 4; both phases decay to 0.01 over tau."""
    t = np.arange(len(demo)) * dt
    tau = t[-1]
    lib = LibDMP(demo.shape[1], execution_time=tau, dt=dt, n_weights_per_dim=n)
    lib.imitate(t, demo)
    ours = DMP(n, kv=25.0 / tau, dt=dt).fit([demo], dt)
    return ours.rollout(demo[0], len(demo) - 1).x, lib.open_loop()[1][: len(demo)], ours, lib


def test_our_dmp_matches_movement_primitives_to_first_order_in_dt():
    # Same inputs: one demonstration, 10 kernels, the same gains and phase. The two differ by
    # their integrators (our semi-implicit Euler, consistent with backward-difference targets,
    # replays the demonstration; the library's RK4 on central-difference targets) and their
    # kernels (Gaussians in log-phase vs in phase): the gap is first order in dt.
    coarse = reaching(1, seed=11)[0][:, :2]
    extent = np.ptp(coarse, axis=0).max()
    gaps = {}
    for dt, sub in ((0.01, 1), (0.002, 5)):
        u = np.linspace(0, len(coarse) - 1, (len(coarse) - 1) * sub + 1)
        demo = np.stack([np.interp(u, np.arange(len(coarse)), c) for c in coarse.T], axis=1)
        x_ours, x_lib, ours, lib = _same_primitive(demo, dt, 10)
        t = np.arange(len(demo)) * dt
        np.testing.assert_allclose(ours.phase(t), lib_phase(t, lib.forcing_term.alpha_z, t[-1], 0.0), rtol=1e-12)
        assert ours.kp == pytest.approx(25.0 * 6.25 / t[-1] ** 2, rel=1e-12)
        assert np.abs(x_ours - demo).max() < 1e-3 * extent       # ours replays the demonstration
        gaps[dt] = np.abs(x_ours - x_lib).max() / extent
    assert gaps[0.01] < 0.02 and gaps[0.002] < 0.005
    assert 3.5 < gaps[0.01] / gaps[0.002] < 6.5                    # dt five times smaller, gap ~5x


def test_library_dmp_steps_like_its_open_loop_and_carries_a_push(demos):
    peer = LibraryDMP(demos, DT, n_weights=20)
    starts = np.stack([d[0, :2] for d in demos[:2]])
    x = peer.rollout(starts, peer.horizon)
    for start, path in zip(starts, x):
        peer.dmp.configure(start_y=start.copy(), goal_y=peer.goal.copy())
        np.testing.assert_allclose(path, peer.dmp.open_loop()[1][: len(path)], atol=1e-12)
    push = np.array([0.05, -0.03])
    pushed = peer.rollout(starts, peer.horizon, perturb={60: push})
    np.testing.assert_allclose(pushed[:, :60], x[:, :60], atol=1e-15)
    np.testing.assert_allclose(pushed[:, 60] - x[:, 60], np.broadcast_to(push, (2, 2)), atol=1e-12)
    assert np.linalg.norm(pushed[:, -1] - x[:, -1], axis=1).max() < 1e-3   # its spring brings it back


def test_promp_is_conditioned_on_start_goal_and_push(demos):
    peer = LibraryProMP(demos, DT, n_weights=20)
    starts = np.array([[0.45, 0.25], [0.38, 0.33]])
    goal = np.array([0.05, -0.04])
    x = peer.rollout(starts, peer.horizon + 20, goal=goal)
    np.testing.assert_allclose(x[:, 0], starts, atol=1e-6)
    np.testing.assert_allclose(x[:, -1], np.broadcast_to(goal, (2, 2)), atol=1e-6)
    np.testing.assert_array_equal(x[:, peer.horizon], x[:, -1])   # holds its end after its duration
    push = np.array([[0.0, 0.06], [0.04, 0.0]])
    pushed = peer.rollout(starts, peer.horizon, perturb={80: push}, goal=goal)
    np.testing.assert_allclose(pushed[:, 80], x[:, 80] + push, atol=1e-12)
    np.testing.assert_allclose(pushed[:, :80], x[:, :80], atol=1e-12)
    assert np.linalg.norm(pushed[:, -1] - goal, axis=1).max() < 1e-3


def test_own_dmp_goal_is_moved_on_a_copy(demos):
    peer = OwnDMP(demos, DT, 6)
    goal0 = peer.dmp.goal_.copy()
    x = peer.rollout(demos[0][0, :2], 3 * peer.horizon, goal=np.array([0.1, 0.1]))
    assert np.linalg.norm(x[0, -1] - [0.1, 0.1]) < 1e-3
    np.testing.assert_array_equal(peer.dmp.goal_, goal0)


def test_ours_refuses_a_goal_and_sample_mean_averages_in_time(demos, model):
    with pytest.raises(ValueError, match="task frame"):
        Ours(model, DT).rollout(demos[0][0, :2], 10, goal=np.zeros(2))
    mean = sample_mean(demos)
    assert len(mean) == round(np.mean([len(d) for d in demos]))
    np.testing.assert_allclose(mean[0], np.mean([d[0, :2] for d in demos], axis=0))
    np.testing.assert_allclose(mean[-1], np.mean([d[-1, :2] for d in demos], axis=0))


def test_recovery_first_return_and_settling():
    dist = np.array([[0.05, 0.005, 0.02, 0.005, 0.004],    # back at 1, off again, settled at 3
                     [0.05, 0.03, 0.02, 0.02, 0.02],       # never back
                     [0.005, 0.004, 0.05, 0.004, 0.003]])  # pushed at 2: back and settled at 3
    first, settled = tasks.recovery(dist, np.array([0, 0, 2]), 0.1)
    np.testing.assert_allclose(first, [0.1, np.inf, 0.1])
    np.testing.assert_allclose(settled, [0.3, np.inf, 0.1])


def test_push_cases_cross_the_mean_path(demos):
    starts, cases = tasks.push_cases(demos, sizes=(0.05,))
    at, push = cases[0.05]
    assert starts.shape == (4 * 3 * 2, 2) and at.shape == (24,) and push.shape == (24, 2)
    np.testing.assert_allclose(np.linalg.norm(push, axis=1), 0.05)
    n_mean = np.mean([len(d) for d in demos])
    assert set(at) == {round(f * n_mean) for f in tasks.PUSH_AT}
    mean = sample_mean(demos)
    for t, p in zip(at, push):   # across the path: orthogonal to its direction there
        tangent = np.gradient(mean, axis=0)[min(int(t), len(mean) - 1)]
        assert abs(np.dot(tangent, p)) / (np.linalg.norm(tangent) * 0.05) < 0.1


def test_build_peers_all_reproduce_the_reach(demos, model):
    built = build_peers(demos, DT, model, n_weights=15)
    assert tuple(built) == METHODS
    goal = np.mean([d[-1, :2] for d in demos], axis=0)
    for name, peer in built.items():
        x = peer.rollout(np.stack([d[0, :2] for d in demos]), 400)
        assert x.shape == (4, 401, 2), name
        assert np.linalg.norm(x[:, -1] - goal, axis=1).max() < 0.03, name


def test_alternatives_ours_picks_the_variant_a_single_dmp_cannot():
    a = tasks.motion_alternatives(seeds=(0,), n_starts=3)
    assert a["ours"]["took"] == a["ours"]["total"] == 6 and a["ours"]["on via"] >= 5
    for dmp in ("mp DMP", "our DMP"):   # one primitive from the mixed mean takes neither variant
        assert a[dmp]["took"] == 0 and a[dmp]["neither"] == 6 and a[dmp]["nearer via missed by"] > 0.3


def test_rows_ratio_against_the_library_dmp():
    values = {"ours": 2.0, "paper": float("inf"), "mp DMP": 4.0, "mp ProMP": 1.0, "our DMP": 3.0}
    row = peers._row("t", "m", values)
    assert row["ours / mp DMP"] == 0.5 and row["paper / mp DMP"] == "" and row["paper"] == "never"
    assert peers._row("t", "count", values, ratio=False)["ours / mp DMP"] == ""


@needs_lasa
def test_lasa_shape_gives_every_peer_the_protocol():
    r = tasks.lasa_shape(DEFAULT_PATH, "Angle", 12)
    assert set(r) == set(METHODS)
    for name, row in r.items():
        assert row["finite"] and row["floor"] > 0 and np.isfinite(row["dtw"]), name
        if name != "paper":   # the paper's form ends 20 mm off on Angle (10 of 26 shapes fail)
            assert row["final"] < 5.0, name
    assert r["ours"]["dtw"] < 1.5 * r["ours"]["floor"]


@needs_lasa
def test_diagnosis_rows_on_one_shape():
    from teach_app.bench import _peer_diagnosis

    rows = {r["variant"]: r for r in _peer_diagnosis.lasa(DEFAULT_PATH, ["Angle"])}
    assert set(rows) == {"mp DMP", *_peer_diagnosis.VARIANTS}
    for name, row in rows.items():
        assert np.isfinite(row["dtw / floor"]) and row["dtw / floor"] > 0, name
    assert rows["mp DMP"]["shapes <= mp DMP"] == 1
    assert 0 < rows["defaults (K = 12)"]["field error / speed"] < 1


@pytest.mark.slow
def test_bench_quick_prints_one_table_and_json(tmp_path, capsys):
    # With the LASA folder absent the LASA rows are left out and the rest still runs.
    out = tmp_path / "peers.json"
    data = DEFAULT_PATH if DEFAULT_PATH.is_dir() else tmp_path / "no-lasa"
    assert peers.main(["--quick", "--shapes", "Angle", "--data", str(data), "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    tasks_seen = {r["task"].split(" (")[0] for r in result["rows"]}
    assert {"push", "push 5 cm", "starts outside", "alternatives", "moved landmark"} <= tasks_seen
    assert ("LASA" in tasks_seen) == DEFAULT_PATH.is_dir()
    assert ("lasa" in result) != DEFAULT_PATH.is_dir()
    assert "JSON " in capsys.readouterr().out
    moved = [r for r in result["rows"] if r["measure"] == "ends within 2 cm of B"][0]
    assert moved["ours"] == moved["mp DMP"] == 3
    took = [r for r in result["rows"] if r["measure"].startswith("took the start's variant")][0]
    assert took["ours"] == 16 and took["mp DMP"] == 0
