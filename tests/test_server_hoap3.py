"""The teaching server with HOAP-3: the spoon gizmo, and landmarks recorded with demonstrations."""

from __future__ import annotations

import numpy as np
import pytest

from teach_app.kinematics import load_rig
from teach_app.poses import matrix_to_pose
from teach_app.testing import HeadlessClient, running_app

SPOON = "/gizmos/hoap3/spoon"


@pytest.fixture()
def app(tmp_path):
    with running_app(robot="hoap3", new=True, sessions_dir=tmp_path) as server:
        yield server


def test_spoon_drag_records_and_a_landmark_drag_changes_the_next_demonstration(app):
    rig = load_rig("hoap3")
    with HeadlessClient(app.url) as client:
        nodes = client.nodes
        assert {SPOON, "/gizmos/hoap3/l_hand", "/landmarks/plate", "/landmarks/mouth"} <= set(nodes)
        assert any(n.startswith("/landmarks/mouth/robota/") for n in nodes)  # Robota rides on its mouth
        hand = [n for n in nodes if n.startswith("/robot/") and n.endswith("/r_hand")][0]
        before = client.world_transform(hand)
        start = nodes[SPOON]["position"]
        client.drag(SPOON, start + np.linspace(0.0, 1.0, 21)[:, None] * [0.03, 0.04, 0.05])
        client.wait_for(lambda c: "/demos/0" in c.nodes, 10.0)
        assert not np.allclose(before, client.world_transform(hand), atol=1e-4)
        spoon = [n for n in nodes if n.startswith("/robot/") and n.endswith("/spoon")][0]
        assert np.allclose(client.world_transform(spoon), app.rig.fk(app.q)["spoon"], atol=1e-6)
        first = app.session.demonstrations[0]
        assert 120 <= first.n_samples <= 140 and np.allclose(np.diff(first.t), 0.01, atol=1e-9)
        fk = np.array([matrix_to_pose(rig.fk({j: first.joints[j][k] for j in rig.joint_names})["spoon"])
                       for k in range(first.n_samples)])
        assert np.max(np.linalg.norm(fk[:, :3] - first.poses["spoon"][:, :3], axis=1)) < 1e-3
        assert np.allclose(first.landmarks["plate"][:3], rig.landmarks["plate"].pose[:3, 3])

        plate = client.nodes["/landmarks/plate"]["position"]
        moved = plate + np.array([0.03, -0.04, 0.0])
        client.drag("/landmarks/plate", np.linspace(plate, moved, 6))
        start = client.nodes[SPOON]["position"]
        client.drag(SPOON, start + np.linspace(0.0, 1.0, 21)[:, None] * [-0.03, -0.04, -0.05])
        client.wait_for(lambda c: "/demos/1" in c.nodes, 10.0)
        second = app.session.demonstrations[1]
        assert np.allclose(second.landmarks["plate"][:3], moved, atol=1e-9)
        assert np.allclose(first.landmarks["plate"][:3], rig.landmarks["plate"].pose[:3, 3])
        assert np.allclose(second.landmarks["mouth"], first.landmarks["mouth"])
        # The plate prop moved with its landmark.
        assert np.allclose(client.world_transform("/landmarks/plate/plate")[:2, 3],
                           moved[:2] + (rig.props[[p.name for p in rig.props].index("plate")].pose[:2, 3]
                                        - rig.landmarks["plate"].pose[:2, 3]), atol=1e-6)


def test_moving_the_mouth_moves_robota(app):
    with HeadlessClient(app.url) as client:
        body = [n for n in client.nodes if n.startswith("/landmarks/mouth/robota/") and n.endswith("/body")][0]
        before = client.world_transform(body)
        app.move_landmark("mouth", app.landmark_poses()["mouth"][:3] + [0.05, 0.0, 0.02])
        client.wait_for(lambda c: np.allclose(c.world_transform(body)[:3, 3] - before[:3, 3],
                                              [0.05, 0.0, 0.02], atol=1e-6), 5.0)
    assert np.allclose(app.session.landmarks["mouth"][:3] - app.rig.landmarks["mouth"].pose[:3, 3],
                       [0.05, 0.0, 0.02])
