"""The runner against the virtual rig: samples, held commands, faults, shutdown always."""

from __future__ import annotations

from collections.abc import Generator, Mapping
from typing import Any

import numpy as np
import pytest

from guidectl.errors import ExperimentError
from guidectl.protocol.messages import (
    ActuatorCommand,
    ActuatorMode,
    ExciterCommand,
    ExciterTarget,
    FaultCode,
)
from guidectl.rig import load_profile
from hil import steps as m
from hil.runner import MISSING, Block, Runner

PROFILE = "shelton1968"


class Recorder:
    """A subscriber that keeps what it is given."""

    def __init__(self) -> None:
        self.header: Mapping[str, Any] | None = None
        self.points: list[Mapping[str, Any]] = []
        self.status: str | None = None

    def start(self, header: Mapping[str, Any]) -> None:
        self.header = header

    def point(self, record: Mapping[str, Any]) -> None:
        self.points.append(record)

    def stop(self, status: str) -> None:
        self.status = status


@pytest.fixture(scope="module")
def rig(rig_factory: Any) -> Any:
    return rig_factory(PROFILE)


def _runner(rig: Any, **kw: Any) -> Runner:
    return Runner(rig.link, load_profile(PROFILE), clock="lockstep", **kw)


def _tap(rig: Any) -> list[tuple[str, dict[str, Any]]]:
    sent: list[tuple[str, dict[str, Any]]] = []
    codec = rig.link.codec

    def tap(arb: int, data: bytes, _ts: float, is_rx: bool) -> None:
        if not is_rx:
            sent.append(codec.decode(arb, data))

    rig.link.add_frame_tap(tap)
    return sent


def _last(sent: list[tuple[str, dict[str, Any]]], name: str) -> dict[str, Any]:
    return [s for n, s in sent if n == name][-1]


def test_samples_are_every_rig_cycle_in_rig_time(rig: Any) -> None:
    def plan() -> Generator[m.Msg, Any, tuple[Block, Block]]:
        a = yield m.acquire(0.25)
        yield m.wait(0.1234)
        b = yield m.acquire(0.05)
        return a, b

    a, b = _runner(rig).run(plan())
    assert len(a) == 250 and len(b) == 50 and a.lost == b.lost == 0
    assert np.allclose(np.diff(a.t), 1e-3, atol=1e-12)
    assert b.t[0] - a.t[-1] == pytest.approx(0.124, abs=1e-9)  # 123 ms waited, then 1 ms
    assert np.all(a.valid("y0", "yL", "y2a", "y2b", "stroke"))
    assert np.allclose(a.speed, 7.62, atol=1e-3)


def test_held_commands_keep_the_rig_watchdog_happy(rig: Any) -> None:
    """The steering-guide exciter rides on the held position command: without it being
    re-sent before every advance, the rig's 100 ms watchdog would disable the servo and
    the stroke would wander."""
    f = 2.0

    def plan() -> Generator[m.Msg, Any, Block]:
        yield m.hold(
            "ActuatorCommand", ActuatorCommand(0.0, enable=True, mode=ActuatorMode.POSITION)
        )
        yield m.hold(
            "ExciterCommand",
            ExciterCommand(1e-3, frequency_hz=f, enable=True, target=ExciterTarget.STEERING_GUIDE),
        )
        yield m.wait(1.0)
        return (yield m.acquire(1.0))

    blk = _runner(rig).run(plan())
    d = blk["stroke"]
    assert abs(float(np.mean(d))) < 2e-5
    amp = 0.5 * float(np.ptp(d))
    servo = 1 / abs(1 + 1j * f / 15.0)  # the 15 Hz servo between set point and stroke
    assert amp == pytest.approx(1e-3 * servo, rel=0.01)


def test_shutdown_runs_after_an_exception(rig: Any) -> None:
    sent = _tap(rig)
    rec = Recorder()

    def plan() -> Generator[m.Msg, Any, None]:
        yield m.open_run({"experiment": "test"})
        yield m.hold(
            "ActuatorCommand", ActuatorCommand(0.0, enable=True, mode=ActuatorMode.POSITION)
        )
        yield m.hold("ExciterCommand", ExciterCommand(2e-3, frequency_hz=3.0, enable=True))
        yield m.wait(0.2)
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        _runner(rig, subscribers=[rec]).run(plan())
    assert rec.status is not None and rec.status.startswith("aborted: RuntimeError")
    assert _last(sent, "ExciterCommand")["Enable"] == 0
    act = _last(sent, "ActuatorCommand")
    assert act["Enable"] == 0 and act["Mode"] == "off"

    # ... and the rig really stopped oscillating the web
    def quiet() -> Generator[m.Msg, Any, Block]:
        yield m.wait(0.2)
        return (yield m.acquire(0.5))

    blk = _runner(rig).run(quiet())
    assert float(np.ptp(blk["y0"])) < 5e-6


def test_ctrl_c_is_an_interrupted_run(rig: Any) -> None:
    sent = _tap(rig)
    rec = Recorder()

    def plan() -> Generator[m.Msg, Any, None]:
        yield m.open_run({})
        yield m.hold("ExciterCommand", ExciterCommand(1e-3, frequency_hz=1.0, enable=True))
        yield m.wait(0.05)
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        _runner(rig, subscribers=[rec]).run(plan())
    assert rec.status == "interrupted"
    assert _last(sent, "ExciterCommand")["Enable"] == 0


def test_handler_errors_are_thrown_into_the_plan(rig: Any) -> None:
    def plan() -> Generator[m.Msg, Any, str]:
        try:
            yield m.read("NoSuchMessage")
        except ExperimentError as exc:
            web = yield m.read("WebState")
            return f"handled {exc}; speed {web.speed_m_s:.2f}"
        return "not raised"

    out = _runner(rig).run(plan())
    assert out.startswith("handled unknown rig message") and out.endswith("speed 7.62")

    def bad() -> Generator[Any, Any, None]:
        yield "not a message"

    with pytest.raises(ExperimentError, match="Msg objects"):
        _runner(rig).run(bad())
    with pytest.raises(ValueError, match="dance"):  # refused where the plan builds it
        m.Msg("dance")


def test_every_plan_command_has_a_handler(rig: Any) -> None:
    assert set(_runner(rig)._handlers) == set(m.Command)


def test_faults_and_missing_channels(rig: Any) -> None:
    def plan() -> Generator[m.Msg, Any, Block]:
        yield m.inject_fault(FaultCode.SENSOR_SILENCE, channel=2, duration_ms=40)
        blk = yield m.acquire(0.1)
        yield m.clear_faults()
        return blk

    blk = _runner(rig).run(plan())
    silent = blk.status["yL"] == MISSING
    assert 38 <= int(silent.sum()) <= 41
    assert np.all(np.isnan(blk["yL"][silent])) and not np.any(np.isnan(blk["y0"]))
    assert not np.any(blk.valid("yL")[:30])
    assert np.all(blk.valid("yL")[50:])


def test_progress_and_log(rig: Any) -> None:
    seen: list[tuple[float, float, str]] = []

    def plan() -> Generator[m.Msg, Any, list[str]]:
        yield m.progress(0, 2, "first", span_s=0.4)
        yield m.wait(0.4)
        yield m.log("half way")
        yield m.progress(1, 2, "second")
        return []

    runner = _runner(rig, progress=lambda d, t, lab: seen.append((d, t, lab)))
    runner.run(plan())
    fracs = [d for d, _, lab in seen if lab == "first"]
    assert fracs[0] == 0 and 0.5 < max(fracs) < 1.0  # interpolated while the rig advanced
    assert seen[-1] == (1, 2, "second") and runner.log == ["half way"]


def test_a_point_relocks_when_the_web_speed_changes(rig: Any) -> None:
    """omega T1 is converted with the measured speed; a speed change during the window
    (here: SimWeb just before it) re-locks the exciter and measures again."""
    from guidectl.protocol.messages import SimWeb
    from hil.plans import Frequency, PointContext, SweepSettings, measure_point
    from hil.sweep_results import SweepPoint

    profile = load_profile(PROFILE)
    ctx = PointContext("fixed-roller", profile, SweepSettings(), 1)
    tension = profile.machine_tension

    def plan() -> Generator[m.Msg, Any, SweepPoint]:
        yield m.hold(
            "ActuatorCommand", ActuatorCommand(0.0, enable=True, mode=ActuatorMode.POSITION)
        )
        yield m.wait(0.05)
        inner = measure_point(ctx, 0, Frequency(wT1=2.0), None)
        result: Any = None
        injected = False
        while True:
            try:
                msg = inner.send(result)
            except StopIteration as stop:
                record = stop.value
                break
            if msg.command == "acquire" and not injected:
                yield m.send("SimWeb", SimWeb(6.0, tension))
                yield m.wait(0.02)
                injected = True
            result = yield msg
        yield m.send("SimWeb", SimWeb(profile.machine_speed, tension))  # as it was
        yield m.wait(0.02)
        return record

    rec = _runner(rig).run(plan())
    assert any("re-locked" in n for n in rec.notes) and rec.attempts == 2
    assert rec.speed_m_s == pytest.approx(6.0, abs=1e-3)
    assert rec.T1_s == pytest.approx(profile.spans_entering / 6.0, rel=1e-3)
    assert rec.wT1 == pytest.approx(2.0, rel=2e-3)
    assert abs(rec.err_db) < 0.05 and abs(rec.err_deg) < 1.0
