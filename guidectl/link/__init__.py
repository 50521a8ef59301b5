"""The rig as the controller sees it: a :class:`RigLink` over CAN (python-can) or a
serial port (pyserial), chosen by configuration through :func:`open_link`.

Kinds (:data:`LINK_KINDS`): ``can`` (any python-can interface: socketcand, slcan,
socketcan, pcan, kvaser, …), ``serial`` (COBS framing over pyserial: devices,
pseudo-terminals, ``socket://``, ``rfc2217://``, ``loop://``) and ``virtual``
(python-can's in-process bus, for tests). The transports are imported lazily.

See docs/protocol.md for the messages and :mod:`guidectl.link.base` for the semantics
of ``recv``, ``latest``, ``wait_for``, ``send`` and ``stats``.
"""

from guidectl.link.base import BUS_REJECT_REASONS, Latest, LinkStats, Received, RigLink
from guidectl.link.contracts import Actuator, EdgeSensor, Timed, WebState
from guidectl.link.devices import LinkActuator, LinkEdgeSensor, LinkWebState
from guidectl.link.registry import LINK_KINDS, link_class, open_link, open_link_from_config

__all__ = [
    "BUS_REJECT_REASONS",
    "LINK_KINDS",
    "Actuator",
    "EdgeSensor",
    "Latest",
    "LinkActuator",
    "LinkEdgeSensor",
    "LinkStats",
    "LinkWebState",
    "Received",
    "RigLink",
    "Timed",
    "WebState",
    "link_class",
    "open_link",
    "open_link_from_config",
]
