"""The command line: bad values exit 2 with one sentence before anything starts, sizes are
bounded, a path typed on the command line is trusted, and no error is raw Python text."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest

from teach_app.bench.session import synthetic_session
from teach_app.session import save_session
from teach_app.testing import HeadlessClient, served_url


def _cli(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "teach_app", *args], capture_output=True, text=True,
                          timeout=timeout, stdin=subprocess.DEVNULL)


def _one_sentence(stderr: str) -> str:
    last = stderr.strip().splitlines()[-1]
    assert "Traceback" not in stderr and last.endswith((".", ")")) or "error:" in last, stderr
    return last


@pytest.mark.parametrize("args, words", [
    (["serve", "--port", "-1"], "from 0 to 65535"), (["serve", "--port", "99999"], "from 0 to 65535"),
    (["serve", "--port", "http"], "from 0 to 65535"), (["serve", "--host", "256.1.1.1"], "not an IP address"),
    (["serve", "--host", "8.8.8.8"], "cannot listen"), (["serve", "--host", "bad host!"], "neither an IP address"),
    (["serve", "--allow-origin", "evil"], "not an origin"),
    (["reproduce", "x.h5", "--steps", "100000000"], "from 1 to 100000"),
    (["reproduce", "x.h5", "--steps", "0"], "from 1 to 100000"),
    (["reproduce", "x.h5", "--start", "0", "inf", "0"], "not a finite number"),
    (["fit", "x.h5", "--states", "100000"], "from 1 to 1000"),
])
def test_bad_values_are_refused_by_the_parser_with_a_sentence(args, words, capsys):
    from teach_app.cli import build_parser

    with pytest.raises(SystemExit) as exit_info:
        build_parser().parse_args(args)
    assert exit_info.value.code == 2
    assert words in capsys.readouterr().err.strip().splitlines()[-1]


@pytest.mark.parametrize("args, words", [(["--port", "99999"], "from 0 to 65535"),
                                         (["--host", "256.1.1.1"], "not an IP address")])
def test_bad_serve_options_exit_2_before_anything_starts(args, words, tmp_path):
    start = time.perf_counter()
    result = _cli(*args, "--sessions-dir", str(tmp_path), timeout=30)
    assert result.returncode == 2, (result.stdout, result.stderr)
    assert words in _one_sentence(result.stderr) and "Traceback" not in result.stderr
    assert "viser" not in result.stdout and time.perf_counter() - start < 20  # nothing was started


@pytest.fixture(scope="module")
def session_file(tmp_path_factory):
    from teach_app.learning.fitting import fit_frames, store_results

    path = tmp_path_factory.mktemp("cli") / "somewhere else.h5"
    session = synthetic_session("wam", n_demos=2, n_samples=40)
    store_results(session, fit_frames(session, n_states=2))
    save_session(session, path)
    return path


@pytest.mark.parametrize("args, words", [
    # A session the robot can follow (the synthetic one's random positions are out of reach,
    # which reproduce reports before it writes anything).
    (["reproduce", "{wam}", "--csv", "/nonexistent/folder/x.csv"], "cannot write /nonexistent/folder/x.csv"),
    (["export", "{f}", "--out", "{f}"], "cannot write"),
    (["fit", "/nonexistent/x.h5"], "there is no session file"),
    (["fit", "/dev/zero"], "character device"),
    (["fit", "/"], "folder"),
])
def test_command_errors_are_sentences_and_sizes_are_bounded(args, words, session_file, tmp_path):
    from teach_app.resources import SHIPPED_SESSIONS_DIR

    wam = tmp_path / "strokes copy.h5"
    wam.write_bytes((SHIPPED_SESSIONS_DIR / "wam_strokes.h5").read_bytes())
    args = [a.replace("{f}", str(session_file)).replace("{wam}", str(wam)) for a in args]
    result = _cli(*args)
    assert result.returncode == 2, (result.stdout, result.stderr)
    assert words in _one_sentence(result.stderr), result.stderr


def test_serve_opens_a_session_path_typed_on_the_command_line(session_file, tmp_path):
    proc = subprocess.Popen([sys.executable, "-m", "teach_app", "serve", "--port", "0", "--session",
                             str(session_file.resolve()), "--sessions-dir", str(tmp_path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        url, _ = served_url(proc)
        with HeadlessClient(url) as client:
            client.wait_for(lambda c: "/demos/1" in c.nodes, 10.0)
    finally:
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=30)
    assert proc.returncode == 0
