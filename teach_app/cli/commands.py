"""Headless commands on session files: ``teach-app fit``, ``teach-app reproduce``, ``teach-app export``.

The same steps as the teaching page, without a browser: ``fit`` learns one task-parameterized
HMM over the landmark frames (``--fusion per-frame``: one HMM per landmark frame, K chosen by a
criterion, or fixed) and stores the models in the session
(:func:`teach_app.learning.fitting.fit_session`); :func:`reproduce_session` reproduces from a
start point with the landmarks where the session has them, turns the motion into joint angles
by IK and adds it to the session; :func:`export_session` writes the demonstrations (CSV or NPZ)
and the reproductions' joint trajectories (CSV). A session file is only written where
``--out`` says, atomically (the previous file becomes ``.bak``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from teach_app.cli.checks import bounded_int, finite_float
from teach_app.session.checks import MAX_REPRODUCTION_STEPS, MAX_STATES
from teach_app.session.fusion import FUSIONS

# The fit, the IK and the reproduction (scipy, placo, pinocchio) are imported where they are
# used, so that building the command line (``teach-app --help``) stays quick.
if TYPE_CHECKING:
    from teach_app.learning.reproduction import Played
    from teach_app.session import Session


def __getattr__(name: str):
    # ``teach_app.cli.commands.fit_session`` is the fit's own function, imported when first asked
    # for (it needs scipy; building the command line must not).
    if name == "fit_session":
        from teach_app.learning.fitting import fit_session

        return fit_session
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


#: ``teach-app fit --criterion`` choices: :data:`teach_app.model.selection.CRITERIA`, spelled out
#: here so that building the command line imports no model (a test checks they agree).
FIT_CRITERIA = ("reproduction", "bic", "bic-effective", "bic-resampled", "heldout", "heldout-reproduction")
#: ``teach-app reproduce --controller`` choices; "auto" is the model's default.
CONTROLLERS = ("auto", "lqr", "extended", "basic")


def reproduce_session(session: Session, start: np.ndarray | None = None, *, n_steps: int | None = None,
                      controller: str | None = None) -> Played:
    """Reproduce from ``start (3,)`` (world, m; default the demonstrations' mean start) with the
    session's models and landmark poses, with joint angles by IK from the robot's ready pose, as
    the page's Reproduce does (:mod:`teach_app.learning.reproduction`; ``controller`` None: the
    model's default, "lqr" for a TP-HMM, else "extended"); the result is added to
    ``session.reproductions``. Raises ``ValueError`` saying what to do (no model, bad start)."""
    from teach_app.learning import reproduction
    from teach_app.robot import load_rig

    models = reproduction.stored_models(session)
    reproduction.check_models(models, n_steps=n_steps)  # before the rig: a quick answer
    rig = load_rig(session.robot)
    item = reproduction.roll_out(reproduction.prepare(session, rig, start, models=models, controller=controller,
                                                      n_steps=n_steps), rig)
    reproduction.keep(session, item, source="teach-app reproduce")
    return item


def export_session(session: Session, out_dir: str | Path, *, fmt: str = "csv") -> list[Path]:
    """Write the demonstrations (one CSV each, or one NPZ) and every reproduction's joint
    trajectory (CSV) into ``out_dir``; returns the files written."""
    from teach_app.session import write_demonstration_csv, write_demonstrations_npz, write_reproduction_csv

    if fmt not in ("csv", "npz"):
        raise ValueError(f"format must be 'csv' or 'npz', got {fmt!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    if fmt == "npz":
        written.append(write_demonstrations_npz(session.demonstrations, out / "demonstrations.npz"))
    else:
        for i, demo in enumerate(session.demonstrations):
            written.append(write_demonstration_csv(demo, out / f"demonstration_{i + 1:03d}.csv"))
    for i, rep in enumerate(session.reproductions):
        if rep.joints:
            written.append(write_reproduction_csv(rep, out / f"reproduction_{i + 1:03d}_joints.csv"))
    return written


# -- the command line ---------------------------------------------------------------------------

def _states(text: str) -> int | str:
    """``--states``: "bic", or a whole number of states from 1 to ``MAX_STATES``."""
    if text.strip().lower() == "bic":
        return "bic"
    return bounded_int(1, MAX_STATES, "the number of states (or bic)")(text)


def add_arguments(sub) -> None:
    """The ``fit``, ``reproduce`` and ``export`` sub-commands of ``teach-app``."""
    fit = sub.add_parser("fit", help="learn a session file's model (one TP-HMM over its landmark frames)")
    fit.add_argument("session", help="session file (.h5)")
    fit.add_argument("--states", type=_states, default=None, metavar="K|bic",
                     help=f"number of states K (1 to {MAX_STATES}), or bic to choose K over 1..12 by --criterion "
                          "(default: the robot's [learning] in its rig.toml, as the page: chosen)")
    fit.add_argument("--criterion", default=None, choices=FIT_CRITERIA,
                     help="how K is chosen (default: the robot's [learning] states in its rig.toml, \"auto\" "
                          "being reproduction): reproduction (the smallest K that reproduces every "
                          "demonstration), bic (the paper's), bic-effective, bic-resampled, heldout, "
                          "heldout-reproduction")
    fit.add_argument("--fusion", default=None, choices=FUSIONS,
                     help="how two or more landmark frames are learned (default: the robot's [learning] "
                          "fusion in its rig.toml, as the page): tp-hmm (one task-parameterized HMM over "
                          "all frames, K = --states or 10; reproduced by LQR tracking inside the demonstrated "
                          "region) or per-frame (the paper's one HMM per frame, K by --criterion)")
    fit.add_argument("--orientation", action=argparse.BooleanOptionalAction, default=None,
                     help="also learn the hand's orientation (default: the robot's [learning] in its rig.toml, "
                          "as the page: yes for the WAM's racket, no for HOAP-3)")
    fit.add_argument("--out", default=None, help="save the session with its models here (may be the same file)")
    rep = sub.add_parser("reproduce", help="reproduce a session's motion from a start point, with IK")
    rep.add_argument("session", help="session file (.h5) with models (see `teach-app fit`)")
    rep.add_argument("--start", type=finite_float, nargs=3, metavar=("X", "Y", "Z"), default=None,
                     help="start point in the world, m (default: the demonstrations' mean start)")
    rep.add_argument("--steps", type=bounded_int(1, MAX_REPRODUCTION_STEPS, "the number of steps"), default=None,
                     help=f"control steps, 1 to {MAX_REPRODUCTION_STEPS} (default: until the motion rests at the "
                          "learned end, at most 3x the demonstrations' mean length)")
    rep.add_argument("--controller", choices=CONTROLLERS, default="auto",
                     help="auto (default): lqr for a task-parameterized model, else extended (the paper's)")
    rep.add_argument("--csv", default=None, help="write the joint trajectory (time,<joint>...) here")
    rep.add_argument("--out", default=None, help="save the session with the reproduction here")
    exp = sub.add_parser("export", help="write a session's demonstrations and reproductions as CSV/NPZ")
    exp.add_argument("session", help="session file (.h5)")
    exp.add_argument("--out", required=True, help="folder to write into")
    exp.add_argument("--format", choices=("csv", "npz"), default="csv")


def run(args: argparse.Namespace) -> int:
    """Run a parsed ``fit``/``reproduce``/``export`` command; 2 with a message (stderr) on bad input."""
    from teach_app.session import SessionError, load_session, save_session, write_reproduction_csv

    try:
        session = load_session(args.session)
        if args.command == "fit":
            from teach_app.learning.fitting import fit_session
            from teach_app.robot.config import load_rig_config

            # Unless told, the robot's defaults: the page starts a session without models with them too.
            defaults = load_rig_config(session.robot).learning
            states = defaults.n_states if args.states is None else None if args.states == "bic" else args.states
            results = fit_session(session, n_states=states, orientation=args.orientation,
                                  fusion=args.fusion or defaults.fusion, criterion=args.criterion or defaults.criterion)
            for frame, r in results.items():
                if r.ok:
                    from teach_app.model.selection import LABELS

                    label = LABELS.get(r.settings.get("criterion", "bic"), "BIC")
                    tp = r.settings.get("fusion") == "tp-hmm"
                    how = f", one task-parameterized HMM over {' + '.join(r.settings['frames'])}" if tp else ""
                    print(f"{frame}: K = {r.n_states} ({r.settings.get('chosen_by')}){how}, {label} {r.bic[r.n_states]:.4g}, "
                          f"{r.settings.get('n_iter')} EM iterations, {len(r.settings.get('demonstrations', []))} "
                          "demonstrations")
                else:
                    print(f"{frame}: no model: {r.error}", file=sys.stderr)
            if not any(r.ok for r in results.values()):
                return 2
            if not args.out:
                print("nothing saved: add --out SESSION (may be the same file) to keep the models")
        elif args.command == "reproduce":
            item = reproduce_session(session, None if args.start is None else np.array(args.start),
                                     n_steps=args.steps, controller=None if args.controller == "auto" else args.controller)
            reached = float(np.mean(item.ik_error < 1e-3))
            print(f"{item.name}: {item.n} steps, {item.t[-1]:.2f} s, from {np.round(item.positions[0], 4).tolist()} "
                  f"to {np.round(item.positions[-1], 4).tolist()} m; IK within 1 mm at {100 * reached:.0f}% of steps")
            if "arrival" in item.settings:
                print(f"{item.name} {item.settings['arrival']}")
            if item.problem is not None:  # stopped, missed the end or beyond the reach: nothing is written
                print(f"teach-app reproduce: {_sentence(item.problem)} Nothing written.", file=sys.stderr)
                return 2
            if item.settings.get("message"):  # a note (e.g. frames that disagree about the layout)
                print(f"note: {_sentence(item.settings['message'])}")
            if args.csv:
                print(f"joint trajectory: {write_reproduction_csv(item.stored, args.csv, item.joint_names)}")
        else:
            files = export_session(session, args.out, fmt=args.format)
            print(f"wrote {len(files)} files to {args.out}")
            return 0
        if args.out:
            print(f"saved {save_session(session, args.out)}")
        return 0
    except (SessionError, ValueError) as exc:
        print(f"teach-app {args.command}: {_sentence(str(exc))}", file=sys.stderr)
        return 2
    except OSError as exc:  # writing --out/--csv: a sentence, not Python's "[Errno 2] ..."
        where = f" {exc.filename}" if exc.filename else ""
        print(f"teach-app {args.command}: cannot write{where}: {(exc.strerror or str(exc)).lower()}.", file=sys.stderr)
        return 2
    except Exception as exc:  # a bug: still one sentence, and the exit status says it failed
        print(f"teach-app {args.command}: failed unexpectedly ({type(exc).__name__}: {_sentence(str(exc))}) "
              "Please report this.", file=sys.stderr)
        return 1


def _sentence(text: str) -> str:
    """``text`` as one sentence: a full stop at the end."""
    text = " ".join(text.split())
    return text if text.endswith((".", "!", "?")) else text + "."
