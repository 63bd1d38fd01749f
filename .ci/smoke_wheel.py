"""Smoke test of the built wheel: ``.ci/run`` runs it with a fresh venv's python from an empty folder.

It checks that teach_app runs from the wheel's own files (not a checkout), then: ``teach-app
--version``; both robots load and solve; ``teach-app fit`` on a shipped session; the server
starts, serves the example session, records a drag and autosaves it to the per-user sessions
folder; and nothing inside the installed package changed. Exits non-zero with the reason.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def check(condition: bool, message: str) -> None:
    if not condition:
        raise SystemExit(f"smoke test failed: {message}")


def package_files(root: Path) -> dict[str, str]:
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and "__pycache__" not in p.parts}


def teach_app_command(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    exe = Path(sys.executable).with_name("teach-app")
    return subprocess.run([str(exe), *args], capture_output=True, text=True, timeout=300, env=env)


def main() -> int:
    import teach_app
    from teach_app import resources
    from teach_app.kinematics import load_rig
    from teach_app.server.store import SHIPPED_EXAMPLES
    from teach_app.session import load_session
    from teach_app.testing import HeadlessClient

    venv, here = Path(sys.prefix).resolve(), Path.cwd()
    check(Path(teach_app.__file__).resolve().is_relative_to(venv), f"teach_app imported from {teach_app.__file__}")
    check(resources.CHECKOUT is None and resources.DATA_ROOT == resources.PACKAGE_DIR / "_data",
          f"data read from {resources.DATA_ROOT}, not the wheel's teach_app/_data")
    check(not any(here.iterdir()), f"{here} is not empty")
    before = package_files(resources.PACKAGE_DIR)
    print(f"teach_app {teach_app.__version__} from {resources.PACKAGE_DIR} ({len(before)} files)")

    version = teach_app_command("--version")
    check(version.returncode == 0 and version.stdout.strip() == f"teach-app {teach_app.__version__}"
          == f"teach-app {importlib.metadata.version('teach_app')}", f"--version: {version.stdout!r} {version.stderr!r}")

    for robot, effector in (("wam", "racket"), ("hoap3", "spoon")):
        rig = load_rig(robot)
        check(rig.urdf_path.resolve().is_relative_to(venv), f"{robot}'s URDF is {rig.urdf_path}")
        target = rig.fk(rig.ready_q)[effector]
        target[2, 3] += 0.03
        result = rig.solve({effector: target})
        check(result.errors[effector] < 1e-3, f"{robot}: IK error {result.errors[effector]} m")
        print(f"{robot}: {len(rig.joint_names)} joints, IK to 3 cm up within {1000 * result.errors[effector]:.2g} mm")

    feeding = resources.SHIPPED_SESSIONS_DIR / SHIPPED_EXAMPLES["hoap3"][0]
    fitted = teach_app_command("fit", str(feeding), "--states", "4", "--out", "fed.h5")
    check(fitted.returncode == 0, f"teach-app fit: {fitted.stdout} {fitted.stderr}")
    models = load_session(here / "fed.h5").models
    check(set(models) == {"plate", "mouth"} and all(m.means.shape[0] == 4 for m in models.values()),
          f"teach-app fit stored {({f: m.means.shape for f, m in models.items()})}")
    print(f"teach-app fit {feeding.name} --states 4: models {sorted(models)}")

    env = {**os.environ, "XDG_DATA_HOME": str(here / "xdg")}
    example = load_session(resources.SHIPPED_SESSIONS_DIR / SHIPPED_EXAMPLES["wam"][0])
    n = len(example.demonstrations)
    server = subprocess.Popen([str(Path(sys.executable).with_name("teach-app")), "--port", "0"],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    try:
        lines: list[str] = []
        deadline = time.monotonic() + 120
        while not any("open http://" in line for line in lines):
            line = server.stdout.readline()
            check(bool(line) and time.monotonic() < deadline, f"teach-app did not start: {''.join(lines)}")
            lines.append(line)
        url = lines[-1].split("open ")[-1].split()[0]
        gizmo = "/gizmos/wam/racket"
        with HeadlessClient(url) as client:
            client.wait_for(lambda c: f"/demos/{n - 1}" in c.nodes and gizmo in c.nodes, timeout=30.0)
            check(f"/demos/{n}" not in client.nodes, f"the page shows more than the example's {n} demonstrations")
            help_text = [e.get("_markdown", "") for e in client.gui.values()]
            check(any("Teach by dragging" in str(t) for t in help_text), "the Help panel lacks static/help.md")
            start = np.asarray(client.nodes[gizmo]["position"])
            client.drag(gizmo, start + np.linspace(0.0, 1.0, 21)[:, None] * [0.0, 0.12, 0.04])
            client.wait_for(lambda c: f"/demos/{n}" in c.nodes, timeout=30.0)
        print(f"server at {url}: the example's {n} demonstrations, one more recorded by a drag")
    finally:
        server.send_signal(signal.SIGINT)
        out, _ = server.communicate(timeout=60)
    check(server.returncode == 0, f"teach-app exited with {server.returncode}: {out}")
    saved = sorted((here / "xdg" / "teach_app" / "sessions").glob("wam-*.h5"))
    check(len(saved) == 1 and len(load_session(saved[0]).demonstrations) == n + 1,
          f"autosave: {saved} in the per-user sessions folder")
    print(f"autosaved to {saved[0].relative_to(here)}")
    after = package_files(resources.PACKAGE_DIR)
    changed = sorted(k for k in before.keys() | after.keys() if before.get(k) != after.get(k))
    check(not changed, f"files inside the installed package changed: {changed}")
    print("smoke test of the wheel: passed")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
