"""The ``teach-app`` command line.

``teach-app`` alone is ``teach-app serve``: the teaching server on http://127.0.0.1:8080.
``fit``, ``reproduce`` and ``export`` work on session files without a browser
(:mod:`teach_app.cli.commands`).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from teach_app import ROBOTS, __version__, limit_blas_threads
from teach_app.resources import SHIPPED_SESSIONS_DIR, default_sessions_dir
from teach_app.cli.checks import host_address, origin, port_number


def _add_serve_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", type=host_address, default="127.0.0.1",
                        help="interface to bind (default 127.0.0.1: this machine only; 0.0.0.0: every interface)")
    parser.add_argument("--port", type=port_number, default=8080,
                        help="port from 0 to 65535 (default 8080; a busy port moves to the next free one; 0: any free port)")
    parser.add_argument("--allow-origin", type=origin, action="append", default=[], metavar="ORIGIN",
                        help="also accept the web page ORIGIN (e.g. http://192.168.1.5:8080, as the browser "
                             "shows it; * for any page): only for deliberate remote use, since a page allowed "
                             "here can read and drive the session (default: only this server's own page)")
    parser.add_argument("--robot", choices=ROBOTS, default=None, help="robot to open (default: the session's)")
    parser.add_argument("--session", default=None, help="session file (.h5) to open")
    parser.add_argument("--new", action="store_true", help="start with an empty session instead of the example")
    parser.add_argument("--sessions-dir", default=None,
                        help="folder for saved and autosaved sessions (default: $XDG_DATA_HOME/teach_app/sessions, "
                             f"else ~/.local/share/teach_app/sessions; here {default_sessions_dir()})")


def _folders() -> str:
    return (f"Sessions are saved and autosaved to --sessions-dir, by default {default_sessions_dir()} "
            "($XDG_DATA_HOME/teach_app/sessions, else ~/.local/share/teach_app/sessions). The example "
            f"sessions shipped with teach_app are read-only, in {SHIPPED_SESSIONS_DIR}.")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="teach-app", epilog=_folders(), description=(
        "Robot programming by demonstration in the browser: the teaching page (serve, the default: "
        "http://127.0.0.1:8080) and commands on session files."))
    parser.add_argument("--version", action="version", version=f"teach-app {__version__}")
    sub = parser.add_subparsers(dest="command")
    serve = sub.add_parser("serve", help="run the teaching server (the default)", epilog=_folders())
    _add_serve_arguments(serve)
    from teach_app.cli.commands import add_arguments

    add_arguments(sub)
    bench = sub.add_parser("bench", help="run a benchmark and print a table and JSON")
    bench.add_argument("name", help="benchmark name (model, lasa, fidelity, ik, session, server, learning)")
    bench.add_argument("args", nargs=argparse.REMAINDER, help="the benchmark's own options")
    experiment = sub.add_parser("experiment", help="run one of the paper's experiments")
    experiment.add_argument("name", choices=("strokes", "feeding"))
    experiment.add_argument("args", nargs=argparse.REMAINDER, help="the experiment's own options")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    limit_blas_threads()
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    if not argv or argv[0].startswith("-") and argv[0] not in ("-h", "--help", "--version"):
        argv = ["serve", *argv]
    args = parser.parse_args(argv)  # bad options: a sentence and exit 2, before anything starts
    try:
        return _run(parser, args)
    except KeyboardInterrupt:
        print("teach-app: interrupted.", file=sys.stderr)
        return 130


def _run(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    if args.command == "bench":
        from teach_app import bench

        return bench.run(args.name, args.args)
    if args.command == "experiment":
        from teach_app import experiments

        return experiments.run(args.name, args.args)
    if args.command in ("fit", "reproduce", "export"):
        from teach_app.cli import commands

        return commands.run(args)
    if args.command == "serve":
        from teach_app.server import serve

        return int(serve(args) or 0)
    parser.print_help()
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
