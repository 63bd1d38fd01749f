"""Checks of the command line's values, as ``argparse`` types: a bad value is one sentence and
exit status 2 before anything starts (no traceback, no server left half started).

``--host`` must be an address this machine can listen on: a dotted or IPv6 literal is parsed
without any name lookup (``256.1.1.1`` is no address; looking it up as a name could hang), a
name is resolved within a few seconds, and the address is tried with a throw-away socket.
"""

from __future__ import annotations

import argparse
import ipaddress
import math
import re
import socket
import threading

#: Seconds a host name may take to resolve.
RESOLVE_SECONDS = 3.0
_HOSTNAME = re.compile(r"(?=.{1,253}$)([A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?)(\.[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*\.?")


def bounded_int(low: int, high: int, what: str) -> callable:
    """An argparse type: a whole number from ``low`` to ``high``."""
    def parse(text: str) -> int:
        try:
            value = int(text.strip())
        except ValueError:
            raise argparse.ArgumentTypeError(f"{what} must be a whole number from {low} to {high}, not {text!r}") from None
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"{what} must be a whole number from {low} to {high}, not {value}")
        return value
    parse.__name__ = what  # argparse names the type in some messages
    return parse


port_number = bounded_int(0, 65535, "the port")


def finite_float(text: str) -> float:
    """An argparse type: a finite number."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


def _resolve(name: str) -> list[str]:
    """The addresses of ``name``, within :data:`RESOLVE_SECONDS` (a lookup may hang)."""
    found: list[str] = []
    error: list[str] = []

    def look() -> None:
        try:
            found.extend(sorted({info[4][0] for info in socket.getaddrinfo(name, None, type=socket.SOCK_STREAM)}))
        except OSError as exc:
            error.append(str(exc.strerror or exc))

    thread = threading.Thread(target=look, daemon=True)
    thread.start()
    thread.join(RESOLVE_SECONDS)
    if thread.is_alive():
        raise argparse.ArgumentTypeError(f"the host name {name!r} did not resolve within {RESOLVE_SECONDS:g} s; "
                                         "give an address such as 127.0.0.1 instead")
    if not found:
        raise argparse.ArgumentTypeError(f"the host name {name!r} does not resolve ({error[0] if error else 'no address'}); "
                                         "give an address such as 127.0.0.1 (this machine only) or 0.0.0.0 (every interface)")
    return found


def host_address(text: str) -> str:
    """An argparse type: an address or name this machine can listen on."""
    host = text.strip()
    literal = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    hint = "use 127.0.0.1 (this machine only) or 0.0.0.0 (every interface)"
    if not literal:
        raise argparse.ArgumentTypeError(f"the host is empty; {hint}")
    if re.fullmatch(r"[0-9.]+", literal) or ":" in literal:
        try:
            addresses = [str(ipaddress.ip_address(literal))]
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an IP address; {hint}") from None
    elif _HOSTNAME.fullmatch(literal):
        addresses = _resolve(literal)
    else:
        raise argparse.ArgumentTypeError(f"{text!r} is neither an IP address nor a host name; {hint}")
    for address in addresses:
        family = socket.AF_INET6 if ":" in address else socket.AF_INET
        try:
            with socket.socket(family, socket.SOCK_STREAM) as probe:
                probe.bind((address, 0))
            return literal
        except OSError as exc:
            reason = exc.strerror or str(exc)
    raise argparse.ArgumentTypeError(f"cannot listen on {text!r}: this machine has no such address ({reason}); {hint}")


def origin(text: str) -> str:
    """An argparse type: a web page origin (``http://host:port``) or ``*``."""
    from teach_app.server.guards import check_origin_option

    try:
        return check_origin_option(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
