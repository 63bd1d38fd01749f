"""The teaching server (viser): ``teach-app`` / ``teach-app serve``.

:class:`TeachingServer` is the app (every user action is a method); :func:`serve` runs it
from the command line until Ctrl-C.
"""

from __future__ import annotations

import argparse
import signal
import threading
import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from teach_app.server.app import TeachingServer

__all__ = ["TeachingServer", "serve"]


def __getattr__(name: str):  # Lazy: importing the package must not start placo or viser.
    if name == "TeachingServer":
        from teach_app.server.app import TeachingServer

        return TeachingServer
    raise AttributeError(name)


def serve(args: argparse.Namespace) -> int:
    """Run the server with the CLI's ``--host --port --robot --session --new --sessions-dir``.

    Prints the URL actually used (a busy port moves to the next free one); only that page
    (and ``--allow-origin`` pages) may connect. Blocks until
    Ctrl-C or SIGTERM, then autosaves unsaved work and stops cleanly. Returns the exit code.
    """
    from teach_app.server.app import TeachingServer
    from teach_app.session import SessionError

    started = time.perf_counter()
    try:
        app = TeachingServer(host=args.host, port=args.port, robot=args.robot, session=args.session,
                             new=args.new, sessions_dir=args.sessions_dir,
                             allow_origins=getattr(args, "allow_origin", ()))
    except (SessionError, ValueError) as exc:
        print(f"teach-app: {exc}")
        return 2
    except OSError as exc:
        where = f" {exc.filename}" if exc.filename else ""
        print(f"teach-app: cannot start: {exc.strerror or exc}{where}.")
        return 2
    if app.port != args.port and args.port != 0:
        print(f"teach-app: port {args.port} is busy; using {app.port}.")
    print(f"teach-app: {app.robot} ready in {time.perf_counter() - started:.1f} s; open {app.url}", flush=True)
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        while not stop.wait(0.5):
            pass
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        print("teach-app: stopping (autosaving unsaved work)...", flush=True)
        app.close()
    return 0
