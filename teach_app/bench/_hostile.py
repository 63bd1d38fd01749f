"""Hostile session files, crafted with h5py: what the session reader must refuse.

Each case is a valid session file edited the way an attacker would (then re-sealed, so the
structure checks behind the checksum are what must catch it), or a special file in place of
a session file. :func:`craft` writes them all into a folder; the fuzz test
(tests/test_session_hostile.py) and ``teach-app bench session`` load every one and check the
error, the time and the memory.
"""

from __future__ import annotations

import json
import os
import stat
import statistics
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from teach_app.session import load_session, save_session, seal_file


@dataclass(frozen=True)
class Case:
    """A crafted file: ``path``, what was done (``name``), a word the error must contain."""

    name: str
    path: Path
    expect: str


def _valid(path: Path) -> Path:
    from teach_app.bench.session import synthetic_session

    session = synthetic_session("wam", n_demos=3, n_samples=60, seed=5)
    from teach_app.learning.fitting import fit_frames, store_results

    store_results(session, fit_frames(session, n_states=3))  # a model with the fit's settings
    save_session(session, path)
    load_session(path)
    return path


def _replace(f: h5py.File, key: str, make: Callable[[h5py.Group, str], object]) -> None:
    """Replace ``f[key]`` by what ``make(parent, name)`` creates, keeping its attributes."""
    attrs = dict(f[key].attrs) if key in f else {}
    parent, _, name = key.rpartition("/")
    group = f[parent] if parent else f
    del group[name]
    made = make(group, name)
    if isinstance(made, (h5py.Dataset, h5py.Group)):
        made.attrs.update(attrs)


def _settings(f: h5py.File) -> tuple[str, dict]:
    frame = json.loads(f["models"].attrs["frames"])[0]
    return f"models/{frame}/settings", json.loads(f[f"models/{frame}/settings"][()])


def _set_settings(**changes: object) -> Callable[[h5py.File, Path], str]:
    def edit(f: h5py.File, folder: Path) -> str:
        key, settings = _settings(f)
        settings.update(changes)
        _replace(f, key, lambda g, n: g.create_dataset(n, data=json.dumps(settings), dtype=h5py.string_dtype()))
        return next(iter(changes))
    return edit


def deflate_bomb(total: int = 2**30, piece: int = 2**24) -> bytes:
    """A valid zlib stream of ``total`` zero bytes (~1 MB per GiB), built in about a second:
    after a full flush deflate repeats the same block for the same input, so one block is
    compressed and repeated; the Adler-32 of n zeros is ``(n mod 65521) << 16 | 1``."""
    zeros = bytes(piece)
    c = zlib.compressobj(9, zlib.DEFLATED, -15)
    first = c.compress(zeros) + c.flush(zlib.Z_FULL_FLUSH)
    middle = c.compress(zeros) + c.flush(zlib.Z_FULL_FLUSH)
    last = c.compress(zeros) + c.flush()
    adler = ((total % 65521) << 16) | 1
    return b"\x78\xda" + first + middle * (total // piece - 2) + last + adler.to_bytes(4, "big")


def _demo_shape(f: h5py.File) -> tuple[int, int]:
    return f["demos/0000"].shape


def virtual_outside(f: h5py.File, folder: Path) -> str:
    """demos/0000 as a virtual dataset whose source is another HDF5 file on the machine."""
    source = folder / "elsewhere.h5"
    with h5py.File(source, "w") as g:
        g["x"] = np.zeros(_demo_shape(f))
    layout = h5py.VirtualLayout(shape=_demo_shape(f), dtype="f8")
    layout[:] = h5py.VirtualSource(str(source), "x", shape=_demo_shape(f))
    _replace(f, "demos/0000", lambda g, n: g.create_virtual_dataset(n, layout))
    return "virtual"


def virtual_inside(f: h5py.File, folder: Path) -> str:
    """demos/0001 as a virtual dataset whose source is demos/0000 of the same file."""
    layout = h5py.VirtualLayout(shape=_demo_shape(f), dtype="f8")
    layout[:] = h5py.VirtualSource(".", "/demos/0000", shape=_demo_shape(f))
    _replace(f, "demos/0001", lambda g, n: g.create_virtual_dataset(n, layout))
    return "virtual"


def external_storage(f: h5py.File, folder: Path) -> str:
    """The notes as a text whose raw bytes are /etc/passwd (HDF5 external storage)."""
    target = "/etc/passwd" if os.path.isfile("/etc/passwd") else str(folder / "secret.txt")
    if not os.path.isfile(target):
        Path(target).write_text("secret\n")
    n = os.path.getsize(target)

    def make(g: h5py.Group, name: str) -> h5py.Dataset:  # low level: h5py drops `external` for a scalar
        dcpl = h5py.h5p.create(h5py.h5p.DATASET_CREATE)
        dcpl.set_external(target.encode(), 0, n)
        h5py.h5d.create(g.id, name.encode(), h5py.h5t.py_create(np.dtype(f"S{n}")),
                        h5py.h5s.create(h5py.h5s.SCALAR), dcpl=dcpl)
        return g[name]

    _replace(f, "notes", make)
    return "external file"


def external_link(f: h5py.File, folder: Path) -> str:
    """A model's settings as an external link into another file."""
    other = folder / "linked.h5"
    with h5py.File(other, "w") as g:
        g.create_dataset("settings", data="{}", dtype=h5py.string_dtype())
    key, _ = _settings(f)
    _replace(f, key, lambda g, n: g.__setitem__(n, h5py.ExternalLink(str(other), "/settings")))
    return "external link"


def external_link_to_fifo(f: h5py.File, folder: Path) -> str:
    """The notes as an external link into a FIFO (following it would block for ever)."""
    fifo = folder / "link_target.fifo"
    if not fifo.exists():
        os.mkfifo(fifo)
    _replace(f, "notes", lambda g, n: g.__setitem__(n, h5py.ExternalLink(str(fifo), "/notes")))
    return "external link"


def soft_link(f: h5py.File, folder: Path) -> str:
    """demos/0002 as a soft link to demos/0000."""
    _replace(f, "demos/0002", lambda g, n: g.__setitem__(n, h5py.SoftLink("/demos/0000")))
    return "soft link"


def hard_link_twice(f: h5py.File, folder: Path) -> str:
    """The landmarks group linked a second time inside itself (a cycle)."""
    f["landmarks"]["loop"] = f["landmarks"]
    return "more than one place"


def huge_fixed_string(f: h5py.File, folder: Path) -> str:
    """The notes as a never-written 1.5 GB fixed-length string."""
    _replace(f, "notes", lambda g, n: g.create_dataset(n, shape=(), dtype="S1500000000"))
    return "notes"


def huge_string_array(f: h5py.File, folder: Path) -> str:
    """A model's settings as a never-written array of 10^8 variable-length strings."""
    key, _ = _settings(f)
    _replace(f, key, lambda g, n: g.create_dataset(n, shape=(10**8,), dtype=h5py.string_dtype(),
                                                   chunks=(10**6,)))
    return "settings"


def big_text(f: h5py.File, folder: Path) -> str:
    """The notes as a written 40 MB variable-length string (more than any text may hold)."""
    _replace(f, "notes", lambda g, n: g.create_dataset(n, data="x" * (40 * 2**20), dtype=h5py.string_dtype()))
    return "notes"


def inflating_chunk(f: h5py.File, folder: Path, inflated: int = 2**30) -> str:
    """demos/0000 as one gzip chunk of a 2,000-sample block that inflates to 1 GiB."""
    rows, cols = 2000, _demo_shape(f)[1]
    raw = deflate_bomb(inflated)

    def make(g: h5py.Group, n: str) -> h5py.Dataset:
        ds = g.create_dataset(n, shape=(rows, cols), dtype="f8", chunks=(rows, cols), compression="gzip")
        ds.id.write_direct_chunk((0, 0), raw)
        return ds

    _replace(f, "demos/0000", make)
    return "filter"


def stored_chunk_mismatch(f: h5py.File, folder: Path) -> str:
    """demos/0001 in one unfiltered chunk whose stored size is not the declared one."""
    shape = _demo_shape(f)

    def make(g: h5py.Group, n: str) -> h5py.Dataset:
        ds = g.create_dataset(n, shape=shape, dtype="f8", chunks=shape)
        ds.id.write_direct_chunk((0, 0), bytes(64))
        return ds

    _replace(f, "demos/0001", make)
    return "chunk"


def compound_dtype(f: h5py.File, folder: Path) -> str:
    """A model's means as complex numbers (an HDF5 compound)."""
    frame = json.loads(f["models"].attrs["frames"])[0]
    key = f"models/{frame}/means"
    data = f[key][()].astype(complex)
    _replace(f, key, lambda g, n: g.create_dataset(n, data=data))
    return "means"


def finals_wrong_length(f: h5py.File, folder: Path) -> str:
    """A model's finals (one per state) with 50 values."""
    frame = json.loads(f["models"].attrs["frames"])[0]
    key = f"models/{frame}/finals"
    _replace(f, key, lambda g, n: g.create_dataset(n, data=np.full(50, 0.5)))
    return "finals"


def reference_attribute(f: h5py.File, folder: Path) -> str:
    """An object reference in a demonstration's attribute."""
    f["demos/0000"].attrs["enabled"] = f["landmarks"].ref
    return "reference"


def named_datatype(f: h5py.File, folder: Path) -> str:
    """A committed (named) datatype object in the tree."""
    f["landmarks/kind"] = np.dtype("f8")
    return "named datatype"


MALFORMED_SETTINGS: dict[str, Callable[[h5py.File, Path], str]] = {
    "bic_is_a_list": _set_settings(bic=[1.0, 2.0]),
    "pos_dims_out_of_range": _set_settings(pos_dims=[0, 1, 99]),
    "vel_dims_overlap_pos": _set_settings(vel_dims=[0, 1, 2]),
    "pos_dims_not_integers": _set_settings(pos_dims=["x", "y", "z"]),
    "huge_n_samples": _set_settings(n_samples=10**15),
    "negative_dt": _set_settings(dt=-0.01),
    "dt_is_text": _set_settings(dt="fast"),
    "demonstrations_not_names": _set_settings(demonstrations={"a": 1}),
    "reference_wrong_length": _set_settings(reference=[1.0, 0.0]),
    "effector_not_text": _set_settings(effector=["racket"]),
    "n_states_mismatch": _set_settings(n_states=7),
    "log_likelihoods_not_numbers": _set_settings(log_likelihoods=["a", None]),
}

CASES: dict[str, Callable[[h5py.File, Path], str]] = {
    "virtual_outside": virtual_outside, "virtual_inside": virtual_inside,
    "external_storage": external_storage, "external_link": external_link,
    "external_link_to_fifo": external_link_to_fifo, "soft_link": soft_link,
    "hard_link_twice": hard_link_twice, "huge_fixed_string": huge_fixed_string,
    "huge_string_array": huge_string_array, "big_text": big_text, "inflating_chunk": inflating_chunk,
    "stored_chunk_mismatch": stored_chunk_mismatch, "compound_dtype": compound_dtype,
    "reference_attribute": reference_attribute, "named_datatype": named_datatype,
    "finals_wrong_length": finals_wrong_length,
    **{f"settings_{k}": v for k, v in MALFORMED_SETTINGS.items()},
}


def special_files(folder: Path) -> list[Case]:
    """A FIFO, a folder, a symlink to a FIFO, and devices, named like session files."""
    fifo = folder / "fifo.h5"
    if not fifo.exists():
        os.mkfifo(fifo)
    (folder / "folder.h5").mkdir(exist_ok=True)
    link = folder / "link_to_fifo.h5"
    if not link.is_symlink():
        link.symlink_to(fifo)
    cases = [Case("fifo", fifo, "FIFO"), Case("folder", folder / "folder.h5", "folder"),
             Case("symlink_to_fifo", link, "FIFO")]
    for dev in ("/dev/zero", "/dev/null", "/dev/urandom"):
        if os.path.exists(dev) and stat.S_ISCHR(os.stat(dev).st_mode):
            cases.append(Case(f"device {dev}", Path(dev), "device"))
    return cases


def craft(folder: Path, names: list[str] | None = None) -> list[Case]:
    """Write the hostile files (all of :data:`CASES`, or ``names``) and the special files into
    ``folder``; returns them as :class:`Case` s."""
    folder.mkdir(parents=True, exist_ok=True)
    valid = folder / "valid.h5"
    if not valid.exists():
        _valid(valid)
    data = valid.read_bytes()
    cases = []
    for name in names or list(CASES):
        path = folder / f"{name}.h5"
        path.write_bytes(data)
        with h5py.File(path, "r+") as f:
            expect = CASES[name](f, folder)
        seal_file(path)
        cases.append(Case(name, path, expect))
    if names is None:
        cases += special_files(folder)
    return cases


def status_kb(field: str) -> int:
    """A field of /proc/self/status in kB (``VmRSS``, ``VmHWM``), 0 where there is none."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
    except OSError:
        pass
    return 0


def reset_peak() -> bool:
    """Reset this process's peak resident size (Linux ``clear_refs``); False where it cannot."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        return True
    except OSError:
        return False


def measure_refusals(cases: list[Case], repeat: int = 3) -> list[dict]:
    """Load every case ``repeat`` times in this process: the best and median seconds of the
    refusal, the peak memory it added (MB; NaN where the peak cannot be reset), and whether
    it was a SessionError naming ``case.expect``."""
    from teach_app.session import SessionError

    valid = cases[0].path.parent / "valid.h5"
    if valid.is_file():
        load_session(valid)  # the first load imports the model's checks: not part of a refusal
    rows = []
    for case in cases:
        times, grown, message = [], 0.0, ""
        for _ in range(repeat):
            exact = reset_peak()
            before = status_kb("VmRSS")
            start = time.perf_counter()
            try:
                load_session(case.path)
                message = "LOADED"
            except SessionError as exc:
                message = str(exc)
            except Exception as exc:  # a refusal that is not a SessionError is a failure to report
                message = f"{type(exc).__name__}: {exc}"
            times.append(time.perf_counter() - start)
            grown = max(grown, (status_kb("VmHWM") - before) / 1024 if exact else float("nan"))
        rows.append({"case": case.name, "best_s": min(times), "median_s": statistics.median(times),
                     "peak_mb": grown, "refused": case.expect.lower() in message.lower() and message != "LOADED"})
    return rows
