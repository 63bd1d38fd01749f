"""viser's websocket frames as the browser decodes them.

Protocol (viser 1.1.1, see ``viser/infra/_infra.py`` and the client's
``WebsocketClientWorker.ts``): the subprotocol is ``viser-v<version>``; client -> server
frames are one msgpack dict ``{"type": <message class name>, **fields}``; server -> client
frames are ``[u64 raw size][u64 zstd size][zstd(msgpack {"messages", "timestampSec",
"binaryBufferLengths"})][pad to 8][binary buffers, each 8-aligned]`` with numpy arrays sent
as ``{"__binary_index": i, "dtype": ...}`` placeholders. The server registers a client only
after its first ``ViewerCameraMessage``; ``ReplayDoneMessage`` ends the initial replay.
"""

from __future__ import annotations

from typing import Any

import msgspec.msgpack
import numpy as np
import zstandard


def decode_frame(frame: bytes, decompressor: zstandard.ZstdDecompressor | None = None) -> list[dict[str, Any]]:
    """Decode one server -> client websocket frame into its list of message dicts.

    Binary placeholders become flat numpy arrays (views into ``frame``), as in the browser.
    """
    decompressor = decompressor or zstandard.ZstdDecompressor()
    raw_size = int.from_bytes(frame[0:8], "little")
    zstd_size = int.from_bytes(frame[8:16], "little")
    inner = decompressor.decompress(frame[16:16 + zstd_size], max_output_size=raw_size)
    payload = msgspec.msgpack.decode(inner)
    offsets = []
    offset = 16 + zstd_size
    for length in payload.get("binaryBufferLengths") or ():
        offset += (8 - offset % 8) % 8
        offsets.append((offset, length))
        offset += length
    messages = payload["messages"]
    if offsets:
        view = memoryview(frame)
        messages = [_replace_placeholders(m, view, offsets) for m in messages]
    return messages


def _replace_placeholders(obj: Any, view: memoryview, offsets: list[tuple[int, int]]) -> Any:
    if isinstance(obj, dict):
        if "__binary_index" in obj and "dtype" in obj:
            start, length = offsets[obj["__binary_index"]]
            return np.frombuffer(view[start:start + length], dtype=np.dtype(obj["dtype"]))
        return {k: _replace_placeholders(v, view, offsets) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_replace_placeholders(v, view, offsets) for v in obj]
    return obj
