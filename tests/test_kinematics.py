"""teach_app.kinematics: the IK rigs (placo) and FK, the rig.toml scenes and landmarks."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import yourdfpy

from teach_app.kinematics import IKResult, Rig, load_rig
from teach_app.robot.config import RigConfigError, load_rig_config, pose_matrix

N_SAMPLES = 200


@pytest.fixture(scope="module")
def wam() -> Rig:
    return load_rig("wam")


@pytest.fixture(scope="module")
def hoap3() -> Rig:
    return load_rig("hoap3")


def _random_q(rig: Rig, rng: np.random.Generator) -> dict[str, float]:
    return {j: float(rng.uniform(*rig.joint_limits[j])) for j in rig.joint_names}


def _within_limits(rig: Rig, q: dict[str, float]) -> bool:
    return all(rig.joint_limits[j][0] <= v <= rig.joint_limits[j][1] for j, v in q.items())


# ---- the contract -----------------------------------------------------------------------------

def test_wam_rig_contract(wam: Rig) -> None:
    assert wam.name == "wam"
    assert wam.effectors == ["racket"]
    assert wam.joint_names == [f"j{i}" for i in range(1, 8)]
    assert wam.ready_q == pytest.approx({"j1": 0, "j2": 0.6, "j3": 0, "j4": 1.8, "j5": 0, "j6": 0.5, "j7": 0})
    assert wam.joint_limits["j4"] == pytest.approx((-0.9, 3.1))
    assert wam.urdf_path.is_file() and wam.urdf_path.name == "robot.urdf"
    assert wam.effector_specs["racket"].mode == "normal"
    # World = floor: base_link on the 0.75 m pedestal, shoulder 0.346 m above it.
    frames = wam.fk(wam.ready_q, frames=["base_link", "shoulder"])
    assert frames["base_link"][:3, 3] == pytest.approx([0, 0, 0.75])
    assert frames["shoulder"][:3, 3] == pytest.approx([0, 0, 1.096])
    assert set(frames) == {"racket", "base_link", "shoulder"}
    assert all(T.shape == (4, 4) for T in frames.values())


def test_hoap3_rig_contract(hoap3: Rig) -> None:
    assert hoap3.effectors == ["spoon", "l_hand"]
    assert len(hoap3.joint_names) == 8 and hoap3.joint_names[0] == "r_shoulder_pitch"
    assert all(spec.mode == "position" for spec in hoap3.effector_specs.values())
    assert _within_limits(hoap3, hoap3.ready_q)
    # The spoon bowl 0.12 m beyond the right wrist, along the forearm.
    T = hoap3.fk(hoap3.ready_q, frames=["r_hand"])
    offset = np.linalg.inv(T["r_hand"]) @ T["spoon"]
    assert offset[:3, 3] == pytest.approx([0.12, 0, 0], abs=1e-12)


def test_scene_props_and_landmarks(wam: Rig, hoap3: Rig) -> None:
    assert set(wam.landmarks) == {"ball"} and wam.landmarks["ball"].effector == "racket"
    assert {"plate", "mouth"} == set(hoap3.landmarks)
    assert all(lm.effector == "spoon" for lm in hoap3.landmarks.values())
    for rig in (wam, hoap3):
        for prop in rig.props:
            assert prop.kind in ("box", "cylinder", "sphere") and prop.pose.shape == (4, 4)
            assert len(prop.color) == 3 and all(0 <= c <= 1 for c in prop.color)
            assert (prop.size is not None) == (prop.kind == "box")
            assert (prop.length is not None) == (prop.kind == "cylinder")
            assert prop.landmark is None or prop.landmark in rig.landmarks
    names = {p.name for p in wam.props}
    assert {"pedestal", "table_top", "table_net", "ball", "ball_stick"} <= names
    pedestal = next(p for p in wam.props if p.name == "pedestal")
    assert pedestal.pose[2, 3] + pedestal.size[2] / 2 == pytest.approx(0.75)  # base_link sits on it
    table = next(p for p in wam.props if p.name == "table_top")
    assert table.size[:2] == pytest.approx((2.74, 1.525)) and table.pose[2, 3] + table.size[2] / 2 == pytest.approx(0.76)
    # The ball is 0.55-0.86 m from the shoulder (docs/robots.md).
    assert 0.55 < np.linalg.norm(wam.landmarks["ball"].pose[:3, 3] - [0, 0, 1.096]) < 0.86
    assert {"bench", "table_top", "plate"} <= {p.name for p in hoap3.props}


def test_mouth_landmark_is_robotas_mouth_frame(hoap3: Rig) -> None:
    robota = hoap3.companions["robota"]
    assert robota.urdf_path.is_file() and robota.urdf_path.parent.name == "robota"
    urdf = yourdfpy.URDF.load(str(robota.urdf_path), load_meshes=False)
    expected = robota.pose @ urdf.get_transform("mouth", "base_link")
    mouth = hoap3.landmarks["mouth"]
    np.testing.assert_allclose(mouth.pose, expected, atol=1e-12)
    assert mouth.pose[:3, 3] == pytest.approx([0.23, 0.05, 0.28], abs=1e-9)
    assert mouth.companion == "robota"
    np.testing.assert_allclose(mouth.pose @ np.linalg.inv(mouth.offset), robota.pose, atol=1e-12)
    # Robota faces HOAP-3: its mouth's x axis points back towards -x.
    assert mouth.pose[0, 0] == pytest.approx(-1.0)


def test_robota_loads_as_a_passive_rig() -> None:
    robota = load_rig("robota")
    assert robota.effectors == [] and robota.joint_names == []
    assert robota.fk() == {}
    assert robota.fk(frames=["mouth"])["mouth"][:3, 3] == pytest.approx([0.07, 0, 0.28])
    result = robota.solve({})
    assert result.q == {} and result.errors == {}


def test_landmark_poses_are_independent_copies() -> None:
    a, b = load_rig("wam"), load_rig("wam")
    a.landmarks["ball"].pose[0, 3] = 99.0
    assert b.landmarks["ball"].pose[0, 3] == pytest.approx(0.6)


# ---- IK -----------------------------------------------------------------------------------------

def test_wam_ik_reaches_random_targets_position_and_normal(wam: Rig) -> None:
    rng = np.random.default_rng(10)
    normal = wam.effector_specs["racket"].normal
    errors, angles = [], []
    for _ in range(N_SAMPLES):
        target = wam.fk(_random_q(wam, rng))["racket"]
        result = wam.solve({"racket": target}, q0=wam.ready_q, restarts=8)
        assert _within_limits(wam, result.q)
        errors.append(result.errors["racket"])
        angles.append(result.angle_errors["racket"])
        # The reported pose is the FK of the returned joints, and the error is measured on it.
        reached = wam.fk(result.q)["racket"]
        np.testing.assert_allclose(result.poses["racket"], reached, atol=1e-12)
        assert result.errors["racket"] == pytest.approx(np.linalg.norm(reached[:3, 3] - target[:3, 3]), abs=1e-12)
        assert np.dot(reached[:3, :3] @ normal, target[:3, :3] @ normal) == pytest.approx(np.cos(angles[-1]), abs=1e-9)
    errors, angles = np.array(errors), np.array(angles)
    assert np.mean(errors < 1e-3) >= 0.98
    assert np.mean(angles < 1e-2) >= 0.98


def test_hoap3_ik_reaches_random_spoon_positions(hoap3: Rig) -> None:
    rng = np.random.default_rng(11)
    errors = []
    for _ in range(N_SAMPLES):
        target = hoap3.fk(_random_q(hoap3, rng))["spoon"][:3, 3]
        result = hoap3.solve({"spoon": target}, q0=hoap3.ready_q, restarts=8)
        assert _within_limits(hoap3, result.q)
        assert set(result.errors) == {"spoon"}
        errors.append(result.errors["spoon"])
    assert np.mean(np.array(errors) < 1e-3) >= 0.98


def test_hoap3_both_hands_at_once_move_only_their_arms(hoap3: Rig) -> None:
    ready = hoap3.fk(hoap3.ready_q)
    targets = {"spoon": ready["spoon"][:3, 3] + [0.02, 0.01, -0.03], "l_hand": ready["l_hand"][:3, 3] + [-0.01, 0.02, 0.02]}
    result = hoap3.solve(targets, q0=hoap3.ready_q)
    assert max(result.errors.values()) < 1e-6
    only_right = hoap3.solve({"spoon": targets["spoon"]}, q0=hoap3.ready_q)
    assert all(only_right.q[j] == pytest.approx(hoap3.ready_q[j], abs=1e-9) for j in hoap3.joint_names if j[0] == "l")


def test_unreachable_target_gives_the_closest_pose_and_its_error(wam: Rig) -> None:
    shoulder = np.array([0.0, 0.0, 1.096])
    # Upper bound of the racket's distance from the shoulder (triangle inequality on the chain).
    reach = np.hypot(0.045, 0.55) + np.hypot(0.045, 0.30) + 0.06 + 0.175
    for target in (np.array([3.0, 0.0, 1.0]), np.array([0.5, 1.2, 1.3]), np.array([-0.3, -0.4, 2.5])):
        result = wam.solve({"racket": target}, q0=wam.ready_q)
        closest = np.linalg.norm(target - shoulder) - reach
        assert closest - 1e-9 <= result.errors["racket"] < closest + 0.005
        assert _within_limits(wam, result.q)
    # An unreachable normal with a reachable position: best effort, angle error reported.
    hoap_like = wam.fk(wam.ready_q)["racket"].copy()
    hoap_like[:3, :3] = pose_matrix(rpy=(0, 0, np.pi))[:3, :3] @ hoap_like[:3, :3]
    result = wam.solve({"racket": hoap_like}, q0=wam.ready_q)
    assert np.isfinite(result.errors["racket"]) and np.isfinite(result.angle_errors["racket"])


def test_hoap3_unreachable_spoon_target(hoap3: Rig) -> None:
    result = hoap3.solve({"spoon": np.array([1.0, -0.1, 0.43])}, q0=hoap3.ready_q)
    # Stretched straight at it: shoulder 0.282 + 0.12 m from the target's x = 1.0.
    assert result.errors["spoon"] == pytest.approx(1.0 - 0.402, abs=0.01)
    assert _within_limits(hoap3, result.q)


def test_pose_mode_reaches_full_orientation(wam: Rig) -> None:
    rng = np.random.default_rng(12)
    q = wam.q_array(wam.ready_q) + rng.uniform(-0.2, 0.2, 7)
    target = wam.fk(wam.q_dict(q))["racket"]
    result = wam.solve({"racket": target}, q0=wam.ready_q, mode="pose")
    assert result.errors["racket"] < 1e-6 and result.angle_errors["racket"] < 1e-6
    np.testing.assert_allclose(result.poses["racket"], target, atol=1e-5)
    # Position-only: a (3,) target ignores orientation entirely.
    result = wam.solve({"racket": target[:3, 3] + [0, 0.05, 0]})
    assert result.errors["racket"] < 1e-6 and result.angle_errors["racket"] == 0.0


def test_default_landmarks_are_reachable(wam: Rig, hoap3: Rig) -> None:
    for rig in (wam, hoap3):
        for landmark in rig.landmarks.values():
            result = rig.solve({landmark.effector: landmark.pose}, q0=rig.ready_q)
            assert result.errors[landmark.effector] < 1e-3, landmark.name
            assert result.angle_errors[landmark.effector] < 1e-2, landmark.name


def test_solve_warm_starts_from_the_last_solution() -> None:
    rig = load_rig("wam")
    start = rig.fk(rig.ready_q)["racket"]
    far = rig.solve({"racket": start[:3, 3] + [0.1, -0.1, 0.05]}, q0=rig.ready_q)
    assert rig.q == pytest.approx(far.q)
    step = rig.solve({"racket": start[:3, 3] + [0.102, -0.1, 0.05]})
    assert step.errors["racket"] < 1e-6
    assert step.iterations < far.iterations
    assert max(abs(step.q[j] - far.q[j]) for j in rig.joint_names) < 0.05  # no flip to another branch
    rig.reset()
    assert rig.q == pytest.approx(rig.ready_q)


def test_solve_is_thread_safe() -> None:
    rig = load_rig("hoap3")
    ready = rig.fk(rig.ready_q)
    results: list[IKResult] = []
    failures: list[BaseException] = []

    def worker(k: int) -> None:
        try:
            for i in range(30):
                d = 0.01 * np.array([np.sin(i + k), np.cos(i * 0.7 + k), np.sin(0.3 * i)])  # reachable
                results.append(rig.solve({"spoon": ready["spoon"][:3, 3] + d, "l_hand": ready["l_hand"][:3, 3] - d}))
                rig.fk()
        except BaseException as exc:  # noqa: BLE001 - reported below
            failures.append(exc)

    threads = [threading.Thread(target=worker, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not failures
    assert len(results) == 120
    assert all(r.max_error < 1e-6 and _within_limits(rig, r.q) for r in results)


def test_bad_input_gets_a_clear_error(wam: Rig) -> None:
    with pytest.raises(ValueError, match="no effector 'spoon'.*racket"):
        wam.solve({"spoon": np.zeros(3)})
    with pytest.raises(ValueError, match=r"\(3,\) position or \(4, 4\) pose"):
        wam.solve({"racket": np.zeros(7)})
    with pytest.raises(ValueError, match="finite"):
        wam.solve({"racket": np.array([np.nan, 0, 1])})
    with pytest.raises(ValueError, match="no joint 'elbow'"):
        wam.fk({"elbow": 0.0})
    with pytest.raises(ValueError, match="mode"):
        wam.solve({"racket": np.eye(4)}, mode="twist")
    with pytest.raises(ValueError, match="no frame"):
        wam.fk(frames=["nose"])
    with pytest.raises(RigConfigError, match="no rig 'puma'.*hoap3"):
        load_rig("puma")


def test_bad_rig_toml_gets_a_clear_error(tmp_path) -> None:
    (tmp_path / "bot").mkdir()
    (tmp_path / "bot" / "robot.urdf").write_text((load_rig("wam").urdf_path).read_text())
    (tmp_path / "bot" / "rig.toml").write_text('[ready]\nelbow = 1.0\n')
    with pytest.raises(RigConfigError, match=r"\[ready\] names joints \['elbow'\]"):
        load_rig_config("bot", tmp_path)
    (tmp_path / "bot" / "rig.toml").write_text('[[props]]\nname = "x"\nkind = "cone"\n')
    with pytest.raises(RigConfigError, match="kind must be one of"):
        load_rig_config("bot", tmp_path)


def test_fk_does_not_disturb_the_warm_start(wam: Rig) -> None:
    wam.reset()
    before = wam.q
    wam.fk({"j1": 1.0})
    assert wam.q == before
    partial = wam.fk({"j1": 0.3})["racket"]
    full = wam.fk({**before, "j1": 0.3})["racket"]
    np.testing.assert_allclose(partial, full)


def test_pose_matrix_matches_urdf_rpy_convention() -> None:
    T = pose_matrix((1, 2, 3), (0.1, -0.2, 0.3))
    rx = np.array([[1, 0, 0], [0, np.cos(0.1), -np.sin(0.1)], [0, np.sin(0.1), np.cos(0.1)]])
    ry = np.array([[np.cos(-0.2), 0, np.sin(-0.2)], [0, 1, 0], [-np.sin(-0.2), 0, np.cos(-0.2)]])
    rz = np.array([[np.cos(0.3), -np.sin(0.3), 0], [np.sin(0.3), np.cos(0.3), 0], [0, 0, 1]])
    np.testing.assert_allclose(T[:3, :3], rz @ ry @ rx, atol=1e-15)
    assert T[:3, 3] == pytest.approx([1, 2, 3])


def test_arm_dragged_out_of_reach_comes_back(hoap3: Rig) -> None:
    """Stretched straight at an unreachable target, then back: the arm must bend again."""
    hoap3.reset()
    home = hoap3.fk()["l_hand"][:3, 3]
    far = hoap3.solve({"l_hand": np.array([0.6, 0.111, 0.43])})
    assert far.errors["l_hand"] == pytest.approx(0.6 - 0.282, abs=1e-3)
    assert abs(far.q["l_elbow"]) < 0.05  # straight
    back = hoap3.solve({"l_hand": home})
    assert back.errors["l_hand"] < 1e-6


@pytest.mark.parametrize("robot, effector", [("wam", "racket"), ("hoap3", "spoon")])
def test_default_solve_reaches_random_targets_from_wherever_the_arm_is(robot: str, effector: str) -> None:
    """Issue 16: with its default arguments (warm start from the previous target, seeds when
    that misses) ``solve`` meets at least 196 of 200 random reachable targets within 1 mm."""
    rig = load_rig(robot)
    rng = np.random.default_rng(20)
    misses = []
    for _ in range(N_SAMPLES):
        T = rig.fk(_random_q(rig, rng))[effector]
        target = T if rig.effector_specs[effector].mode != "position" else T[:3, 3]
        result = rig.solve({effector: target})
        assert _within_limits(rig, result.q)
        if result.errors[effector] >= 1e-3:
            misses.append(result.errors[effector])
    assert len(misses) <= 4, f"{len(misses)} of {N_SAMPLES} missed by {np.round(np.array(misses) * 1e3, 1)} mm"


def test_default_solve_beyond_reach_tries_the_seeds_once(wam: Rig) -> None:
    """A drag running on beyond the reach: the seeds are tried when the target first leaves
    the reach, not again while it stays within 5 cm of the last unreached one."""
    wam.reset()
    T = wam.fk()["racket"].copy()
    out = T[:3, 3] - wam.base_pose[:3, 3]
    out /= np.linalg.norm(out)
    far = T.copy()
    far[:3, 3] += 2.0 * out  # 2 m further out: unreachable
    first = wam.solve({"racket": far})
    nudged = far.copy()
    nudged[:3, 3] += 0.01 * out
    second = wam.solve({"racket": nudged})
    assert first.errors["racket"] > 0.5 and second.errors["racket"] > 0.5
    assert second.iterations < first.iterations / 3  # no seeds: one attempt and the retry
    back = wam.solve({"racket": T})
    assert back.errors["racket"] < 1e-3
    seeded = wam.solve({"racket": far}, restarts=8)  # explicit seeds always run
    assert seeded.iterations > 4 * second.iterations
