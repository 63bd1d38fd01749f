"""The structure of a session file, inspected before any of its data is read.

A session file holds only what a session needs: a tree of groups (hard links only, each
object linked once) and datasets of numbers or text stored *in the file*, contiguously,
compactly or in plain (unfiltered) chunks. Everything else HDF5 can express is refused here
from the structure alone, before libhdf5 decodes a byte of data, because reading it is what
does the harm:

- soft, external and user-defined links (an external link opens any file on the machine,
  e.g. a FIFO, which blocks for ever while holding h5py's global lock);
- virtual datasets (their source is any HDF5 file on the machine, or this one: reading one
  from memory has crashed the process) and external raw storage (``H5Pset_external``: the
  bytes of ``/etc/passwd`` would load as a text and be handed back by "Download session");
- filters (teach_app's writer uses none, :mod:`teach_app.session.h5_write`): a gzip chunk of
  1 MB can inflate to gigabytes, and it is refused without inflating it;
- datatypes other than integers, floats and strings (compound, reference, opaque, array,
  variable-length sequences), committed datatypes as objects, null dataspaces;
- data that was declared but never written (a 1.5 GB fixed-length string of fill value, a
  chunked array without its chunks), chunks whose stored size is not their declared size,
  and declared sizes larger than the file could hold.

Memory is then bounded by the bytes actually decoded: every dataset's bytes lie in the file
(checked against its storage), fixed-length texts are bounded by their declared size, and
the lengths of variable-length strings are read from their descriptors in the file image and
checked against the global heap before libhdf5 allocates anything for them. Every refusal is
a :class:`SessionError` naming the field (``demonstration 3``, ``model 'ball' 'settings'``).
"""

from __future__ import annotations

from typing import Any

import h5py
import numpy as np

from teach_app.session.checks import MAX_CHANNELS, MAX_DEMONSTRATIONS, MAX_TEXT, SessionError

#: The deepest object of a session file (schema 1: /demos/<NNNN>/poses/<effector>).
MAX_DEPTH = 4
#: Links in one group, objects in the file, attributes on one object, chunks of one dataset.
MAX_LINKS = MAX_DEMONSTRATIONS + 16
MAX_OBJECTS = 4 * MAX_DEMONSTRATIONS + 4 * MAX_CHANNELS + 64
MAX_ATTRIBUTES = 32
MAX_CHUNKS = 10_000
#: Bytes of one attribute's fixed-size data (landmark_poses of MAX_CHANNELS landmarks fit).
MAX_ATTRIBUTE_BYTES = MAX_TEXT
#: Bytes of one text (UTF-8 notes of MAX_TEXT characters, the journal's list of 10,000 names).
MAX_TEXT_BYTES = 16 * MAX_TEXT

_CLASS_NAMES = {h5py.h5t.COMPOUND: "compound (or complex)", h5py.h5t.REFERENCE: "reference",
                h5py.h5t.OPAQUE: "opaque", h5py.h5t.ARRAY: "array", h5py.h5t.VLEN: "variable-length sequence",
                h5py.h5t.BITFIELD: "bitfield", h5py.h5t.TIME: "time", h5py.h5t.ENUM: "enum"}
_LAYOUTS = {h5py.h5d.COMPACT: "compact", h5py.h5d.CONTIGUOUS: "contiguous", h5py.h5d.CHUNKED: "chunked",
            h5py.h5d.VIRTUAL: "virtual"}


def field_name(path: str) -> str:
    """The field an HDF5 path holds, in the words of the reader's messages.

    ``demos/0003`` -> ``demonstration 3``, ``models/ball/covs`` -> ``model 'ball' 'covs'``,
    ``reproductions/0000/t`` -> ``reproduction 0 't'``, ``landmarks/ball`` -> ``landmark 'ball'``.
    """
    parts = path.strip("/").split("/")
    head = parts[0]
    if head == "demos" and len(parts) >= 2 and parts[1].isdigit():
        return " ".join([f"demonstration {int(parts[1])}", *(repr(p) for p in parts[2:])])
    if head == "reproductions" and len(parts) >= 2 and parts[1].isdigit():
        return " ".join([f"reproduction {int(parts[1])}", *(repr(p) for p in parts[2:])])
    if head == "models" and len(parts) >= 2:
        return " ".join([f"model {parts[1]!r}", *(repr(p) for p in parts[2:])])
    if head == "landmarks" and len(parts) >= 2:
        return " ".join([f"landmark {parts[1]!r}", *(repr(p) for p in parts[2:])])
    if len(parts) == 1 and head:
        return f"{'entry' if head == 'manifest' else 'object'} {head!r}"
    return f"object {'/' + '/'.join(parts)!r}" if head else "file"


def _storage_size(aid: Any) -> int:
    try:
        return int(aid.get_storage_size())
    except RuntimeError:  # h5py reports a size of 0 as an error
        return 0


def _text(raw: bytes, limit: int = 120) -> str:
    s = raw.decode("utf-8", "replace")
    return s if len(s) <= limit else s[:limit] + "..."


class _Inspector:
    """One pass over a file's tree (see the module docstring)."""

    def __init__(self, f: h5py.File, image: Any) -> None:
        self.f = f
        self.raw = image
        self.image = memoryview(image).cast("B")
        fcpl = f.id.get_create_plist()
        self.base = int(fcpl.get_userblock())
        self.sizeof_addr, self.sizeof_size = (int(n) for n in fcpl.get_sizes())
        #: bytes of decoded data the file may still make us allocate
        self.left = 8 * len(self.image) + 2**20
        self.objects = 0
        self.seen: set[int] = set()
        self.heaps: dict[int, dict[int, int]] = {}

    # -- the tree --------------------------------------------------------------------------
    def run(self) -> None:
        root = h5py.h5o.open(self.f.id, b"/")
        self._attributes(root, "file")
        stack: list[tuple[Any, str, int]] = [(root, "", 0)]
        while stack:
            gid, path, depth = stack.pop()
            for raw in self._names(gid, path):
                try:
                    name = raw.decode("utf-8")
                except UnicodeDecodeError:
                    raise SessionError(f"{field_name(path)} holds an object whose name is not UTF-8 text.") from None
                child = f"{path}/{name}" if path else name
                where = field_name(child)
                self._link(gid, raw, where)
                oid = h5py.h5o.open(gid, raw)
                info = h5py.h5o.get_info(oid)
                if info.addr in self.seen or info.rc != 1:
                    raise SessionError(f"{where} is linked from more than one place in the file; a "
                                       "session file is a plain tree.")
                self.seen.add(info.addr)
                self.objects += 1
                if self.objects > MAX_OBJECTS:
                    raise SessionError(f"the file holds more than {MAX_OBJECTS} objects, more than a "
                                       "session can have.")
                if info.type == h5py.h5o.TYPE_GROUP:
                    if depth + 1 >= MAX_DEPTH:
                        raise SessionError(f"{where} is a group nested deeper than a session file's layout.")
                    self._attributes(oid, where)
                    stack.append((oid, child, depth + 1))
                elif info.type == h5py.h5o.TYPE_DATASET:
                    if depth + 1 > MAX_DEPTH:
                        raise SessionError(f"{where} is nested deeper than a session file's layout.")
                    self._dataset(oid, where)
                    self._attributes(oid, where)
                else:
                    raise SessionError(f"{where} is a named datatype, not a group or a dataset; a "
                                       "session file holds only groups and datasets.")
        self._heap_sizes()  # after the walk, which names the field of a text dataset

    def _names(self, gid: Any, path: str) -> list[bytes]:
        n = gid.get_num_objs()
        if n > MAX_LINKS:
            raise SessionError(f"{field_name(path) if path else 'the file'} holds {n} entries; the "
                               f"limit is {MAX_LINKS}.")
        names: list[bytes] = []
        gid.links.iterate(names.append)
        return names

    def _link(self, gid: Any, raw: bytes, where: str) -> None:
        kind = gid.links.get_info(raw).type
        if kind == h5py.h5l.TYPE_HARD:
            return
        if kind == h5py.h5l.TYPE_SOFT:
            target = _text(gid.links.get_val(raw))
            raise SessionError(f"{where} is a soft link to {target!r}; a session file holds its data "
                               "itself, so links are refused.")
        if kind == h5py.h5l.TYPE_EXTERNAL:
            filename, obj = gid.links.get_val(raw)
            raise SessionError(f"{where} is an external link to {_text(obj)!r} in the file "
                               f"{_text(filename)!r}; a session file holds its data itself, so the "
                               "link is refused without following it.")
        raise SessionError(f"{where} is a user-defined HDF5 link (type {kind}); a session file holds "
                           "its data itself, so links are refused.")

    # -- datasets --------------------------------------------------------------------------
    def _dataset(self, dsid: Any, where: str) -> None:
        dcpl = dsid.get_create_plist()
        layout = dcpl.get_layout()
        if layout == h5py.h5d.VIRTUAL:
            sources = {_text(dcpl.get_virtual_filename(i).encode()) for i in range(min(dcpl.get_virtual_count(), 3))}
            raise SessionError(f"{where} is an HDF5 virtual dataset (its data would come from "
                               f"{', '.join(sorted(map(repr, sources))) or 'elsewhere'}); a session file "
                               "holds its data itself, so it is refused without reading it.")
        if layout not in (h5py.h5d.COMPACT, h5py.h5d.CONTIGUOUS, h5py.h5d.CHUNKED):
            raise SessionError(f"{where} has HDF5 storage layout {layout}; session files store data "
                               "contiguously or in chunks.")
        if dcpl.get_external_count() > 0:
            name = _text(dcpl.get_external(0)[0])
            raise SessionError(f"{where} keeps its data in the external file {name!r}; a session file "
                               "holds its data itself, so it is refused without reading it.")
        if dcpl.get_nfilters() > 0:
            names = [_text(dcpl.get_filter(i)[3]) or f"#{dcpl.get_filter(i)[0]}" for i in range(dcpl.get_nfilters())]
            raise SessionError(f"{where} is stored through the HDF5 filter(s) {', '.join(map(repr, names))}; "
                               "teach_app writes no filters, so it is refused without decoding it.")
        tid = dsid.get_type()
        vlen = self._check_type(tid, where, attribute=False)
        space = dsid.get_space()
        if space.get_simple_extent_type() == h5py.h5s.NULL:
            raise SessionError(f"{where} has a null dataspace (no shape); session datasets hold data.")
        shape = tuple(int(n) for n in space.get_simple_extent_dims())
        if len(shape) > 3:
            raise SessionError(f"{where} has {len(shape)} dimensions; session datasets have at most 3.")
        n = int(np.prod(shape, dtype=object)) if shape else 1
        element = self._descriptor_size() if vlen else int(tid.get_size())
        declared = n * element
        self._take(declared + (n * 16 if vlen else 0), where)
        if layout == h5py.h5d.CHUNKED:
            if vlen:
                raise SessionError(f"{where} is a text stored in chunks; session files store texts "
                                   "contiguously.")
            self._chunks(dsid, dcpl, shape, element, where)
            return
        if vlen and layout == h5py.h5d.COMPACT:
            raise SessionError(f"{where} is a text stored compactly; session files store texts contiguously.")
        stored = int(dsid.get_storage_size())
        if stored < declared:
            raise SessionError(f"{where} declares {declared} bytes of data but the file stores {stored}: "
                               "it was never written (or the file is damaged).")
        if layout == h5py.h5d.CONTIGUOUS and declared:
            offset = dsid.get_offset()
            if offset is None or offset + declared > len(self.image):
                raise SessionError(f"{where} declares data beyond the end of the file: the file is damaged.")
            if vlen:
                self._strings(int(offset), n, where)

    def _chunks(self, dsid: Any, dcpl: Any, shape: tuple[int, ...], element: int, where: str) -> None:
        chunk = tuple(int(c) for c in dcpl.get_chunk())
        expected = int(np.prod([-(-s // c) for s, c in zip(shape, chunk)], dtype=object)) if shape else 1
        if expected > MAX_CHUNKS:
            raise SessionError(f"{where} declares {expected} chunks; session files hold at most {MAX_CHUNKS}.")
        have = dsid.get_num_chunks()
        if have < expected:
            raise SessionError(f"{where} declares {expected} chunks of data but the file stores {have}: "
                               "it was never written (or the file is damaged).")
        size = int(np.prod(chunk, dtype=object)) * element
        bad: list[Any] = []

        def check(info: Any) -> None:
            if info.size != size or info.byte_offset + info.size > len(self.image):
                bad.append(info)

        dsid.chunk_iter(check)
        if bad:
            raise SessionError(f"{where} has a chunk of {bad[0].size} bytes where its declared shape "
                               f"makes {size}: the file is damaged or holds data that would have to be "
                               "decoded, so it is refused without decoding it.")

    # -- datatypes and attributes ----------------------------------------------------------
    def _check_type(self, tid: Any, where: str, *, attribute: bool) -> bool:
        """Refuse datatypes a session never holds; True for a variable-length string."""
        cls = tid.get_class()
        if cls == h5py.h5t.STRING:
            if tid.is_variable_str():
                return True
            if tid.get_size() > MAX_TEXT_BYTES:
                raise SessionError(f"{where} declares a text of {tid.get_size()} bytes; the limit is "
                                   f"{MAX_TEXT_BYTES}.")
            return False
        if cls == h5py.h5t.FLOAT and tid.get_size() in (2, 4, 8):
            return False
        if cls == h5py.h5t.INTEGER and tid.get_size() <= 8:
            return False
        if attribute and cls == h5py.h5t.ENUM and tid.get_size() <= 8:  # numpy bools are HDF5 enums
            return False
        kind = _CLASS_NAMES.get(cls, f"{cls}")
        if cls in (h5py.h5t.FLOAT, h5py.h5t.INTEGER):
            kind = f"{'float' if cls == h5py.h5t.FLOAT else 'integer'} of {tid.get_size()} bytes"
        raise SessionError(f"{where} has HDF5 datatype {kind}; session data are float64 numbers and text.")

    def _attributes(self, oid: Any, where: str) -> None:
        count = h5py.h5o.get_info(oid).num_attrs
        if count > MAX_ATTRIBUTES:
            raise SessionError(f"{where} has {count} attributes; the limit is {MAX_ATTRIBUTES}.")
        for i in range(count):
            aid = h5py.h5a.open(oid, index=i)
            label = f"{where} attribute {_text(aid.name)!r}"
            tid = aid.get_type()
            vlen = self._check_type(tid, label, attribute=True)
            n = int(aid.get_space().get_simple_extent_npoints())
            if vlen:
                if n > 8 * MAX_CHANNELS:
                    raise SessionError(f"{label} holds {n} texts; the limit is {8 * MAX_CHANNELS}.")
                self._take(16 * n, label)
                continue
            declared = n * int(tid.get_size())
            if declared > MAX_ATTRIBUTE_BYTES:
                raise SessionError(f"{label} declares {declared} bytes; the limit is {MAX_ATTRIBUTE_BYTES}.")
            stored = _storage_size(aid) if declared else 0
            if stored < declared:
                raise SessionError(f"{label} declares {declared} bytes but the file stores {stored}: "
                                   "the file is damaged.")
            self._take(declared, label)

    # -- variable-length strings -----------------------------------------------------------
    def _descriptor_size(self) -> int:
        """Bytes of one variable-length string's descriptor in the file: length, heap, index."""
        return 4 + self.sizeof_addr + 4

    def _strings(self, offset: int, n: int, where: str) -> None:
        """Check the descriptors at ``offset``: lengths bounded and equal to their heap objects."""
        if self.sizeof_addr not in (2, 4, 8):
            raise SessionError(f"{where}: the file uses {self.sizeof_addr}-byte addresses, which session files do not.")
        desc = np.dtype([("len", "<u4"), ("addr", f"<u{self.sizeof_addr}"), ("idx", "<u4")])
        d = np.frombuffer(self.image, dtype=desc, count=n, offset=offset)
        lengths = d["len"].astype(np.int64)
        total = int(lengths.sum())
        if lengths.size and lengths.max() > MAX_TEXT_BYTES:
            raise SessionError(f"{where} holds a text of {int(lengths.max())} bytes; the limit is "
                               f"{MAX_TEXT_BYTES}.")
        self._take(2 * total, where)  # the bytes, and the str made of them
        for length, addr, idx in zip(lengths.tolist(), d["addr"].tolist(), d["idx"].tolist()):
            if length and self._heap(addr).get(idx) != length:
                raise SessionError(f"{where} holds a text whose length ({length} bytes) does not match "
                                   "the file's heap: the file is damaged.")

    def _heap(self, addr: int) -> dict[int, int]:
        """Object index -> size of the global heap collection at (relative) address ``addr``."""
        if addr not in self.heaps:
            self.heaps[addr] = self._collection(self.base + addr) or {}
        return self.heaps[addr]

    def _collection(self, pos: int) -> dict[int, int] | None:
        """Parse a global heap collection ("GCOL") at absolute ``pos``; None if there is none."""
        img, ss = self.image, self.sizeof_size
        if pos < 0 or pos + 8 + ss > len(img) or img[pos:pos + 4] != b"GCOL" or img[pos + 4] != 1:
            return None
        size = int.from_bytes(img[pos + 8:pos + 8 + ss], "little")
        end = pos + size
        if size < 8 + ss or end > len(img):
            return None
        objects, p = {}, pos + 8 + ss
        while p + 8 + ss <= end:
            idx = int.from_bytes(img[p:p + 2], "little")
            if idx == 0:  # the free space: the rest of the collection
                break
            osize = int.from_bytes(img[p + 8:p + 8 + ss], "little")
            objects[idx] = osize
            p += 8 + ss + osize + (-osize % 8)
        return objects if p <= end + 8 else None

    def _heap_sizes(self) -> None:
        """Refuse a global heap object larger than any text of a session (they hold the texts
        of attributes, whose descriptors the HDF5 API does not show) before any is decoded."""
        raw = self.raw if isinstance(self.raw, (bytes, bytearray)) else self.image.tobytes()
        pos = raw.find(b"GCOL\x01")
        while pos >= 0:
            objects = self._collection(pos)
            pos = raw.find(b"GCOL\x01", pos + 1)
            if objects and max(objects.values()) > MAX_TEXT_BYTES:
                raise SessionError(f"the file holds a text of {max(objects.values())} bytes in its global "
                                   f"heap; texts in a session are at most {MAX_TEXT_BYTES} bytes.")

    def _take(self, nbytes: int, where: str) -> None:
        if nbytes > self.left:
            raise SessionError(f"{where} declares {nbytes} bytes of data, more than the file can hold: "
                               "the file is damaged.")
        self.left -= nbytes


def inspect_file(f: h5py.File, image: Any) -> None:
    """Refuse ``f`` (opened on the bytes ``image``) unless it holds only what a session needs
    (see the module docstring). Reads the structure only; raises :class:`SessionError`."""
    _Inspector(f, image).run()
