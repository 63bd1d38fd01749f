"""Fuzz: hostile session files (crafted with h5py by teach_app.bench._hostile) and special
files, through load_session, the command line and the page's upload.

Each must give a SessionError naming the field, in under 2 s and 300 MB, never a crash, a hang
or a traceback, and leave the current work untouched. The loads run in one worker process that
measures its own peak memory (VmHWM, reset through /proc/self/clear_refs before each load)
so that a crash or a hang of libhdf5 cannot take the test down with it.
"""

from __future__ import annotations

import hashlib
import queue
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from teach_app.bench._hostile import CASES, Case, craft
from teach_app.testing import HeadlessClient, running_app

SECONDS = 2.0
MEGABYTES = 300.0

WORKER = r"""
import sys, time, tracemalloc
from teach_app.bench._hostile import reset_peak, status_kb as kb
from teach_app.session import load_session, SessionError

print("ready", flush=True)
for line in sys.stdin:
    path = line.rstrip("\n")
    exact = reset_peak()
    before = kb("VmRSS")
    tracemalloc.start()
    start = time.perf_counter()
    try:
        load_session(path)
        out = "LOADED -"
    except SessionError as exc:
        out = "SessionError " + str(exc)
    except BaseException as exc:
        out = f"OTHER {type(exc).__name__}: {exc}"
    seconds = time.perf_counter() - start
    python_peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    grown = (kb("VmHWM") - before) / 1024 if exact else -1.0
    print(f"{seconds:.4f} {grown:.1f} {python_peak / 2**20:.1f} " + out.replace("\n", " "), flush=True)
"""


@pytest.fixture(scope="module")
def cases(tmp_path_factory) -> list[Case]:
    return craft(tmp_path_factory.mktemp("hostile"))


def _digest(path: Path) -> str | None:
    return hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else None


def test_every_hostile_file_is_refused_fast_small_and_naming_the_field(cases):
    digests = {c.path: _digest(c.path) for c in cases}
    proc = subprocess.Popen([sys.executable, "-c", WORKER], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, bufsize=1)
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=lambda: [lines.put(x) for x in proc.stdout], daemon=True).start()
    failures, seen = [], set()
    try:
        assert lines.get(timeout=60).strip() == "ready"
        proc.stdin.write(f"{cases[0].path.parent / 'valid.h5'}\n")  # warm up: the first load imports
        proc.stdin.flush()                                             # the model's checks (scipy)
        assert "LOADED" in lines.get(timeout=60)
        for case in cases:
            proc.stdin.write(f"{case.path}\n")
            proc.stdin.flush()
            try:
                reply = lines.get(timeout=30).rstrip("\n")
            except queue.Empty:
                pytest.fail(f"{case.name}: the load did not return (the worker crashed or hung): "
                            f"{proc.poll()=}")
            seconds, grown, python_mb, kind, message = reply.split(" ", 4)
            seen.add(case.name)
            if kind != "SessionError":
                failures.append(f"{case.name}: {kind} {message}")
            elif case.expect.lower() not in message.lower() or not message.endswith("."):
                failures.append(f"{case.name}: the message does not name {case.expect!r}: {message}")
            if float(seconds) > SECONDS:
                failures.append(f"{case.name}: took {seconds} s")
            if float(grown) > MEGABYTES or float(python_mb) > MEGABYTES:
                failures.append(f"{case.name}: grew by {grown} MB ({python_mb} MB of Python objects)")
    finally:
        proc.stdin.close()
        proc.wait(timeout=30)
    assert proc.returncode == 0, proc.stderr.read()[-2000:]
    assert failures == [], "\n".join(failures)
    assert seen >= set(CASES) | {"fifo", "folder", "symlink_to_fifo"}
    assert all(_digest(p) == d for p, d in digests.items()), "a load modified a file"


def _cli(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "teach_app", *args], capture_output=True, text=True,
                          timeout=timeout, stdin=subprocess.DEVNULL)


@pytest.mark.parametrize("name, command", [
    ("virtual_outside", "fit"), ("external_storage", "export"), ("external_link_to_fifo", "reproduce"),
    ("inflating_chunk", "fit"), ("huge_fixed_string", "export"), ("settings_bic_is_a_list", "reproduce"),
    ("settings_pos_dims_out_of_range", "fit"), ("fifo", "reproduce"), ("device /dev/zero", "fit")])
def test_the_command_line_refuses_them_with_one_sentence(cases, name, command, tmp_path):
    case = next((c for c in cases if c.name == name), None)
    if case is None:
        pytest.skip(f"{name} cannot be made here")
    extra = {"fit": ["--states", "2", "--out", str(tmp_path / "out.h5")], "reproduce": ["--steps", "5"],
             "export": ["--out", str(tmp_path / "out")]}[command]
    result = _cli(command, str(case.path), *extra)
    assert result.returncode == 2, (result.stdout, result.stderr)
    err = result.stderr.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1 and err.endswith("."), err
    assert case.expect.lower() in err.lower(), err
    assert not (tmp_path / "out.h5").exists() and not (tmp_path / "out").exists()


def test_serve_refuses_a_hostile_session_before_serving(cases, tmp_path):
    for name in ("fifo", "virtual_inside"):
        case = next(c for c in cases if c.name == name)
        result = _cli("serve", "--port", "0", "--session", str(case.path), "--sessions-dir", str(tmp_path))
        err = [line for line in result.stdout.splitlines() if line.startswith("teach-app:")][-1]
        assert result.returncode == 2 and case.expect.lower() in err.lower() and err.endswith("."), result.stdout
        assert "Traceback" not in result.stderr and "viser" not in result.stdout  # refused before serving


def test_the_page_refuses_hostile_uploads_and_keeps_the_session(cases, tmp_path):
    uploads = [c for c in cases if c.path.is_file() and c.path.suffix == ".h5"]
    with running_app(robot="wam", new=True, sessions_dir=tmp_path) as app:
        session = app.session
        with HeadlessClient(app.url) as client:
            for case in uploads:
                data = case.path.read_bytes()
                filename = f"{case.name}.h5"
                before = len(client.notifications)
                start = time.perf_counter()
                client.upload("Load session", filename, data)
                client.wait_for(lambda c: any(n["title"] == "Error" and filename in n["body"]
                                              for n in c.notifications[before:]), 10.0)
                elapsed = time.perf_counter() - start
                note = next(n["body"] for n in client.notifications[before:] if filename in n["body"])
                assert case.expect.lower() in note.lower(), note
                assert elapsed < SECONDS + 1.0, f"{case.name}: {elapsed:.2f} s"  # + the upload itself
                assert app.session is session
            assert app.server.gui._current_file_upload_states == {}
        assert app.session is session and not session.demonstrations
    assert not any(p.name.endswith(".bak") for p in tmp_path.iterdir())
