"""The settings stored with a learned model or a reproduction: their keys, types and ranges.

A fit (:mod:`teach_app.learning.fitting`) stores its settings with every model; reproducing,
the Model panel and ``teach-app reproduce`` read them back, and a reproduction keeps the
settings it was made with. Every key is optional (a model written by another tool may have
none, and then the reader says what is missing), but a key that is present must have the type
and range the fit writes, checked against the model's own shape (K states, D dimensions) when
the model enters a session, so nothing downstream meets a malformed one: ``pos_dims`` and
``vel_dims`` are distinct dimensions inside the state, ``bic`` is a mapping, ``n_samples`` is
bounded, and so on. Each problem is a :class:`SessionError` naming the key.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from teach_app.session.checks import (
    MAX_DEMONSTRATIONS, MAX_SAMPLES, MAX_STATES, SessionError, check_key,
)
from teach_app.session.fusion import FUSIONS

#: Longest stored curve (EM log-likelihoods) and list of names or notes.
MAX_LIST = 100_000
#: Longest time step a model may have (seconds).
MAX_DT = 10.0
#: How a stored model's K may have been chosen: the criteria of ``teach_app.model.selection``
#: (spelled out: a session is read without the model's modules; a test checks they agree).
CRITERIA = ("reproduction", "bic", "bic-effective", "bic-resampled", "heldout", "heldout-reproduction")
#: ``chosen_by`` of a task-parameterized HMM whose K is its measured default (no selection).
TP_DEFAULT_K = "tp-default"


def _int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _texts(v: Any, limit: int = MAX_LIST) -> bool:
    return isinstance(v, list) and len(v) <= limit and all(isinstance(x, str) for x in v)


class _Checker:
    def __init__(self, settings: dict, where: str) -> None:
        self.settings, self.where = settings, where

    def need(self, key: str, ok: Callable[[Any], bool], what: str) -> Any:
        """``settings[key]`` (None when absent) if ``ok`` holds for it, else SessionError."""
        if key not in self.settings:
            return None
        value = self.settings[key]
        if not ok(value):
            shown = repr(value)
            raise SessionError(f"{self.where} {key!r} must be {what}, not "
                               f"{shown if len(shown) <= 80 else shown[:80] + '...'}.")
        return value


def _dims(c: _Checker, key: str, d: int) -> list[int] | None:
    return c.need(key, lambda v: isinstance(v, list) and 1 <= len(v) <= d and all(_int(i) and 0 <= i < d for i in v)
                  and len(set(v)) == len(v),
                  f"a list of distinct whole numbers from 0 to {d - 1} (the model's {d} dimensions)")


def check_model_settings(settings: dict, n_states: int, n_dims: int, where: str) -> dict:
    """``settings`` of a model with ``n_states`` states over ``n_dims`` dimensions, if every
    key it has is well formed (see the module docstring); raises :class:`SessionError`."""
    c = _Checker(settings, where)
    k, d = n_states, n_dims
    pos, vel = _dims(c, "pos_dims", d), _dims(c, "vel_dims", d)
    if pos is not None and vel is not None:
        if len(pos) != len(vel) or set(pos) & set(vel):
            raise SessionError(f"{where} 'pos_dims' {pos} and 'vel_dims' {vel} must be as many, and "
                               "different, dimensions.")
    c.need("dt", lambda v: _number(v) and 0 < v <= MAX_DT, f"a time step in seconds above 0 and at most {MAX_DT:g}")
    c.need("frame", lambda v: isinstance(v, str) and len(v) <= 64, "a frame name")
    c.need("effector", lambda v: isinstance(v, str) and _is_key(v), "an effector name")
    c.need("orientation", lambda v: isinstance(v, bool), "true or false")
    c.need("converged", lambda v: isinstance(v, bool), "true or false")
    c.need("reference", lambda v: v is None or isinstance(v, list) and len(v) == 4 and all(_number(x) for x in v)
           and abs(math.sqrt(sum(x * x for x in v)) - 1.0) < 1e-5, "null or a unit quaternion (4 numbers)")
    c.need("chosen_by", lambda v: v in ("fixed", TP_DEFAULT_K) or v in CRITERIA,
           f"'fixed', '{TP_DEFAULT_K}' or one of {', '.join(CRITERIA)}")
    c.need("fusion", lambda v: v in FUSIONS, f"one of {', '.join(FUSIONS)}")
    frames = c.need("frames", lambda v: _texts(v, 64) and len(v) >= 1 and len(set(v)) == len(v)
                    and all(_is_key(x) for x in v), "a list of distinct frame names")
    if frames is not None and isinstance(settings.get("frame"), str) and settings["frame"] not in frames:
        raise SessionError(f"{where} 'frame' {settings['frame']!r} is not in its 'frames' {frames}.")
    c.need("criterion", lambda v: v in CRITERIA, f"one of {', '.join(CRITERIA)}")
    c.need("n_states", lambda v: v == k and _int(v), f"the model's number of states, {k}")
    c.need("candidates", lambda v: isinstance(v, list) and len(v) <= MAX_STATES
           and all(_int(x) and 1 <= x <= MAX_STATES for x in v), f"a list of numbers of states from 1 to {MAX_STATES}")
    c.need("n_iter", lambda v: _int(v) and 0 <= v <= MAX_LIST, f"a whole number from 0 to {MAX_LIST}")
    c.need("seconds", lambda v: _number(v) and v >= 0, "a non-negative number of seconds")
    names = c.need("demonstrations", lambda v: _texts(v, MAX_DEMONSTRATIONS), "a list of demonstration names")
    c.need("notes", _texts, "a list of texts")
    c.need("failed", lambda v: isinstance(v, dict) and len(v) <= MAX_STATES
           and all(isinstance(x, str) for x in v.values()), "a mapping from numbers of states to messages")
    c.need("hmm", lambda v: isinstance(v, dict), "a mapping of HMM options")
    per_demo = MAX_SAMPLES * max(1, len(names or ()))
    c.need("n_samples", lambda v: _int(v) and 0 <= v <= per_demo,
           f"a whole number of samples from 0 to {per_demo} ({MAX_SAMPLES} per demonstration)")
    c.need("bic", lambda v: isinstance(v, dict) and len(v) <= MAX_STATES
           and all(_is_states(x) for x in v) and all(_number(x) for x in v.values()),
           "a mapping from numbers of states to the choice of K's scores")
    c.need("log_likelihoods", lambda v: isinstance(v, list) and len(v) <= MAX_LIST and all(_number(x) for x in v),
           f"a list of at most {MAX_LIST} numbers")
    c.need("finals", lambda v: isinstance(v, list) and len(v) == k and all(_number(x) and 0 <= x <= 1 for x in v),
           f"a list of {k} probabilities (one per state)")
    return settings


def check_reproduction_settings(settings: dict, n_dims: int, where: str) -> dict:
    """``settings`` of a reproduction of ``n_dims`` task-space columns, if the keys that
    playback reads are well formed; raises :class:`SessionError`."""
    c = _Checker(settings, where)
    c.need("effector", lambda v: isinstance(v, str) and (v == "" or _is_key(v)), "an effector name")
    c.need("frames", lambda v: _texts(v, 64) and all(_is_key(x) for x in v), "a list of frame names")
    c.need("controller", lambda v: isinstance(v, str) and len(v) <= 32, "a controller name")
    c.need("dt", lambda v: _number(v) and 0 < v <= MAX_DT, f"a time step in seconds above 0 and at most {MAX_DT:g}")
    c.need("orientation", lambda v: isinstance(v, bool), "true or false")
    c.need("pushes", lambda v: _int(v) and 0 <= v <= MAX_SAMPLES, "a number of pushes")
    c.need("max_steps", lambda v: _int(v) and 1 <= v <= MAX_SAMPLES, f"a number of steps from 1 to {MAX_SAMPLES}")
    c.need("at_rest", lambda v: isinstance(v, bool), "true or false")
    c.need("arrival", lambda v: isinstance(v, str) and len(v) <= 500, "a sentence")
    c.need("message", lambda v: v is None or isinstance(v, str) and len(v) <= 1000, "null or a sentence")
    c.need("stop_step", lambda v: v is None or _int(v) and 0 <= v <= MAX_SAMPLES, "null or a step number")
    c.need("failed", lambda v: isinstance(v, bool), "true or false")
    c.need("fusion", lambda v: v in FUSIONS, f"one of {', '.join(FUSIONS)}")
    c.need("landmarks", lambda v: isinstance(v, dict) and len(v) <= 64 and all(
        _is_key(n) and isinstance(p, list) and len(p) == 7 and all(_number(x) for x in p) for n, p in v.items()),
        "a mapping from landmark names to poses (7 numbers)")
    return settings


def _is_key(name: str) -> bool:
    try:
        check_key(name, "name")
    except SessionError:
        return False
    return True


def _is_states(text: Any) -> bool:
    return isinstance(text, str) and text.isdigit() and 1 <= int(text) <= MAX_STATES
