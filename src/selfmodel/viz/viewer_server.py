"""Where the web viewer listens: the host check (the loopback unless asked), the port check
(a busy port is one line, before viser would move to another), and viser's import (an
optional extra)."""

from __future__ import annotations

import socket

from ..errors import SelfModelError

#: The hosts that serve this machine only.
LOOPBACK = ("127.0.0.1", "localhost", "::1")


def check_port_free(host: str, port: int) -> None:
    """Raise a one-line error if ``host:port`` cannot be bound (port 0: any free port)."""
    if port == 0:
        return
    if not (0 < port < 65536):
        raise SelfModelError(f"port must be between 1 and 65535; got {port}")
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    s = socket.socket(family, socket.SOCK_STREAM)
    try:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the server binds (ignores TIME_WAIT)
        s.bind((host, port))
    except OSError as e:
        if e.errno in (98, 48, 10048):  # EADDRINUSE on Linux, macOS, Windows
            raise SelfModelError(f"port {port} on {host} is in use; pick another with --port") from None
        raise SelfModelError(f"cannot listen on {host}:{port}: {e.strerror or e}") from None
    finally:
        s.close()


def check_host(host: str, allow_remote: bool) -> str:
    """``host``, if it is a loopback address or ``allow_remote`` is set; else a one-line error."""
    if host in LOOPBACK:
        return host
    if not allow_remote:
        raise SelfModelError(f"the viewer serves on 127.0.0.1 only unless asked: to listen on {host}, "
                             "pass allow_remote=True (the CLI does so for an explicit --host)")
    return host


def import_viser():
    """The ``viser`` module, or a one-line error naming the extra that installs it."""
    try:
        import viser
    except ImportError:
        raise SelfModelError("the viewer needs viser: pip install 'selfmodel[view]'") from None
    return viser


__all__ = ["LOOPBACK", "check_host", "check_port_free", "import_viser"]
