"""The small, lazy registry of link kinds (after python-can's ``interfaces/__init__.py``
and ``interface.py``): configuration alone picks the kind, and a kind's module (and so
python-can's or pyserial's transport code) is imported only when it is opened.

>>> link = open_link("virtual", channel="bench")                      # doctest: +SKIP
>>> link = open_link("can", interface="socketcand", host="127.0.0.1",
...                  port=29536, channel="vcan0")                        # doctest: +SKIP
>>> link = open_link("can", interface="slcan", channel="/dev/ttyACM0",
...                  bitrate=1_000_000, sleep_after_open=0)              # doctest: +SKIP
>>> link = open_link("serial", url="/dev/ttyUSB0", baudrate=2_000_000)  # doctest: +SKIP
>>> link = open_link_from_config({"kind": "serial", "url": "loop://"})  # doctest: +SKIP
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from typing import Any

from guidectl.errors import ConfigError
from guidectl.link.base import RigLink

LINK_KINDS: dict[str, tuple[str, str]] = {
    "can": ("guidectl.link.can_link", "CanLink"),
    "virtual": ("guidectl.link.can_link", "VirtualLink"),
    "serial": ("guidectl.link.serial_link", "SerialLink"),
}
"""Kind name → (module, class). ``can``: any python-can interface; ``virtual``:
python-can's in-process virtual bus; ``serial``: COBS framing over pyserial."""


def link_class(kind: str) -> type[RigLink]:
    """The :class:`RigLink` subclass for ``kind`` (imports its module on first use)."""
    if not isinstance(kind, str):
        raise ConfigError(f"link kind must be a string, got {kind!r}")
    try:
        module_name, class_name = LINK_KINDS[kind]
    except KeyError:
        known = ", ".join(sorted(LINK_KINDS))
        raise ConfigError(f"unknown link kind {kind!r} (known: {known})") from None
    cls = getattr(importlib.import_module(module_name), class_name)
    assert issubclass(cls, RigLink)
    return cls


def open_link(kind: str, **config: Any) -> RigLink:
    """Open a link of ``kind``; ``config`` goes to that kind's constructor."""
    return link_class(kind)(**config)


def open_link_from_config(config: Mapping[str, Any]) -> RigLink:
    """Open a link from a mapping with a ``kind`` key (e.g. a TOML table)."""
    if not isinstance(config, Mapping):
        raise ConfigError(f"link config must be a mapping, got {type(config).__name__}")
    options = dict(config)
    try:
        kind = options.pop("kind")
    except KeyError:
        raise ConfigError(
            "link config needs a 'kind' (one of: " + ", ".join(sorted(LINK_KINDS)) + ")"
        ) from None
    return open_link(kind, **options)
