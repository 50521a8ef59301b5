"""The lazy registry of link kinds, and the device contracts over a link."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest
from link_rigs import open_pair

from guidectl.errors import ConfigError, ProtocolError
from guidectl.link import (
    LINK_KINDS,
    Actuator,
    EdgeSensor,
    LinkActuator,
    LinkEdgeSensor,
    LinkWebState,
    RigLink,
    Timed,
    WebState,
    link_class,
    open_link,
    open_link_from_config,
)
from guidectl.protocol.messages import ActuatorMode, EdgeReading, EdgeStatus, WebStateReading

pytestmark = pytest.mark.timeout(30)


def test_kinds():
    assert set(LINK_KINDS) == {"can", "serial", "virtual"}
    for kind in LINK_KINDS:
        cls = link_class(kind)
        assert issubclass(cls, RigLink) and cls.kind == kind


@pytest.mark.integration
def test_registry_is_lazy():
    code = (
        "import sys, guidectl.link\n"
        "assert 'guidectl.link.serial_link' not in sys.modules\n"
        "assert 'guidectl.link.can_link' not in sys.modules\n"
        "guidectl.link.link_class('serial')\n"
        "assert 'guidectl.link.serial_link' in sys.modules\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


@pytest.mark.parametrize("kind", ["nope", "", None, 3])
def test_unknown_kind(kind):
    with pytest.raises(ConfigError):
        open_link(kind)


def test_from_config():
    with open_link_from_config({"kind": "serial", "url": "loop://"}) as link:
        assert link.kind == "serial"
    with pytest.raises(ConfigError, match="kind"):
        open_link_from_config({"url": "loop://"})
    with pytest.raises(ConfigError):
        open_link_from_config(["serial"])


def test_context_manager_shuts_down_on_error():
    with pytest.raises(RuntimeError), open_link("serial", url="loop://") as link:
        raise RuntimeError("boom")
    assert link.closed


def test_unknown_message_names_are_protocol_errors():
    with open_link("serial", url="loop://") as link:
        with pytest.raises(ProtocolError):
            link.latest("NoSuchMessage")
        with pytest.raises(ProtocolError):
            link.send("NoSuchMessage", {})
        with pytest.raises(ProtocolError):  # strict: nothing is queued
            link.send("EdgeSensor1", {"Position": 10**6, "Status": "valid", "Counter": 0})
        assert link.stats.tx_messages == 0


@pytest.mark.integration
def test_device_contracts_over_a_link():
    link, rig = open_pair("virtual")
    try:
        heads = [LinkEdgeSensor(link, i) for i in (1, 2, 3)]
        actuator = LinkActuator(link)
        web = LinkWebState(link)
        for obj, proto in [(heads[0], EdgeSensor), (actuator, Actuator), (web, WebState)]:
            assert isinstance(obj, proto)
        assert heads[1].read() is None and actuator.feedback() is None and web.read() is None
        t0 = time.monotonic()
        rig.send("EdgeSensor2", {"Position": 2500, "Status": "saturated", "Counter": 1})
        rig.send("SliderFeedback", {"Stroke": -700, "Status": "right_limit", "Counter": 0})
        rig.send("WebState", {"Speed": 2540, "Tension": 88.0, "Counter": 0})
        link.wait_for("WebState", 2.0, since=t0)
        reading = heads[1].read()
        assert isinstance(reading, Timed)
        assert reading.value == EdgeReading(0.0025, EdgeStatus.SATURATED, 1)
        assert 0 <= reading.age() < 2.0
        assert actuator.feedback().value.stroke_m == pytest.approx(-0.0007)
        assert web.read().value == WebStateReading(pytest.approx(2.54), 88.0, 0)
        for i in range(17):  # the adapter keeps the rolling counter
            assert actuator.command(0.001 * i, 0.0, mode=ActuatorMode.POSITION)
        counters = [rig.recv(2.0)[1]["Counter"] for _ in range(17)]
        assert counters == [*range(16), 0]
        assert actuator.command(0.0, mode="off", enable=False)
        assert rig.recv(2.0)[1] == {
            "StrokeSetpoint": 0,
            "VelocityCommand": 0,
            "Enable": 0,
            "Mode": "off",
            "Counter": 1,
        }
        assert LinkEdgeSensor(link, 4).message == "EdgeSensor4"
        for bad in (0, 5):
            with pytest.raises(ConfigError, match="1-4"):
                LinkEdgeSensor(link, bad)
    finally:
        link.shutdown()
        rig.close()
