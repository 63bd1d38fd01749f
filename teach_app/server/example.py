"""The built-in example sessions: a few demonstrations made by scripted drags through the real IK.

Until the experiments ship their recorded sessions, the app opens on these so that a first
visitor sees demonstrations at once. Each is made exactly like a browser drag: gizmo targets
every 50 ms (with a little timing jitter), IK from the last solution, the reached poses and
joint angles fed to :class:`~teach_app.recording.DemonstrationRecorder`. Generated once and
saved as ``example_<robot>.h5`` in the generated examples' folder (``<sessions folder>/.examples``,
:class:`~teach_app.server.store.SessionStore`), where it is known as an example.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from teach_app.robot import Rig, load_rig
from teach_app.poses import matrix_to_pose
from teach_app.recording import DemonstrationRecorder, Recording
from teach_app.session import Session, save_session

#: Update interval of a browser drag, seconds.
INTERVAL = 0.05


def scripted_recording(rig: Rig, effector: str, targets: np.ndarray, *, dt: float = 0.01,
                       seed: int = 0) -> Recording:
    """Record a drag of ``effector`` through ``targets (N, 4, 4)`` world poses, one per 50 ms."""
    rng = np.random.default_rng(seed)
    recorder = DemonstrationRecorder(dt=dt)
    recorder.begin_segment()
    poses = rig.fk(rig.q)
    recorder.add(0.0, {e: matrix_to_pose(T) for e, T in poses.items()}, rig.q)
    t = 0.0
    for target in targets:
        t += INTERVAL + rng.uniform(-0.008, 0.008)
        result = rig.solve({effector: target})
        recorder.add(t, {e: matrix_to_pose(T) for e, T in result.poses.items()}, result.q)
    return recorder.finish()


def _stroke_targets(rig: Rig, variant: int) -> np.ndarray:
    """A forehand stroke of the WAM's racket past the ball: an arc of about 0.4 m in 1.2 s."""
    start = rig.fk(rig.ready_q)["racket"]
    ball = rig.landmarks["ball"].pose[:3, 3]
    s = np.linspace(0.0, 1.0, 25)[:, None]
    smooth = 0.5 - 0.5 * np.cos(np.pi * s)  # Slow start and end, like a person's stroke.
    side = np.array([0.0, 1.0, 0.0]) * (0.22 + 0.03 * variant)
    lift = np.array([0.0, 0.0, 0.06 + 0.02 * variant]) * np.sin(np.pi * s)
    centre = start[:3, 3] + 0.5 * (ball - start[:3, 3]) * np.array([1.0, 0.0, 0.3])
    positions = centre - side + 2 * side * smooth + lift
    out = np.repeat(start[None], len(s), axis=0)
    out[:, :3, 3] = positions
    return out


def _feeding_targets(rig: Rig, variant: int) -> np.ndarray:
    """The HOAP-3's spoon from above the plate up to Robota's mouth, in about 1.2 s."""
    plate = rig.landmarks["plate"].pose[:3, 3] + np.array([0.0, 0.0, 0.04])
    mouth = rig.landmarks["mouth"].pose[:3, 3] - np.array([0.05, 0.0, 0.0])
    s = np.linspace(0.0, 1.0, 25)[:, None]
    smooth = 0.5 - 0.5 * np.cos(np.pi * s)
    arc = np.array([-0.02, 0.0, 0.06 + 0.01 * variant]) * np.sin(np.pi * s)
    out = np.repeat(np.eye(4)[None], len(s), axis=0)
    out[:, :3, 3] = plate + (mouth - plate) * smooth + arc
    return out


def build_example_session(robot: str, *, n_demonstrations: int = 3) -> Session:
    """A session of ``robot`` with a few scripted demonstrations (WAM strokes, HOAP-3 feeding)."""
    rig = load_rig(robot)
    session = Session.new(robot)
    make, effector = {"wam": (_stroke_targets, "racket"), "hoap3": (_feeding_targets, "spoon")}[robot]
    landmarks = {name: matrix_to_pose(lm.pose) for name, lm in rig.landmarks.items()}
    for k in range(n_demonstrations):
        rig.reset(rig.ready_q)
        if robot == "hoap3":  # Start at the plate, as a person would take the spoon there first.
            rig.solve({effector: _feeding_targets(rig, k)[0][:3, 3]})
        recording = scripted_recording(rig, effector, make(rig, k), seed=k)
        session.add_demonstration(recording.t, recording.poses, recording.joints, landmarks,
                                  name=f"example {k + 1}", source="script")
    return session


def example_session_path(robot: str, sessions_dir: Path) -> Path:
    """``sessions_dir/example_<robot>.h5`` (the store passes its generated examples' folder),
    generated and saved on first use."""
    path = Path(sessions_dir) / f"example_{robot}.h5"
    if not path.is_file():
        save_session(build_example_session(robot), path)
    return path
