"""The console's address rules and listening socket (no web framework imported: the
loop's process uses these)."""

from __future__ import annotations

import ipaddress
import secrets
import socket

from guidectl.errors import ConfigError

__all__ = ["check_bind", "listen", "new_token"]


def new_token() -> str:
    """A fresh session token (URL-safe, 128 bits)."""
    return secrets.token_urlsafe(16)


def check_bind(host: str, allow_remote: bool) -> None:
    """Refuse a non-loopback address unless ``allow_remote``."""
    if allow_remote:
        return
    if host == "localhost":
        return
    try:
        loopback = ipaddress.ip_address(host).is_loopback
    except ValueError:
        raise ConfigError(
            f"--bind {host!r}: give an IP address (loopback unless --allow-remote)"
        ) from None
    if not loopback:
        raise ConfigError(
            f"--bind {host}: not a loopback address; add --allow-remote to serve the "
            "console to other machines"
        )


def listen(host: str, port: int) -> socket.socket:
    """A TCP socket listening on ``host``:``port`` (0: a free port).

    Raises
    ------
    ConfigError
        When the address cannot be bound (in use, not this machine's).
    """
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise ConfigError(f"cannot listen on {host}:{port}: {exc.strerror}") from exc
    sock.listen(64)
    return sock
