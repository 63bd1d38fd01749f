"""Crash safety: SIGKILL a process while it saves/autosaves; the file is always old or new.

Full saves: a child alternately saves sessions A and B (100 demonstrations x 2000 samples;
same demonstrations, different notes) over one target and is killed with SIGKILL at 30 random
moments. Afterwards the target loads as exactly A or B (the last acknowledged save or the one
in progress), its .bak loads too, and the load removes every temporary file the kill left. Autosaves: a child adds demonstrations
and autosaves (with a full save now and then); after each kill the loaded session holds
every acknowledged demonstration, bit for bit, and at most the one in progress besides.
"""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from teach_app.bench.session import rig_names, synthetic_demonstration, synthetic_session
from teach_app.session import (
    autosave, backup_path, load_session, robot_joint_names, save_session, session_differences,
)

pytestmark = pytest.mark.slow


def _temporary_files(folder: Path) -> list[str]:
    names = [p.name for p in folder.iterdir()]
    journal = [p for p in folder.iterdir() if p.name.endswith(".journal") and p.is_dir()]
    for j in journal:
        names += [q.name for q in j.iterdir()]
    return [n for n in names if ".tmp-" in n]


def _run_and_kill(work: Callable[[Callable[[str], None]], None], delay: float) -> list[str]:
    """Fork a child running ``work(ack)``, SIGKILL it after ``delay`` s; its acknowledgements.

    A forked child starts at once with the parent's sessions in memory, so each of the many
    kills costs no interpreter start-up; the kill is a real SIGKILL of a real process.
    """
    read_fd, write_fd = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: never returns into pytest
        try:
            os.close(read_fd)
            work(lambda line: os.write(write_fd, (line + "\n").encode()))
        finally:
            os._exit(1)
    os.close(write_fd)
    time.sleep(delay)
    os.kill(pid, signal.SIGKILL)
    _, status = os.waitpid(pid, 0)
    with os.fdopen(read_fd, "rb") as fh:
        out = fh.read().decode()
    assert os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL
    return out.split("\n")[:-1]


def test_sigkill_during_full_saves_leaves_old_or_new(tmp_path):
    rng = np.random.default_rng(7)
    b = synthetic_session("wam", n_demos=100, n_samples=2000, seed=2)
    b.notes = "session B"
    save_session(b, tmp_path / "b.h5")
    b = load_session(tmp_path / "b.h5")
    a = load_session(tmp_path / "b.h5")
    a.notes = "session A"
    folder = tmp_path / "target"
    folder.mkdir()
    target = folder / "target.h5"
    save_session(b, target)
    save_session(a, target)  # the second save leaves B as the .bak, even if the first child dies at once
    last = "A"
    for kill in range(30):
        def saver(ack):
            while True:
                for name, session in (("B", b), ("A", a)):
                    save_session(session, target)
                    ack("saved " + name)

        acks = _run_and_kill(saver, float(rng.uniform(0.0, 0.4)))
        acked = [x.split()[1] for x in acks if x.startswith("saved ")]
        last = acked[-1] if acked else last
        in_progress = "A" if last == "B" else "B"
        loaded = load_session(target)
        got = [n for n, s in (("A", a), ("B", b)) if session_differences(s, loaded) == []]
        assert got in ([last], [in_progress]), f"kill {kill}: loaded {got}, last acknowledged {last}"
        last = got[0]  # the next child starts from what is on disk
        assert _temporary_files(folder) == [], f"kill {kill}: temporary files left after load"
        if kill % 5 == 0:
            bak = load_session(backup_path(target))
            assert any(session_differences(s, bak) == [] for s in (a, b)), f"kill {kill}: bad .bak"


def test_sigkill_during_autosaves_keeps_every_acknowledged_demonstration(tmp_path):
    rng = np.random.default_rng(8)
    n_samples = 500
    target = tmp_path / "auto.h5"
    save_session(synthetic_session("wam", n_demos=3, n_samples=n_samples, seed=3), target)
    effectors, landmarks = rig_names("wam")
    joints = list(robot_joint_names("wam"))
    stored, recovered = 3, 0
    for kill in range(10):
        def autosaver(ack):
            session = load_session(target)
            k = len(session.demonstrations)
            while True:
                session.add_demonstration(**synthetic_demonstration(
                    np.random.default_rng(1000 + k), n_samples, effectors, joints, landmarks), name=f"d{k}")
                k += 1
                (save_session if k % 4 == 0 else autosave)(session, target)
                ack(f"stored {k}")

        acks = _run_and_kill(autosaver, float(rng.uniform(0.0, 0.3)))
        acked = [int(x.split()[1]) for x in acks if x.startswith("stored ")]
        stored = acked[-1] if acked else stored
        loaded = load_session(target)
        n = len(loaded.demonstrations)
        recovered += loaded.recovered_from_autosave
        assert n in (stored, stored + 1), f"kill {kill}: {n} demonstrations, {stored} acknowledged"
        for k in range(3, n):
            expected = synthetic_demonstration(np.random.default_rng(1000 + k), n_samples,
                                               effectors, joints, landmarks)
            demo = loaded.demonstrations[k]
            assert demo.name == f"d{k}"
            np.testing.assert_array_equal(demo.poses["racket"], expected["poses"]["racket"])
            np.testing.assert_array_equal(demo.joints[joints[0]], expected["joints"][joints[0]])
        assert _temporary_files(tmp_path) == [], f"kill {kill}: temporary files left after load"
        stored = n
    assert stored > 3 + 5 and recovered >= 1  # progress was made, and through the journal
