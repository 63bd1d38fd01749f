"""Benchmarks: ``teach-app bench NAME [options]``.

Each benchmark is a module ``teach_app.bench.NAME`` with a ``main(argv: list[str]) -> int``
that measures, then calls :func:`report` to print a table and the same numbers as JSON.
Speed targets live here, never in timed tests.
"""

from __future__ import annotations

import importlib
import json
import pkgutil
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any


def available() -> list[str]:
    """Names of the benchmarks this install has."""
    return sorted(m.name for m in pkgutil.iter_modules(__path__) if not m.name.startswith("_"))


def run(name: str, argv: Sequence[str]) -> int:
    """Run the benchmark ``name`` with its own command-line arguments."""
    if name not in available():
        print(f"unknown benchmark {name!r}; choose one of: {', '.join(available())}", file=sys.stderr)
        return 2
    module = importlib.import_module(f"{__name__}.{name}")
    return int(module.main(list(argv)) or 0)


def timeit(fn: Callable[[], Any], *, repeat: int = 5, number: int = 1, warmup: int = 1,
           clock: Callable[[], float] = time.perf_counter) -> float:
    """Best time of ``fn`` in seconds per call (min over ``repeat`` runs of ``number`` calls).

    ``clock=time.process_time`` measures this process's CPU time instead of wall time: for
    single-threaded work on a shared machine it is not inflated by other processes.
    """
    for _ in range(warmup):
        fn()
    best = float("inf")
    for _ in range(repeat):
        start = clock()
        for _ in range(number):
            fn()
        best = min(best, (clock() - start) / number)
    return best


def timeit_in_turns(fns: Mapping[str, Callable[[], Any]], *, rounds: int = 5,
                    number: Mapping[str, int] | None = None,
                    clock: Callable[[], float] = time.perf_counter) -> dict[str, float]:
    """Best time in seconds per call of every function in ``fns``, the functions taking turns
    for ``rounds`` rounds (``number[name]`` calls each, default 1) after one warm-up call each.

    On a machine whose speed drifts (a shared VM), every function sees the same conditions, so
    the ratios of the results are fair where one function timed after the other would not be.
    """
    number = number or {}
    for fn in fns.values():
        fn()
    best = dict.fromkeys(fns, float("inf"))
    for _ in range(rounds):
        for name, fn in fns.items():
            n = number.get(name, 1)
            start = clock()
            for _ in range(n):
                fn()
            best[name] = min(best[name], (clock() - start) / n)
    return best


def _fmt(value: Any) -> str:
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        if value == 0 or 1e-3 <= abs(value) < 1e5:
            return f"{value:.4g}"
        return f"{value:.3e}"
    return str(value)


def report(title: str, rows: list[dict[str, Any]], *, extra: dict[str, Any] | None = None,
           json_path: str | Path | None = None) -> dict[str, Any]:
    """Print ``rows`` as an aligned table, then the whole result as one JSON line.

    Every row is a dict of column -> value; columns are the union of the rows' keys in order.
    ``extra`` holds results that are not rows (summary numbers, settings).
    """
    columns: list[str] = []
    for row in rows:
        columns += [c for c in row if c not in columns]
    cells = [[_fmt(row.get(c, "")) for c in columns] for row in rows]
    widths = [max([len(c)] + [len(r[i]) for r in cells]) for i, c in enumerate(columns)]
    print(f"\n{title}")
    print("  ".join(c.ljust(w) for c, w in zip(columns, widths)))
    print("  ".join("-" * w for w in widths))
    for r in cells:
        print("  ".join(v.ljust(w) for v, w in zip(r, widths)))
    result = {"benchmark": title, "rows": rows, **(extra or {})}
    if extra:
        for key, value in extra.items():
            print(f"{key}: {_fmt(value) if not isinstance(value, (dict, list)) else json.dumps(value)}")
    text = json.dumps(result, default=float)
    print("JSON " + text)
    if json_path is not None:
        Path(json_path).write_text(text + "\n")
    return result
