"""Fuzz: 300 corrupted variants of a valid session file all give SessionError, fast, no change.

Variants: truncations, flipped bytes, and edits made with plain h5py (then re-sealed, so the
validation behind the checksum is what must catch them): deleted datasets/groups/attributes,
wrong shapes and dtypes, NaN/inf, non-unit quaternions, huge declared sizes, bad metadata.
The loads run in one worker process so a hang or a crash of libhdf5 cannot stall the test.
"""

from __future__ import annotations

import hashlib
import json
import queue
import shutil
import subprocess
import sys
import threading
from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np
import pytest

from teach_app.bench.session import synthetic_session
from teach_app.session import load_session, save_session, seal_file

N_VARIANTS = 300
HANG_SECONDS = 2.0

WORKER = r"""
import sys, time
from teach_app.session import load_session, SessionError
print("ready", flush=True)
for line in sys.stdin:
    start = time.perf_counter()
    try:
        load_session(line.strip())
        out = "LOADED -"
    except SessionError as exc:
        out = "SessionError " + str(exc)
    except BaseException as exc:
        out = f"OTHER {type(exc).__name__}: {exc}"
    print(f"{time.perf_counter() - start:.4f} " + out.replace("\n", " "), flush=True)
"""


def _float_datasets(f: h5py.File) -> list[str]:
    out: list[str] = []
    f.visititems(lambda name, obj: out.append(name) if isinstance(obj, h5py.Dataset)
                 and obj.dtype.kind == "f" and obj.size else None)
    return out


def _all_objects(f: h5py.File) -> list[str]:
    out: list[str] = []
    f.visit(out.append)
    return out


def _all_attrs(f: h5py.File) -> list[tuple[str, str]]:
    out = [("/", k) for k in f.attrs]
    f.visititems(lambda name, obj: out.extend((name, k) for k in obj.attrs))
    return out


def _replace(f: h5py.File, path: str, data=None, **kwargs) -> None:
    attrs = dict(f[path].attrs)
    del f[path]
    ds = f.create_dataset(path, data=data, **kwargs)
    ds.attrs.update(attrs)


def _where(path: str) -> str | None:
    """The field name the error message must mention for an edit of ``path``."""
    parts = path.split("/")
    if parts[0] == "demos" and len(parts) == 2:
        return f"demonstration {int(parts[1])}"
    if parts[0] == "models" and len(parts) == 3:
        return f"model {parts[1]!r}"
    if parts[0] == "reproductions" and len(parts) == 3:
        return f"reproduction {int(parts[1])}"
    if parts[0] == "landmarks" and len(parts) == 2:
        return f"landmark {parts[1]!r}"
    return None


# Each mutator edits an open file and returns the field its error message must name (or None).

def delete_object(f, rng):
    path = rng.choice(_all_objects(f))
    del f[path]


def delete_attribute(f, rng):
    obj, key = _all_attrs(f)[rng.integers(len(_all_attrs(f)))]
    del f[obj].attrs[key]
    return key


def wrong_shape(f, rng):
    path = rng.choice(_float_datasets(f))
    a = f[path][()]
    _replace(f, path, a[..., :-1] if rng.random() < 0.6 else a[..., None])
    return _where(path)


def wrong_dtype(f, rng):
    path = rng.choice(_float_datasets(f) + ["notes", "models/ball/settings", "reproductions/0000/settings"])
    a = f[path][()]
    if isinstance(a, bytes | str):
        _replace(f, path, np.arange(3.0))
    else:
        _replace(f, path, a.astype(rng.choice(["int32", "float32", "complex128", "int64"])))
    return _where(path)


def wrong_attribute_type(f, rng):
    obj, key = _all_attrs(f)[rng.integers(len(_all_attrs(f)))]
    value = f[obj].attrs[key]
    f[obj].attrs[key] = np.arange(2.5) if isinstance(value, str | bytes) else "not a number"
    return key


def inject_nonfinite(f, rng):
    path = rng.choice(_float_datasets(f))
    a = f[path][()]
    a.flat[rng.integers(a.size)] = rng.choice([np.nan, np.inf, -np.inf])
    f[path][...] = a
    return _where(path)


def non_unit_quaternion(f, rng):
    choice = rng.integers(3)
    if choice == 0:
        path = f"demos/{rng.integers(len(f['demos'])):04d}"
        a = f[path][()]
        a[rng.integers(a.shape[0]), 4:8] *= rng.uniform(1.01, 3.0)
        f[path][...] = a
        return _where(path)
    if choice == 1:
        f["landmarks/ball"][3:] = f["landmarks/ball"][3:] * 0.5
        return "landmark 'ball'"
    ds = f["demos/0001"]
    lm = ds.attrs["landmark_poses"]
    lm[0, 3:] = [0.0, 0.0, 0.0, 0.0]
    ds.attrs["landmark_poses"] = lm
    return "demonstration 1"


def huge_declared_size(f, rng):
    choice = rng.integers(4)
    if choice == 0:
        path = f"demos/{rng.integers(len(f['demos'])):04d}"
        _replace(f, path, shape=(10**9, f[path].shape[1]), dtype="f8", chunks=(4096, f[path].shape[1]))
        return _where(path)
    if choice == 1:
        path = "demos/0002"
        _replace(f, path, shape=(900_000, f[path].shape[1]), dtype="f8", chunks=(4096, f[path].shape[1]))
        return "declares"
    if choice == 2:
        _replace(f, "models/ball/priors", shape=(10**8,), dtype="f8", chunks=(10**5,))
        return "model 'ball'"
    f["demos"].attrs["count"] = 10**12
    return "group 'demos'"


def bad_metadata(f, rng):
    d = f"demos/{rng.integers(len(f['demos'])):04d}"
    ds = f[d]
    cols = json.loads(ds.attrs["columns"])
    edits: list[Callable[[], str | None]] = [
        lambda: f.attrs.__setitem__("schema_version", 99) or "schema_version",
        lambda: f.attrs.__setitem__("schema_version", 0) or "schema_version",
        lambda: f.attrs.__setitem__("format", "someone else's file") or "format",
        lambda: f.attrs.__setitem__("kind", "journal") or "kind",
        lambda: f.attrs.__setitem__("robot", "../../etc") or "robot",
        lambda: f.attrs.__setitem__("robot", "nosuchbot") or "robot",
        lambda: ds.attrs.__setitem__("columns", "[\"t\", ") or "columns",
        lambda: ds.attrs.__setitem__("columns", json.dumps(cols[:-1] + ["joint/no_such_joint"])) or "no_such_joint",
        lambda: ds.attrs.__setitem__("columns", json.dumps(cols[:4] + [cols[5], cols[4]] + cols[6:])) or "columns",
        lambda: ds.attrs.__setitem__("source", "telepathy") or "source",
        lambda: ds.attrs.__setitem__("uid", "not-a-uid") or "uid",
        lambda: ds.attrs.__setitem__("enabled", 7) or "enabled",
        lambda: ds.attrs.__setitem__("landmark_names", json.dumps(["ball", "ball"])) or "landmark_poses",
        lambda: f["demos/0001"].attrs.__setitem__("uid", f["demos/0000"].attrs["uid"]) or "uid",
        lambda: f["models"].attrs.__setitem__("frames", json.dumps(["ball", "world"])) or "group 'models'",
        lambda: f["reproductions"].attrs.__setitem__("count", 2) or "group 'reproductions'",
        lambda: _replace(f, "models/ball/settings", "{not json", dtype=h5py.string_dtype()) or "model 'ball'",
        lambda: _replace(f, "models/ball/settings", "[1, 2]", dtype=h5py.string_dtype()) or "model 'ball'",
    ]

    def t_not_increasing():
        a = ds[()]
        a[[3, 4], 0] = a[[4, 3], 0]
        ds[...] = a
        return _where(d)

    def t_not_uniform():
        a = ds[()]
        a[5:, 0] += 0.003
        ds[...] = a
        return _where(d)

    def trans_not_stochastic():
        f["models/ball/trans"][0, 0] = f["models/ball/trans"][0, 0] + 0.5
        return "model 'ball' 'trans'"

    def covs_not_pd():
        c = f["models/ball/covs"][()]
        c[1] = -np.eye(c.shape[1])
        f["models/ball/covs"][...] = c
        return "model 'ball' 'covs'"

    def covs_asymmetric():
        c = f["models/ball/covs"][()]
        c[0, 0, 1] += 1.0
        f["models/ball/covs"][...] = c
        return "model 'ball' 'covs'"

    edits += [t_not_increasing, t_not_uniform, trans_not_stochastic, covs_not_pd, covs_asymmetric]
    return edits[rng.integers(len(edits))]()


MUTATORS = [delete_object, delete_attribute, wrong_shape, wrong_dtype, wrong_attribute_type,
            inject_nonfinite, non_unit_quaternion, huge_declared_size, bad_metadata, bad_metadata]


def make_variants(original: Path, folder: Path, rng: np.random.Generator) -> list[tuple[Path, str, str | None]]:
    """(path, description, field the message must name) for N_VARIANTS corrupted copies."""
    data = original.read_bytes()
    out = []
    for i in range(N_VARIANTS):
        path = folder / f"variant_{i:03d}.h5"
        if i < 60:
            cut = int(rng.integers(0, len(data)))
            path.write_bytes(data[:cut])
            out.append((path, f"truncated at {cut}", None))
        elif i < 120:
            buf = bytearray(data)
            for pos in rng.integers(0, len(data), size=int(rng.integers(1, 9))):
                buf[pos] ^= int(rng.integers(1, 256))  # never a no-op
            path.write_bytes(bytes(buf))
            out.append((path, "bytes flipped", None))
        else:
            shutil.copyfile(original, path)
            mutator = MUTATORS[i % len(MUTATORS)]
            with h5py.File(path, "r+") as f:
                expect = mutator(f, rng)
            reseal = i % 12 != 0  # a few stay unsealed: the checksum must catch those
            if reseal:
                seal_file(path)
            out.append((path, f"{mutator.__name__}{'' if reseal else ' (not resealed)'}",
                        expect if reseal else ".bak file"))
    return out


@pytest.fixture(scope="module")
def valid_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("fuzz") / "valid.h5"
    save_session(synthetic_session("wam", n_demos=4, n_samples=60, seed=11), path)
    load_session(path)  # it is valid
    return path


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest() if path.exists() else "missing"


def test_every_corrupted_variant_raises_session_error(valid_file, tmp_path):
    original_digest = _digest(valid_file)
    variants = make_variants(valid_file, tmp_path, np.random.default_rng(2024))
    digests = {p: _digest(p) for p, _, _ in variants}

    proc = subprocess.Popen([sys.executable, "-c", WORKER], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True, bufsize=1)
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=lambda: [lines.put(x) for x in proc.stdout], daemon=True).start()
    failures = []
    try:
        assert lines.get(timeout=60).strip() == "ready"
        for path, what, expect in variants:
            proc.stdin.write(f"{path}\n")
            proc.stdin.flush()
            try:
                reply = lines.get(timeout=30).rstrip("\n")
            except queue.Empty:
                pytest.fail(f"{path.name} ({what}): load did not return (worker died or hung)")
            seconds, kind, message = reply.split(" ", 2)
            if float(seconds) > HANG_SECONDS:
                failures.append(f"{path.name} ({what}): took {seconds} s")
            if kind != "SessionError":
                failures.append(f"{path.name} ({what}): {kind} {message}")
            elif not (message.startswith(path.name) and message.endswith(".")):
                failures.append(f"{path.name} ({what}): message is not a sentence about the file: {message}")
            elif expect is not None and expect not in message:
                failures.append(f"{path.name} ({what}): message does not name {expect!r}: {message}")
    finally:
        proc.stdin.close()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    assert failures == [], "\n".join(failures[:20])
    assert _digest(valid_file) == original_digest
    assert all(_digest(p) == d for p, d in digests.items()), "a load modified a file"
