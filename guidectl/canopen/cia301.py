"""CiA 301's predefined connection set and restricted CAN-IDs (11-bit COB-IDs).

The table the project's ID plan is checked against
(``tests/canopen/test_id_plan.py``; docs/protocol.md, "ID plan").
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["PREDEFINED_CONNECTION_SET", "RESTRICTED_IDS", "CobRange", "cia301_owner"]


@dataclass(frozen=True)
class CobRange:
    """An inclusive range of 11-bit COB-IDs and the CANopen service that uses it."""

    service: str
    first: int
    last: int

    def __contains__(self, cob_id: object) -> bool:
        return isinstance(cob_id, int) and self.first <= cob_id <= self.last


PREDEFINED_CONNECTION_SET: tuple[CobRange, ...] = (
    CobRange("NMT", 0x000, 0x000),
    CobRange("SYNC", 0x080, 0x080),
    CobRange("EMCY", 0x081, 0x0FF),
    CobRange("TIME", 0x100, 0x100),
    CobRange("TPDO1", 0x181, 0x1FF),
    CobRange("RPDO1", 0x201, 0x27F),
    CobRange("TPDO2", 0x281, 0x2FF),
    CobRange("RPDO2", 0x301, 0x37F),
    CobRange("TPDO3", 0x381, 0x3FF),
    CobRange("RPDO3", 0x401, 0x47F),
    CobRange("TPDO4", 0x481, 0x4FF),
    CobRange("RPDO4", 0x501, 0x57F),
    CobRange("SDO server to client", 0x581, 0x5FF),
    CobRange("SDO client to server", 0x601, 0x67F),
    CobRange("NMT error control (heartbeat, boot-up)", 0x701, 0x77F),
    CobRange("LSS slave to master", 0x7E4, 0x7E4),
    CobRange("LSS master to slave", 0x7E5, 0x7E5),
)
"""Where CiA 301 nodes 1-127 send or listen by default (CiA 301 v4.2, 7.3.5)."""

RESTRICTED_IDS: tuple[CobRange, ...] = (
    CobRange("restricted", 0x000, 0x000),
    CobRange("restricted", 0x001, 0x07F),
    CobRange("restricted", 0x101, 0x180),
    CobRange("restricted", 0x581, 0x5FF),
    CobRange("restricted", 0x601, 0x67F),
    CobRange("restricted", 0x6E0, 0x6FF),
    CobRange("restricted", 0x701, 0x77F),
    CobRange("restricted", 0x780, 0x7FF),
)
"""CAN-IDs CiA 301 forbids for configurable objects (PDOs, SYNC, EMCY, ...)."""


def cia301_owner(cob_id: int) -> str | None:
    """The CiA 301 service of an 11-bit ``cob_id`` in the predefined connection set, or
    ``None`` if no node 1-127 uses it by default."""
    for entry in PREDEFINED_CONNECTION_SET:
        if cob_id in entry:
            return entry.service
    return None
