"""What the operator reads: an actuator fault says why; the run's summary line tells the
faults from the recoveries."""

from __future__ import annotations

from guidectl.cli.run import _events_text
from guidectl.loop.monitors import ActuatorMonitor
from guidectl.protocol.messages import SliderStatus


def _monitor(events: list[tuple[str, str]]) -> ActuatorMonitor:
    return ActuatorMonitor(
        servo_tau=0.01,
        max_rate=0.1,
        fault_error=1e-3,
        fault_time=0.05,
        retry=1.0,
        emit=lambda name, detail: events.append((name, detail)),
    )


def test_a_slider_that_does_not_follow_says_by_how_much() -> None:
    events: list[tuple[str, str]] = []
    m = _monitor(events)
    for k in range(100):
        m.expect(5e-3, True, 0.0, 1e-3)  # commanded to 5 mm, the slider stays at 0
        m.update(k * 1e-3, 0.0, SliderStatus.OK, off=False)
    (name, detail), *_ = [e for e in events if e[0] == "actuator_fault"]
    assert "expected" in detail and "off by more than 1 mm for 0.05 s" in detail


def test_a_drive_reporting_fault_says_so_even_where_it_follows() -> None:
    events: list[tuple[str, str]] = []
    m = _monitor(events)
    for k in range(100):
        m.update(k * 1e-3, 0.0, SliderStatus.FAULT, off=False)
    faults = [d for n, d in events if n == "actuator_fault"]
    assert faults and faults[0].startswith("the drive reports fault (slider at 0.000 mm")


def test_the_summary_counts_faults_not_recoveries() -> None:
    events = [
        {"name": "web_lost"},
        {"name": "web_recovered"},
        {"name": "actuator_fault"},
        {"name": "actuator_retry"},
        {"name": "web_lost"},
        {"name": "web_recovered"},
    ]
    assert _events_text(events) == "events 6 (faults 3: actuator_fault x1, web_lost x2)"
    assert _events_text([{"name": "web_recovered"}]) == "events 1 (no faults)"
