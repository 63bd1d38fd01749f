"""A headless client for the teaching server: speaks viser's websocket protocol like a browser.

Tests and user scripts drive the app through it exactly as a person would through the page::

    import numpy as np
    from teach_app.testing import HeadlessClient

    with HeadlessClient("http://127.0.0.1:8080") as client:
        n = sum(name.startswith("/demos/") for name in client.nodes)  # demonstrations drawn
        start = client.nodes["/gizmos/wam/racket"]["position"]
        path = start + np.linspace(0.0, 1.0, 21)[:, None] * [0.0, 0.15, 0.05]
        client.drag("/gizmos/wam/racket", path)          # 1 s, an update every 50 ms
        client.wait_for(lambda c: f"/demos/{n}" in c.nodes, timeout=5.0)  # the new one's line
        client.set("Session name", "strokes")
        client.click("Save session")                     # -> <sessions folder>/strokes.h5
        client.wait_for(lambda c: "Saved strokes.h5" in c.gui_value("Status"), timeout=5.0)

:mod:`~teach_app.testing.client` is the client, :mod:`~teach_app.testing.wire` the decoding of
the server's websocket frames.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

from teach_app.testing.client import DRAG_INTERVAL_S, UPLOAD_CHUNK_BYTES, HeadlessClient, page_origin
from teach_app.testing.wire import decode_frame

__all__ = ["DRAG_INTERVAL_S", "UPLOAD_CHUNK_BYTES", "HeadlessClient", "decode_frame", "page_origin", "running_app",
           "served_url"]


@contextlib.contextmanager
def running_app(**options: Any) -> Iterator[Any]:
    """A :class:`~teach_app.server.app.TeachingServer` on an ephemeral port for a script or a
    test; closed (autosaved, stopped) on exit. ``options`` go to the server, e.g.
    ``robot="wam", new=True, sessions_dir=tmp``."""
    from teach_app.server.app import TeachingServer

    app = TeachingServer(port=0, **options)
    try:
        yield app
    finally:
        app.close()


def served_url(proc: Any) -> tuple[str, list[str]]:
    """The page's address a ``teach-app`` started with ``subprocess.Popen(..., stdout=PIPE,
    text=True)`` prints (its line ``open http://...``), and the lines read up to it; raises
    ``RuntimeError`` with them when the process exits first."""
    lines: list[str] = []
    while not any("open http://" in line for line in lines):
        line = proc.stdout.readline()
        if not line:
            stderr = proc.stderr.read() if proc.stderr is not None else ""
            raise RuntimeError(f"teach-app exited early: {lines} {stderr}")
        lines.append(line)
    return lines[-1].split("open ")[-1].split()[0], lines
