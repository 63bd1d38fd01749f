"""The headless client: one browser-like connection to a viser server (see
:mod:`teach_app.testing`), keeping the scene and the GUI as the server's messages describe them."""

from __future__ import annotations

import threading
import time
import uuid as uuid_module
from collections.abc import Callable, Sequence
from typing import Any
from urllib.parse import urlsplit

import msgspec.msgpack
import numpy as np
import viser
import websockets.exceptions
import websockets.sync.client
import zstandard

from teach_app.testing.wire import decode_frame

#: Bytes per ``FileTransferPart``, as the browser's upload button sends them.
UPLOAD_CHUNK_BYTES = 512 * 1024
#: The browser throttles gizmo updates to one per 50 ms.
DRAG_INTERVAL_S = 0.05


def page_origin(url: str) -> str:
    """The ``Origin`` a browser sends for the page at ``url`` (``ws://h:p/x`` -> ``http://h:p``)."""
    parts = urlsplit(url)
    scheme = {"ws": "http", "wss": "https"}.get(parts.scheme, parts.scheme or "http")
    return f"{scheme}://{parts.netloc}"


def _quat_matrix(wxyz: Sequence[float]) -> np.ndarray:
    w, x, y, z = np.asarray(wxyz, dtype=float) / np.linalg.norm(wxyz)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


class HeadlessClient:
    """One browser-like connection to a viser server.

    Args:
        url: the page address, e.g. ``"http://127.0.0.1:8080"`` (``ws://`` also accepted).
        timeout: seconds to wait for the connection and the initial scene replay.
        origin: the ``Origin`` header to send, as a browser showing the page does; default the
            page's own origin (the server refuses other pages' origins, see
            :mod:`teach_app.server.guards`); ``None`` sends none.

    Attributes (all kept up to date from the server's messages by a receiver thread):
        nodes: scene node name -> properties: ``type`` (message class), ``position (3,)``,
            ``wxyz (4,)``, ``visible`` and the node's own props (e.g. ``points`` of a line).
        gui: GUI element uuid -> properties: ``type``, ``label``, ``value``,
            ``container_uuid`` and the element's props.
        notifications: every notification shown so far, oldest first (``title``, ``body``...).
        downloads: file name -> bytes of every file the server sent to this client.
    """

    def __init__(self, url: str, *, timeout: float = 20.0, origin: str | None = "") -> None:
        ws_url = url.replace("http://", "ws://").replace("https://", "wss://")
        if not ws_url.startswith(("ws://", "wss://")):
            ws_url = "ws://" + ws_url
        if origin == "":
            origin = page_origin(ws_url)
        self.url = url
        self._cond = threading.Condition(threading.RLock())
        self._nodes: dict[str, dict[str, Any]] = {}
        self._gui: dict[str, dict[str, Any]] = {}
        self._notifications: dict[str, dict[str, Any]] = {}
        self._notification_log: list[dict[str, Any]] = []
        self._transfers: dict[str, dict[str, Any]] = {}
        self._downloads: dict[str, bytes] = {}
        self._replay_done = False
        self._closed = False
        self.messages_received = 0
        self._decompressor = zstandard.ZstdDecompressor()
        self._ws = websockets.sync.client.connect(
            ws_url, subprotocols=[f"viser-v{viser.__version__}"], max_size=None,
            compression=None, open_timeout=timeout, origin=origin,
        )
        self._receiver = threading.Thread(target=self._receive_loop, name="headless-client", daemon=True)
        self._receiver.start()
        # The server counts a client as connected only after its first camera message.
        self.send({
            "type": "ViewerCameraMessage", "wxyz": (1.0, 0.0, 0.0, 0.0), "position": (2.0, -2.0, 1.5),
            "fov": 1.0, "near": 0.01, "far": 100.0, "image_height": 720, "image_width": 1280,
            "look_at": (0.0, 0.0, 0.5), "up_direction": (0.0, 0.0, 1.0),
        })
        self.wait_for(lambda c: c._replay_done, timeout=timeout)

    # -- context manager -------------------------------------------------------------------
    def __enter__(self) -> HeadlessClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the websocket and stop the receiver thread."""
        self._ws.close()
        self._receiver.join(timeout=5.0)

    # -- state -----------------------------------------------------------------------------
    @property
    def nodes(self) -> dict[str, dict[str, Any]]:
        """A snapshot of the scene: node name -> properties."""
        with self._cond:
            return {name: dict(props) for name, props in self._nodes.items()}

    @property
    def gui(self) -> dict[str, dict[str, Any]]:
        """A snapshot of the GUI: element uuid -> properties."""
        with self._cond:
            return {uuid: dict(props) for uuid, props in self._gui.items()}

    @property
    def notifications(self) -> list[dict[str, Any]]:
        with self._cond:
            return [dict(n) for n in self._notification_log]

    @property
    def downloads(self) -> dict[str, bytes]:
        with self._cond:
            return dict(self._downloads)

    @property
    def closed(self) -> bool:
        return self._closed

    def world_transform(self, name: str) -> np.ndarray:
        """``(4, 4)`` world pose of scene node ``name``, composing its parents' poses."""
        with self._cond:
            parts = [p for p in name.split("/") if p]
            T = np.eye(4)
            for i in range(1, len(parts) + 1):
                node = self._nodes.get("/" + "/".join(parts[:i]))
                if node is None:
                    continue
                local = np.eye(4)
                local[:3, :3] = _quat_matrix(node["wxyz"])
                local[:3, 3] = node["position"]
                T = T @ local
            return T

    def find_gui(self, label: str, *, within: str | None = None) -> dict[str, Any]:
        """The GUI element labelled ``label`` (inside the folder/modal labelled ``within``)."""
        with self._cond:
            matches = self._labelled(label, within)
            if len(matches) != 1:
                labels = sorted({str(g.get("label")) for g in self._gui.values()})
                raise LookupError(
                    f"{len(matches)} GUI elements labelled {label!r}"
                    + (f" inside {within!r}" if within else "")
                    + f"; pass within= to choose one. Labels present: {labels}"
                )
            return dict(matches[0])

    def _labelled(self, label: str, within: str | None) -> list[dict[str, Any]]:
        """The GUI elements labelled ``label`` (inside ``within``); call with ``_cond`` held."""
        return [g for g in self._gui.values()
                if g.get("label") == label and (within is None or self._inside(g, within))]

    def gui_value(self, label: str, *, within: str | None = None) -> Any:
        """Current value of the GUI element labelled ``label`` (markdown: its text)."""
        element = self.find_gui(label, within=within)
        return element.get("value", element.get("_markdown", element.get("content")))

    def _inside(self, element: dict[str, Any], folder_label: str) -> bool:
        container = element.get("container_uuid")
        seen = set()
        while container in self._gui and container not in seen:
            seen.add(container)
            parent = self._gui[container]
            if parent.get("label") == folder_label:
                return True
            container = parent.get("container_uuid")
        return False

    def wait_for(self, predicate: Callable[[HeadlessClient], bool], timeout: float = 10.0) -> None:
        """Block until ``predicate(self)`` is true; re-checked after every server frame.

        Raises:
            TimeoutError: after ``timeout`` seconds, or if the connection closed.
        """
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                try:
                    if predicate(self):
                        return
                except (KeyError, LookupError, IndexError, TypeError):
                    pass  # The state the predicate looks at has not arrived yet.
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self._closed:
                    raise TimeoutError(
                        f"condition not met within {timeout} s"
                        + (" (connection closed)" if self._closed else "")
                    )
                self._cond.wait(min(remaining, 0.1))

    # -- actions ---------------------------------------------------------------------------
    def send(self, message: dict[str, Any]) -> None:
        """Send one raw client -> server message (``{"type": ..., **fields}``)."""
        self._ws.send(msgspec.msgpack.encode(message))

    def drag(self, name: str, positions: np.ndarray | Sequence[Sequence[float]],
             wxyz: np.ndarray | Sequence[float] | None = None, *, interval: float = DRAG_INTERVAL_S) -> None:
        """Drag the gizmo ``name`` through ``positions (N, 3)`` (in its parent frame).

        Sends a drag start, one update per position every ``interval`` seconds (the browser's
        own throttle), then a drag end. ``wxyz`` is one ``(4,)`` orientation or ``(N, 4)``, one
        per position; ``None`` keeps the gizmo's current orientation.
        """
        positions = np.atleast_2d(np.asarray(positions, dtype=float))
        with self._cond:
            node = self._nodes.get(name)
            if node is None or node["type"] != "TransformControlsMessage":
                raise LookupError(f"no gizmo named {name!r}; gizmos present: "
                                  f"{sorted(n for n, p in self._nodes.items() if p['type'] == 'TransformControlsMessage')}")
            owner = node.get("owner", "")
            current = np.asarray(node["wxyz"], dtype=float)
        orientations = np.broadcast_to(current if wxyz is None else np.asarray(wxyz, dtype=float),
                                       (len(positions), 4))
        self.send({"type": "TransformControlsDragStartMessage", "name": name, "owner": owner})
        start = time.perf_counter()
        for i, (p, q) in enumerate(zip(positions, orientations)):
            delay = start + i * interval - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            with self._cond:  # The browser moves its own copy of the gizmo as it drags.
                if name in self._nodes:
                    self._nodes[name]["position"] = p.copy()
                    self._nodes[name]["wxyz"] = q.copy()
            self.send({"type": "TransformControlsUpdateMessage", "name": name,
                       "wxyz": tuple(map(float, q)), "position": tuple(map(float, p)), "owner": owner})
        self.send({"type": "TransformControlsDragEndMessage", "name": name, "owner": owner})

    def _enabled(self, label: str, within: str | None, timeout: float) -> dict[str, Any]:
        """The element labelled ``label`` once it has arrived and is enabled, as a person waits
        for a dialog's buttons to appear (they follow its title) or for a greyed-out input (the
        server refuses values for disabled inputs).

        Raises:
            LookupError: at once if several elements match; after ``timeout`` s if none does.
            TimeoutError: if the element stayed disabled for ``timeout`` s.
        """
        try:
            self.wait_for(lambda c: bool(c._labelled(label, within)), timeout)
        except TimeoutError:
            pass  # find_gui raises the LookupError, naming the labels present
        element = self.find_gui(label, within=within)  # (several: a LookupError at once)
        if element.get("disabled"):
            try:
                self.wait_for(lambda c: not c.find_gui(label, within=within).get("disabled"), timeout)
            except TimeoutError:
                raise TimeoutError(f"{label!r} stayed disabled for {timeout} s") from None
            element = self.find_gui(label, within=within)
        return element

    def click(self, label: str, *, within: str | None = None, timeout: float = 10.0) -> None:
        """Click the button labelled ``label``, waiting up to ``timeout`` s for it to arrive and be
        enabled."""
        element = self._enabled(label, within, timeout)
        self.send({"type": "GuiUpdateMessage", "uuid": element["uuid"], "updates": {"value": True}})

    def set(self, label: str, value: Any, *, within: str | None = None, timeout: float = 10.0) -> None:
        """Set the value of the input labelled ``label`` (checkbox, slider, dropdown, text),
        waiting up to ``timeout`` s for it to arrive and be enabled."""
        element = self._enabled(label, within, timeout)
        if isinstance(value, np.generic):
            value = value.item()
        with self._cond:
            self._gui[element["uuid"]]["value"] = value
        self.send({"type": "GuiUpdateMessage", "uuid": element["uuid"], "updates": {"value": value}})

    def upload(self, label: str, filename: str, data: bytes, *, within: str | None = None,
               mime_type: str = "application/octet-stream") -> None:
        """Upload ``data`` as the file ``filename`` through the upload button ``label``."""
        element = self.find_gui(label, within=within)
        transfer = str(uuid_module.uuid4())
        parts = [data[i:i + UPLOAD_CHUNK_BYTES] for i in range(0, len(data), UPLOAD_CHUNK_BYTES)]
        self.send({"type": "FileTransferStartUpload", "source_component_uuid": element["uuid"],
                   "transfer_uuid": transfer, "filename": filename, "mime_type": mime_type,
                   "part_count": len(parts), "size_bytes": len(data)})
        for i, part in enumerate(parts):
            self.send({"type": "FileTransferPart", "source_component_uuid": element["uuid"],
                       "transfer_uuid": transfer, "part_index": i, "content": bytes(part)})

    # -- receiving -------------------------------------------------------------------------
    def _receive_loop(self) -> None:
        try:
            for frame in self._ws:
                if isinstance(frame, str):
                    continue
                messages = decode_frame(frame, self._decompressor)
                self._received(frame, messages)
                with self._cond:
                    for message in messages:
                        self._apply(message)
                    self.messages_received += len(messages)
                    self._cond.notify_all()
        except websockets.exceptions.ConnectionClosed:
            pass
        finally:
            with self._cond:
                self._closed = True
                self._cond.notify_all()

    def _received(self, frame: bytes, messages: list[dict[str, Any]]) -> None:
        """Called with every websocket frame and its decoded messages, before they are applied
        (a subclass may log them: ``teach-app bench page`` counts the bytes per drag update)."""

    def _apply(self, m: dict[str, Any]) -> None:
        kind = m.get("type", "")
        if kind == "ReplayDoneMessage":
            self._replay_done = True
        elif kind == "RemoveSceneNodeMessage":
            self._nodes.pop(m["name"], None)
        elif kind == "SetPositionMessage":
            if m["name"] in self._nodes:
                self._nodes[m["name"]]["position"] = np.asarray(m["position"], dtype=float)
        elif kind == "SetOrientationMessage":
            if m["name"] in self._nodes:
                self._nodes[m["name"]]["wxyz"] = np.asarray(m["wxyz"], dtype=float)
        elif kind == "SetSceneNodeVisibilityMessage":
            if m["name"] in self._nodes:
                self._nodes[m["name"]]["visible"] = bool(m["visible"])
        elif kind == "SceneNodeUpdateMessage":
            if m["name"] in self._nodes:
                self._nodes[m["name"]].update(m["updates"])
        elif "name" in m and isinstance(m.get("props"), dict) and kind.endswith("Message") and "uuid" not in m:
            self._nodes[m["name"]] = {"type": kind, "position": np.zeros(3), "wxyz": np.array([1.0, 0, 0, 0]),
                                      "visible": True, "owner": m.get("owner", ""), **m["props"]}
        elif kind == "GuiUpdateMessage":
            if m["uuid"] in self._gui:
                self._gui[m["uuid"]].update(m["updates"])
        elif kind in ("GuiRemoveMessage", "GuiCloseModalMessage"):
            self._remove_gui(m["uuid"])
        elif kind == "GuiModalMessage":
            self._gui[m["uuid"]] = {"type": kind, "uuid": m["uuid"], "label": m["title"], "container_uuid": None}
        elif kind.startswith("Gui") and "uuid" in m and isinstance(m.get("props"), dict):
            element = {"type": kind, "uuid": m["uuid"], "container_uuid": m.get("container_uuid"), **m["props"]}
            if "value" in m:
                element["value"] = m["value"]
            self._gui[m["uuid"]] = element
        elif kind == "NotificationShowMessage":
            note = {"uuid": m["uuid"], **m["props"]}
            self._notifications[m["uuid"]] = note
            self._notification_log.append(note)
        elif kind == "NotificationUpdateMessage":
            if m["uuid"] in self._notifications:
                self._notifications[m["uuid"]].update(m["props"])
        elif kind == "RemoveNotificationMessage":
            self._notifications.pop(m["uuid"], None)
        elif kind == "FileTransferStartDownload":
            self._transfers[m["transfer_uuid"]] = {"filename": m["filename"], "count": m["part_count"], "parts": {}}
            if m["part_count"] == 0:
                self._downloads[m["filename"]] = b""
        elif kind == "FileTransferPart" and m.get("source_component_uuid") is None:
            transfer = self._transfers.get(m["transfer_uuid"])
            if transfer is not None:
                transfer["parts"][m["part_index"]] = bytes(m["content"])
                if len(transfer["parts"]) == transfer["count"]:
                    data = b"".join(transfer["parts"][i] for i in range(transfer["count"]))
                    self._downloads[transfer["filename"]] = data
                    del self._transfers[m["transfer_uuid"]]

    def _remove_gui(self, uuid: str) -> None:
        doomed = {uuid}
        changed = True
        while changed:  # Children of a removed folder/modal go with it.
            extra = {u for u, g in self._gui.items() if g.get("container_uuid") in doomed} - doomed
            changed = bool(extra)
            doomed |= extra
        for u in doomed:
            self._gui.pop(u, None)
