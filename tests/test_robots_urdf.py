"""The generated URDFs: equal to the generator's output, equal to the manuals' kinematics
(checked against independent implementations of the published chains), loadable in
yourdfpy, placo and viser without any mesh file."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import numpy as np
import placo
import pytest
import yourdfpy

from teach_app.resources import ROBOTS_DIR
from teach_app.robot.urdf_gen import GENERATORS, generate

N_SAMPLES = 200
ROBOTS = ("wam", "hoap3", "robota")


def _urdf(name: str) -> yourdfpy.URDF:
    return yourdfpy.URDF.load(str(ROBOTS_DIR / name / "robot.urdf"), load_meshes=False)


def _limits(name: str) -> dict[str, tuple[float, float]]:
    root = ET.parse(ROBOTS_DIR / name / "robot.urdf").getroot()
    return {j.get("name"): (float(j.find("limit").get("lower")), float(j.find("limit").get("upper")))
            for j in root.iter("joint") if j.get("type") == "revolute"}


def _random_q(limits: dict[str, tuple[float, float]], rng: np.random.Generator) -> dict[str, float]:
    return {j: float(rng.uniform(lo, hi)) for j, (lo, hi) in limits.items()}


@pytest.mark.parametrize("name", ROBOTS)
def test_committed_urdf_equals_generator_output(name: str) -> None:
    committed = (ROBOTS_DIR / name / "robot.urdf").read_text()
    assert committed == generate(name), f"run python -m teach_app.robot.urdf_gen to regenerate robots/{name}"


def test_generator_rejects_unknown_robot() -> None:
    with pytest.raises(ValueError, match="unknown robot"):
        generate("puma")
    assert set(GENERATORS) == set(ROBOTS)


@pytest.mark.parametrize("name", ROBOTS)
def test_urdf_is_primitive_only(name: str) -> None:
    root = ET.parse(ROBOTS_DIR / name / "robot.urdf").getroot()
    assert not list(root.iter("mesh"))
    shapes = [g[0].tag for g in root.iter("geometry")]
    assert len(shapes) >= 5 and set(shapes) <= {"box", "cylinder", "sphere"}
    materials = {m.get("name") for m in root.findall("material")}
    assert all(v.find("material").get("name") in materials for v in root.iter("visual"))


# ---- Barrett WAM: the manual's DH table, written out independently of the generator ---------

WAM_MANUAL = [  # a, alpha, d, limits (WAM Arm User's Manual, tables 5 and 6)
    (0.0, -math.pi / 2, 0.0, (-2.6, 2.6)), (0.0, math.pi / 2, 0.0, (-2.0, 2.0)),
    (0.045, -math.pi / 2, 0.55, (-2.8, 2.8)), (-0.045, math.pi / 2, 0.0, (-0.9, 3.1)),
    (0.0, -math.pi / 2, 0.30, (-4.76, 1.24)), (0.0, math.pi / 2, 0.0, (-1.6, 1.6)),
    (0.0, 0.0, 0.06, (-3.0, 3.0)),
]


def _dh(theta: float, d: float, a: float, alpha: float) -> np.ndarray:
    ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
    return np.array([[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st],
                     [0, sa, ca, d], [0, 0, 0, 1.0]])


def wam_flange_dh(q: list[float]) -> np.ndarray:
    """Mounting plate -> flange by the manual's standard DH chain, shoulder 0.346 m up."""
    T = np.eye(4)
    T[2, 3] = 0.346
    for theta, (a, alpha, d, _) in zip(q, WAM_MANUAL):
        T = T @ _dh(theta, d, a, alpha)
    return T


def test_wam_limits_and_frames_match_manual() -> None:
    limits = _limits("wam")
    assert list(limits) == [f"j{i}" for i in range(1, 8)]
    for (lo, hi), (*_, manual) in zip(limits.values(), WAM_MANUAL):
        assert (lo, hi) == pytest.approx(manual, abs=1e-12)
    urdf = _urdf("wam")
    for frame in ("base_link", "shoulder", "tool_flange", "racket"):
        assert frame in urdf.link_map
    # Racket: blade centre 0.175 m beyond the flange along the handle (flange z).
    T = urdf.get_transform("racket", "tool_flange")
    assert T[:3, 3] == pytest.approx([0, 0, 0.175], abs=1e-12)


def test_wam_fk_equals_manual_dh_in_yourdfpy_and_placo() -> None:
    rng = np.random.default_rng(1)
    limits = _limits("wam")
    urdf = _urdf("wam")
    robot = placo.RobotWrapper(str(ROBOTS_DIR / "wam"), placo.Flags.ignore_collisions)
    flange = "tool_flange"
    worst = 0.0
    for _ in range(N_SAMPLES):
        q = _random_q(limits, rng)
        expected = wam_flange_dh(list(q.values()))
        urdf.update_cfg(q)
        by_yourdfpy = urdf.get_transform("tool_flange", "base_link")
        for j, v in q.items():  # by name: placo's joint order is its own
            robot.set_joint(j, v)
        robot.update_kinematics()
        by_placo = robot.get_T_world_frame(flange)
        for T in (by_yourdfpy, by_placo):
            worst = max(worst, float(np.abs(T[:3, 3] - expected[:3, 3]).max()))
            # Joint frames equal the DH frames, so the orientations agree too.
            np.testing.assert_allclose(T[:3, :3], expected[:3, :3], atol=1e-9)
    assert worst < 1e-6


def test_wam_zero_pose_is_straight_up() -> None:
    T = wam_flange_dh([0.0] * 7)
    assert T[:3, 3] == pytest.approx([0, 0, 0.346 + 0.55 + 0.30 + 0.06], abs=1e-12)


# ---- HOAP-3: the manual's arm chain in the torso frame, written out independently ---------

def _rot(axis: str, a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return {"x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
            "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
            "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])}[axis]


def hoap3_wrist(pitch: float, roll: float, yaw: float, elbow: float, side: int) -> np.ndarray:
    """Wrist point in base_link: shoulder pitch (y), roll (z), yaw (x, along the upper arm),
    elbow (y); upper arm 0.111 m, elbow -> wrist 0.171 m; torso 0.305 m up and 0.035 m ahead,
    shoulders 0.035 m behind it, 0.125 m above it, 0.111 m to the side (side = +1 left)."""
    shoulder = np.array([0.035, 0.0, 0.305]) + np.array([-0.035, side * 0.111, 0.125])
    R = _rot("y", pitch) @ _rot("z", roll) @ _rot("x", yaw)
    return shoulder + R @ (np.array([0.111, 0, 0]) + _rot("y", elbow) @ np.array([0.171, 0, 0]))


def test_hoap3_structure_and_limits() -> None:
    urdf = _urdf("hoap3")
    limits = _limits("hoap3")
    assert list(limits) == [f"{s}_{j}" for s in "rl" for j in ("shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow")]
    deg = math.pi / 180
    assert limits["r_shoulder_roll"] == pytest.approx((-96 * deg, 1 * deg))
    assert limits["l_shoulder_roll"] == pytest.approx((-1 * deg, 96 * deg))
    for s in "rl":
        assert limits[f"{s}_shoulder_pitch"] == pytest.approx((-91 * deg, 151 * deg))
        assert limits[f"{s}_elbow"] == pytest.approx((-115 * deg, 1 * deg))
    # The manual's 28 joints all exist (20 fixed in the drawing, the paper's 8 actuated).
    drawn = [f"{s}_{j}" for s in "rl" for j in ("hand_torsion", "fingers", "hip_yaw", "hip_roll", "hip_pitch",
                                                 "knee", "ankle_pitch", "ankle_roll")]
    drawn += ["head_torsion", "head_pitch", "head_roll", "waist_pitch"]
    assert len(drawn) + len(limits) == 28
    assert set(drawn) | set(limits) <= set(urdf.joint_map)
    for frame in ("r_hand", "l_hand", "torso", "head", "spoon"):
        assert frame in urdf.link_map
    # Zero pose: arms stretched forward, hands at (0.282, -/+0.111, 0.430) (docs/robots.md).
    urdf.update_cfg({j: 0.0 for j in limits})
    assert urdf.get_transform("r_hand", "base_link")[:3, 3] == pytest.approx([0.282, -0.111, 0.430], abs=1e-12)
    assert urdf.get_transform("l_hand", "base_link")[:3, 3] == pytest.approx([0.282, 0.111, 0.430], abs=1e-12)
    assert urdf.get_transform("torso", "base_link")[:3, 3] == pytest.approx([0.035, 0, 0.305], abs=1e-12)


def test_hoap3_fk_equals_manual_chain_in_yourdfpy_and_placo() -> None:
    rng = np.random.default_rng(2)
    limits = _limits("hoap3")
    urdf = _urdf("hoap3")
    robot = placo.RobotWrapper(str(ROBOTS_DIR / "hoap3"), placo.Flags.ignore_collisions)
    frames = {"r": "r_hand", "l": "l_hand"}
    worst = 0.0
    for _ in range(N_SAMPLES):
        q = _random_q(limits, rng)
        urdf.update_cfg(q)
        for j, v in q.items():
            robot.set_joint(j, v)
        robot.update_kinematics()
        for s, side in (("r", -1), ("l", 1)):
            expected = hoap3_wrist(*(q[f"{s}_{j}"] for j in ("shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow")), side)
            got_y = urdf.get_transform(f"{s}_hand", "base_link")[:3, 3]
            got_p = robot.get_T_world_frame(frames[s])[:3, 3]
            worst = max(worst, float(np.abs(got_y - expected).max()), float(np.abs(got_p - expected).max()))
    assert worst < 1e-6


def test_hoap3_positive_pitch_lowers_the_arm_and_negative_elbow_flexes() -> None:
    base = hoap3_wrist(0, 0, 0, 0, -1)
    assert hoap3_wrist(0.5, 0, 0, 0, -1)[2] < base[2]
    flexed = hoap3_wrist(0, 0, 0, -1.5, -1)
    assert flexed[0] < base[0] and flexed[2] > base[2]
    urdf = _urdf("hoap3")
    urdf.update_cfg({"r_shoulder_pitch": 0.5})
    assert urdf.get_transform("r_hand", "base_link")[2, 3] < 0.43


def test_robota_mouth_frame() -> None:
    urdf = _urdf("robota")
    assert urdf.actuated_joint_names == []
    T = urdf.get_transform("mouth", "base_link")
    assert T[:3, 3] == pytest.approx([0.07, 0.0, 0.28], abs=1e-12)


# ---- viser ----------------------------------------------------------------------------------

def test_all_urdfs_load_in_viser_without_mesh_files() -> None:
    viser = pytest.importorskip("viser")
    from viser.extras import ViserUrdf

    server = viser.ViserServer(port=0, verbose=False)
    try:
        for name in ROBOTS:
            urdf = _urdf(name)
            n_visuals = sum(len(link.visuals) for link in urdf.robot.links)
            handle = ViserUrdf(server, urdf, root_node_name=f"/{name}")
            assert len(handle._meshes) == n_visuals > 0  # every primitive became a mesh node
            if urdf.actuated_joint_names:
                lo, hi = handle.get_actuated_joint_limits()[urdf.actuated_joint_names[0]]
                assert lo < hi
                handle.update_cfg(np.zeros(len(urdf.actuated_joint_names)))
    finally:
        server.stop()


def test_the_robots_one_can_teach_are_the_rigs_with_effectors() -> None:
    import tomllib

    from teach_app import ROBOTS as TEACHABLE

    with_effectors = {p.parent.name for p in ROBOTS_DIR.glob("*/rig.toml") if tomllib.loads(p.read_text()).get("effectors")}
    assert set(TEACHABLE) == with_effectors and len(TEACHABLE) == len(set(TEACHABLE)) and TEACHABLE[0] == "wam"
