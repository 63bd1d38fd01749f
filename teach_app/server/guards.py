"""What the server accepts from a browser tab: only its own page, only offered values, bounded uploads.

viser 1.1.1 accepts a websocket from any web page and takes every GUI value a client sends.
:func:`protect` hooks viser's own extension points (its connect callbacks and its message
handler lists, ``viser/infra/_infra.py`` and ``viser/_gui_api.py``) without forking it:

- **Origin check**: a websocket whose ``Origin`` header is not the page this server serves
  (``http://127.0.0.1:<port>``, ``http://localhost:<port>``, ``http://[::1]:<port>``, the bound
  address, and for ``--host 0.0.0.0`` this machine's own names) is closed with code 1008 before
  any scene or GUI message is sent to it, so a page the user visits elsewhere cannot read the
  session, upload a file or drive the robot. Names are compared, never the ``Host`` header,
  so DNS rebinding does not help either. A connection without an ``Origin`` header is not
  from a web page (browsers always send one) and is accepted: programs on this machine, like
  :class:`teach_app.testing.HeadlessClient`, may drive the server. ``allow_origins`` (the
  CLI's ``--allow-origin``) adds origins for deliberate remote use; ``"*"`` accepts any.
- **Offered values only**: a GUI update may change only an element's value, and only to a
  value the page offered: a dropdown's option, a slider's or number's range, a checkbox's
  bool, a bounded text; disabled or hidden elements and upload buttons take no value. Anything
  else is dropped and the tab is sent the server's value back.
- **Bounded uploads**: a file transfer declaring more than ``max_upload_bytes``, or sending more
  bytes than it declared, is dropped as its parts arrive, before the file is assembled.

Refusals are reported through ``on_refused(client_id, sentence)`` (on a helper thread).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import html
import math
import re
import socket
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import urlsplit

import viser
from viser import _messages

#: The longest text a text field takes (characters).
MAX_TEXT_FIELD = 10_000
#: Uploads a tab may have under way at once.
MAX_UPLOADS_PER_CLIENT = 2
#: Websocket close code for a refused origin ("policy violation").
POLICY_VIOLATION = 1008

_WILDCARD = ("", "0.0.0.0", "::", "[::]")


def markdown_text(text: str) -> str:
    """``text`` shown as itself in a viser markdown element: HTML escaped and markdown
    punctuation backslash-escaped, so a demonstration name or a note never becomes markup."""
    punctuation = re.sub(r"([\\`*_{}\[\]()#+\-.!|~])", r"\\\1", str(text))
    return html.escape(punctuation, quote=False)  # <, >, & as entities (not escaped twice)


def normalise_origin(origin: str) -> tuple[str, str, int] | None:
    """``(scheme, host, port)`` of an origin such as ``http://localhost:8080``; None if malformed."""
    try:
        parts = urlsplit(origin.strip())
        port = parts.port
    except ValueError:
        return None
    if parts.scheme not in ("http", "https") or not parts.hostname:
        return None
    return parts.scheme, parts.hostname.lower(), port or (443 if parts.scheme == "https" else 80)


def check_origin_option(origin: str) -> str:
    """``origin`` if it is ``*`` or ``http(s)://host[:port]``; a ``ValueError`` sentence else."""
    if origin.strip() == "*" or normalise_origin(origin) is not None and not urlsplit(origin.strip()).path.strip("/"):
        return origin.strip()
    raise ValueError(f"{origin!r} is not an origin: give scheme, host and port as a browser shows "
                     "them, e.g. http://192.168.1.5:8080, or * to accept every page")


def own_origins(host: str, port: int) -> set[tuple[str, str, int]]:
    """The origins of the page this server serves on ``host``:``port``."""
    names = {"127.0.0.1", "localhost", "::1", host.strip("[]").lower()} - set(_WILDCARD)
    if host in _WILDCARD:  # reachable by this machine's own names and addresses too
        try:
            hostname = socket.gethostname()
            names |= {hostname.lower(), socket.getfqdn(hostname).lower()}
            names |= {info[4][0].lower() for info in socket.getaddrinfo(hostname, None)}
        except OSError:
            pass
    return {("http", name, port) for name in names}


@dataclass
class ClientGuard:
    """The checks :func:`protect` installs on one viser server (see the module docstring)."""

    server: viser.ViserServer
    allow_origins: Sequence[str] = ()
    max_upload_bytes: int = 200 * 2**20
    on_refused: Callable[[int | None, str], None] | None = None
    refused_origins: list[str] = field(default_factory=list)
    refused_values: int = 0
    _reporter: concurrent.futures.ThreadPoolExecutor = field(
        default_factory=lambda: concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="teach-guard"))

    # -- origins ---------------------------------------------------------------------------
    def origin_allowed(self, origin: str | None) -> bool:
        """True for no Origin (not a browser), this server's page, or an allowed origin."""
        if origin is None:
            return True
        if "*" in self.allow_origins:
            return True
        key = normalise_origin(origin)
        if key is None:
            return False
        ws = self.server._websock_server
        allowed = own_origins(ws._host, self.server.get_port())
        allowed |= {k for k in map(normalise_origin, self.allow_origins) if k is not None}
        return key in allowed

    async def check_connection(self, conn: Any) -> None:
        """viser connect callback, run first: close a connection from a foreign page."""
        ws = self.server._websock_server._live_connections.get(conn.client_id)
        if ws is None:
            return
        origins = ws.request.headers.get_all("Origin") if ws.request is not None else []
        origin = origins[0] if len(origins) == 1 else None if not origins else "several origins"
        if self.origin_allowed(origin):
            return
        self.refused_origins.append(str(origin))
        if len(self.refused_origins) <= 20 or len(self.refused_origins) % 1000 == 0:
            print(f"teach-app: refused a connection from the page {origin} (not this server's page); "
                  "to allow it on purpose, start the server with --allow-origin "
                  f"{origin if normalise_origin(str(origin)) else 'ORIGIN'}.", file=sys.stderr, flush=True)
        await ws.close(POLICY_VIOLATION, "origin not allowed")

    # -- GUI values ------------------------------------------------------------------------
    def refusal(self, gui: Any, message: Any) -> str | None:
        """Why a client's ``GuiUpdateMessage`` must be dropped, or None to let it through."""
        handle = gui._gui_input_handle_from_uuid.get(message.uuid)
        if handle is None:
            return None  # viser ignores it
        state = handle._impl
        updates = message.updates
        if not isinstance(updates, dict) or set(updates) != {"value"}:
            return "a tab may change only the value of an input"
        props = state.props
        if getattr(props, "disabled", False) or not getattr(props, "visible", True):
            return f"{getattr(props, 'label', 'the input')!r} is disabled or hidden"
        return value_refusal(props, state.value, updates["value"])

    def wrap_gui(self, gui: Any) -> None:
        """Put the value check in front of ``gui``'s GUI-update and upload handlers."""
        handlers = gui._websock_interface._incoming_handlers
        for i, cb in enumerate(handlers.get(_messages.GuiUpdateMessage, [])):
            if getattr(cb, "__self__", None) is gui:
                handlers[_messages.GuiUpdateMessage][i] = self._checked_update(gui, cb)
        for kind, make in ((_messages.FileTransferStartUpload, self._checked_start),
                           (_messages.FileTransferPart, self._checked_part)):
            for i, cb in enumerate(handlers.get(kind, [])):
                if getattr(cb, "__self__", None) is gui:
                    handlers[kind][i] = make(gui, cb)

    def _checked_update(self, gui: Any, inner: Callable) -> Callable:
        async def handler(client_id: int, message: Any) -> None:
            reason = self.refusal(gui, message)
            if reason is None:
                await inner(client_id, message)
                return
            self.refused_values += 1
            self._resync(gui, client_id, message.uuid)
            self._report(client_id, f"The server refused a value from this tab: {reason}.")
        return handler

    def _resync(self, gui: Any, client_id: int, uuid: str) -> None:
        """Send the server's value back to the tab whose value was refused."""
        handle = gui._gui_input_handle_from_uuid.get(uuid)
        client = self.server.get_clients().get(client_id)
        value = getattr(getattr(handle, "_impl", None), "value", None)
        if client is None or not isinstance(value, (bool, int, float, str, tuple)):
            return
        client._websock_connection.queue_message(_messages.GuiUpdateMessage(uuid, {"value": value}))

    # -- uploads ---------------------------------------------------------------------------
    def _checked_start(self, gui: Any, inner: Callable) -> Callable:
        def handler(client_id: int, message: Any) -> None:
            size, parts = message.size_bytes, message.part_count
            mine = sum(1 for s in gui._current_file_upload_states.values() if s["client_id"] == client_id)
            if not isinstance(size, int) or not isinstance(parts, int) or size < 0 or parts < 0 \
                    or parts > size + 1:
                reason = "the upload declared an impossible size"
            elif size > self.max_upload_bytes:
                reason = (f"the file is {size / 2**20:.1f} MB; the upload limit is "
                          f"{self.max_upload_bytes / 2**20:.0f} MB: load it from disk "
                          "(teach-app serve --session FILE) instead")
            elif mine >= MAX_UPLOADS_PER_CLIENT:
                reason = f"this tab already has {mine} uploads under way; wait until they finish"
            else:
                inner(client_id, message)
                return
            self._report(client_id, f"Upload of {str(message.filename)[:100]!r} refused: {reason}.")
        return handler

    def _checked_part(self, gui: Any, inner: Callable) -> Callable:
        def handler(client_id: int, message: Any) -> None:
            state = gui._current_file_upload_states.get(message.transfer_uuid)
            if state is None:
                return
            if state["client_id"] != client_id:
                return  # another tab's transfer
            content = message.content
            if not isinstance(content, (bytes, bytearray, memoryview)) \
                    or state["transferred_bytes"] + len(content) > min(state["total_bytes"], self.max_upload_bytes):
                gui._current_file_upload_states.pop(message.transfer_uuid, None)
                self._report(client_id, f"Upload of {str(state['filename'])[:100]!r} refused: it sent more "
                                        "bytes than it declared.")
                return
            inner(client_id, message)
        return handler

    # -- reporting -------------------------------------------------------------------------
    def _report(self, client_id: int | None, sentence: str) -> None:
        if self.on_refused is not None:  # off the event loop: the callback may take locks
            self._reporter.submit(self.on_refused, client_id, sentence)

    def close(self) -> None:
        self._reporter.shutdown(wait=False, cancel_futures=True)


def value_refusal(props: Any, current: Any, value: Any) -> str | None:
    """Why ``value`` is not one the element with ``props`` (holding ``current``) offered."""
    label = repr(getattr(props, "label", "the input"))
    if isinstance(props, _messages.GuiButtonProps):
        return None if value is True else f"{label} is a button"
    if isinstance(props, _messages.GuiUploadButtonProps):
        return f"{label} takes files, not values"
    if isinstance(props, _messages.GuiCheckboxProps):
        return None if isinstance(value, bool) else f"{label} takes true or false"
    if isinstance(props, (_messages.GuiDropdownProps, _messages.GuiButtonGroupProps)):
        options = tuple(props.options)
        return None if isinstance(value, str) and value in options else f"{label} did not offer {str(value)[:80]!r}"
    if isinstance(props, _messages.GuiTextProps):
        if not isinstance(value, str):
            return f"{label} takes text"
        return None if len(value) <= MAX_TEXT_FIELD else f"{label} takes at most {MAX_TEXT_FIELD} characters"
    if isinstance(props, (_messages.GuiSliderProps, _messages.GuiNumberProps)):
        if not _finite(value):
            return f"{label} takes a number"
        lo, hi = props.min, props.max
        tol = 1e-9 * max(1.0, abs(lo or 0.0), abs(hi or 0.0))
        if lo is not None and value < lo - tol or hi is not None and value > hi + tol:
            return f"{label} takes numbers from {lo} to {hi}"
        return None
    if isinstance(current, tuple):
        if not isinstance(value, (list, tuple)) or len(value) != len(current) or not all(map(_finite, value)):
            return f"{label} takes {len(current)} numbers"
        lo, hi = getattr(props, "min", None), getattr(props, "max", None)
        lows = lo if isinstance(lo, tuple) else (lo,) * len(value)
        highs = hi if isinstance(hi, tuple) else (hi,) * len(value)
        if any(a is not None and v < a or b is not None and v > b for v, a, b in zip(value, lows, highs)):
            return f"{label} takes values from {lo} to {hi}"
        if isinstance(props, (_messages.GuiRgbProps, _messages.GuiRgbaProps)) and \
                not all(float(v).is_integer() and 0 <= v <= 255 for v in value):
            return f"{label} takes colour values from 0 to 255"
        return None
    if isinstance(current, bool) != isinstance(value, bool) or not isinstance(value, type(current)):
        return f"{label} takes a {type(current).__name__}"
    return None


def in_range(value: Any, bounds: tuple[float, float], what: str, unit: str = "") -> float:
    """``value`` as a float if it is finite and within ``bounds`` (``lo, hi``, with a rounding's
    worth of slack, as a slider sends them), else a ``ValueError``: "<what> must be lo to
    hi<unit>, not <value>"."""
    lo, hi = bounds
    value = float(value)
    if not (math.isfinite(value) and lo - 1e-9 <= value <= hi + 1e-9):
        raise ValueError(f"{what} must be {lo} to {hi}{unit}, not {value}")
    return value


def _finite(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def protect(server: viser.ViserServer, *, allow_origins: Sequence[str] = (), max_upload_bytes: int = 200 * 2**20,
            on_refused: Callable[[int | None, str], None] | None = None) -> ClientGuard:
    """Install the origin check, the value checks and the upload bounds on ``server``.

    The origin check runs before viser's own connect callbacks; connections accepted before
    this call are checked now (and closed if foreign). Client-scoped GUIs are wrapped as
    their clients connect. Returns the :class:`ClientGuard` (its counters are for tests).
    """
    guard = ClientGuard(server, tuple(allow_origins), max_upload_bytes, on_refused)
    ws = server._websock_server
    ws._client_connect_cb.insert(0, guard.check_connection)
    guard.wrap_gui(server.gui)

    server.on_client_connect(lambda client: guard.wrap_gui(client.gui))
    loop = ws._background_event_loop
    for client_id, connection in list(ws._live_connections.items()):
        origin = connection.request.headers.get("Origin") if connection.request is not None else None
        if not guard.origin_allowed(origin) and loop is not None:
            asyncio.run_coroutine_threadsafe(connection.close(POLICY_VIOLATION, "origin not allowed"), loop)
    return guard
