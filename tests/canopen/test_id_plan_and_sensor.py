"""The ID plan against the CiA 301 table, and the CANopen edge sensor against a TPDO that
canopen's own PdoMap encodes."""

from __future__ import annotations

import time

import canopen
import pytest
from canopen import objectdictionary as od

from guidectl.canopen import CanopenEdgeSensor, CanopenSensorConfig
from guidectl.canopen.cia301 import PREDEFINED_CONNECTION_SET, RESTRICTED_IDS, cia301_owner
from guidectl.errors import ConfigError, ProtocolError
from guidectl.link import contracts
from guidectl.protocol import get_codec
from guidectl.protocol.codec import ID_BASE, ID_PREFIX
from guidectl.protocol.messages import EdgeStatus

pytestmark = pytest.mark.integration

CODEC = get_codec()

# CiA 301 v4.2 table 43 (predefined connection set), typed in independently of
# guidectl.canopen.cia301: (service, function code << 7 | node ID) for nodes 1-127
CIA301_COB_IDS = (
    [0x000, 0x080, 0x100, 0x7E4, 0x7E5]
    + [fc + n for fc in (0x080, 0x180, 0x200, 0x280, 0x300, 0x380, 0x400, 0x480, 0x500,
                         0x580, 0x600, 0x700) for n in range(1, 128)]
)  # fmt: skip


@pytest.mark.parametrize("name", CODEC.names)
def test_every_dbc_id_is_clear_of_the_cia301_table(name: str) -> None:
    info = CODEC.info(name)
    assert info.is_extended_id  # rule 1: 29 bits, never a CiA 301 (11-bit) COB-ID
    assert info.frame_id > 0x7FF
    assert info.frame_id >> 18 == ID_BASE and info.frame_id & ~0x7FF == ID_PREFIX
    low = info.frame_id & 0x7FF  # rule 2: the low 11 bits are clean too
    assert low not in CIA301_COB_IDS
    assert cia301_owner(low) is None
    assert not any(low in r for r in RESTRICTED_IDS)


def test_the_cia301_table_of_the_package_matches_the_standard() -> None:
    covered = {i for r in PREDEFINED_CONNECTION_SET for i in range(r.first, r.last + 1)}
    assert covered == set(CIA301_COB_IDS)


def test_every_cia301_frame_is_refused_by_the_codec() -> None:
    for cob_id in sorted(set(CIA301_COB_IDS)):
        for length in (0, 4, 8):
            with pytest.raises(ProtocolError) as err:
                CODEC.decode(cob_id, bytes(length), is_extended_id=False)
            assert err.value.reason == "unknown_id"


def test_the_dbc_arbitrates_below_nmt_sync_and_emcy() -> None:
    # an 11-bit frame wins against a 29-bit one whose top 11 bits are >= its ID
    for info in CODEC.messages:
        base = info.frame_id >> 18
        assert base >= 0x0FF  # NMT, SYNC, EMCY 0x081-0x0FF win
        assert base < 0x100  # TIME, PDOs, SDOs, heartbeats lose


# -- the CANopen edge sensor ----------------------------------------------------------------
def _od_var(index: int, name: str, kind: int) -> od.ODVariable:
    var = od.ODVariable(name, index, 0)
    var.data_type = kind
    var.access_type = "rw"
    var.pdo_mappable = True
    return var


def test_canopen_edge_sensor_reads_a_tpdo() -> None:
    channel = "sensor-test"
    head_net = canopen.Network()
    head_net.connect(interface="virtual", channel=channel, ignore_config=True)
    host_net = canopen.Network()
    host_net.connect(interface="virtual", channel=channel, ignore_config=True)
    cfg = CanopenSensorConfig.from_section(
        {"node_id": 6, "resolution": "1 um", "position_offset": "-0.5 mm", "timeout": "200 ms"}
    )
    sensor = CanopenEdgeSensor(host_net, cfg)
    try:
        assert isinstance(sensor, contracts.EdgeSensor)
        assert sensor.read() is None
        pdo = canopen.pdo.PdoMap(None, None, None)  # a bare map: canopen packs the bits
        pdo.cob_id = cfg.cob_id
        # the head's objects: position INTEGER32 (0x6004), status UNSIGNED8 (0x6005)
        var_pos = canopen.pdo.PdoVariable(_od_var(0x6004, "Position", od.INTEGER32))
        var_st = canopen.pdo.PdoVariable(_od_var(0x6005, "Status", od.UNSIGNED8))
        for v, offset in ((var_pos, 0), (var_st, 32)):
            v.pdo_parent, v.offset = pdo, offset
            pdo.map.append(v)
        pdo.length = 40
        pdo.data = bytearray(5)
        for position, status, expected in (
            (1234, 0x00, EdgeStatus.VALID),
            (-2000, 0x02, EdgeStatus.SATURATED),
            (0, 0x01, EdgeStatus.NO_WEB),
            (7, 0x83, EdgeStatus.FAULT),
        ):
            var_pos.raw = position
            var_st.raw = status
            head_net.send_message(cfg.cob_id, bytes(pdo.data))
            deadline = time.monotonic() + 2.0
            while sensor.frames < 1 or sensor.read().value.status != expected:  # type: ignore[union-attr]
                assert time.monotonic() < deadline, (position, status)  # liveness: stops a hang
                time.sleep(0.005)
            reading = sensor.read()
            assert reading is not None
            assert reading.value.position_m == pytest.approx(position * 1e-6 - 0.5e-3)
        head_net.send_message(cfg.cob_id, b"\x01\x02")  # too short for the mapping
        deadline = time.monotonic() + 2.0  # (canopen's notifier thread handles it)
        while not sensor.rejected and time.monotonic() < deadline:
            time.sleep(0.005)
        assert sensor.rejected and "needs 5" in sensor.rejected[-1]
        time.sleep(0.25)
        assert sensor.read() is None  # silent for longer than the timeout
    finally:
        sensor.close()
        head_net.disconnect()
        host_net.disconnect()


def test_sensor_config_errors() -> None:
    for bad, match in (
        ({"node_id": 6, "position_length_bits": 40}, "1-32"),
        ({"node_id": 6, "status_offset_bits": 60}, "64-bit"),
        ({"node_id": 6, "resolution": "5 N"}, "resolution"),
        ({"node_id": 6, "cob_id": 0x900}, "11-bit"),
        ({}, "node_id"),
    ):
        with pytest.raises(ConfigError, match=match):
            CanopenSensorConfig.from_section(bad)
