"""The guide loop closed around firmware-sim in another process (lockstep, every link)."""

from __future__ import annotations

from pathlib import Path

import can
import pytest
from loop_bench import DESIGN, Bench, open_bench

from guidectl.loop.engine import GuideLoop, LoopConfig, Mode
from guidectl.loop.recorder import read_cycle_log
from guidectl.protocol import get_codec
from guidectl.protocol.messages import FaultCode, SimControl

pytestmark = [pytest.mark.integration, pytest.mark.timeout(180)]


def at(schedule: dict[float, object]):
    """on_cycle callback running each action once when loop time passes its key."""
    pending = sorted(schedule.items())

    def on_cycle(loop: GuideLoop, t: float) -> None:
        while pending and t >= pending[0][0]:
            _, action = pending.pop(0)
            action(loop)  # type: ignore[operator]

    return on_cycle


def inject(fault: FaultCode, channel: int = 0, duration_ms: int = 0):
    counter = iter(range(1, 256))

    def action(loop: GuideLoop) -> None:
        loop.link.send("SimControl", SimControl.inject(fault, next(counter), channel, duration_ms))

    return action


def names(loop: GuideLoop) -> list[str]:
    return [e.name for e in loop.events]


def first(loop: GuideLoop, name: str) -> float:
    return next(e.t for e in loop.events if e.name == name)


def test_guide_point_step_settles_within_the_designed_time(
    quiet_bench: Bench, tmp_path: Path
) -> None:
    loop = quiet_bench.loop(logdir=tmp_path)

    def step(lp: GuideLoop) -> None:
        lp.config.guide_point = 1e-3

    loop.run(2.5, on_cycle=at({1.0: step}))
    header, cols, rows = read_cycle_log(tmp_path / "cycles.csv")
    t = [float(r[cols.index("t_s")]) for r in rows]
    e = [float(r[cols.index("error_m")]) for r in rows]
    settle = DESIGN.design.step.settling_time
    late = [abs(ei) for ti, ei in zip(t, e, strict=True) if ti >= 1.0 + settle + 0.05]
    assert max(late) < 0.02e-3, f"not settled {settle:.3f} s after the step"
    assert loop.events == [] or set(names(loop)) <= {"mode"}
    assert header["test"] is True


def test_splice_bump_is_rejected(tmp_path: Path) -> None:
    """Only the splice bump (0.2 mm once per belt revolution): the loop returns the web to
    the guide point after each bump and the error never exceeds the bump."""
    text = (Path(__file__).parents[2] / "guidectl/rig/profiles/shelton1968.toml").read_text()
    for key in ("upstream_step", "sine_amplitude", "camber_drift"):
        text = text.replace(f'{key} = "', f'{key} = "0 mm" # ', 1)
    rig_file = tmp_path / "splice.toml"
    rig_file.write_text(text)
    gen = open_bench("socketcand", "--no-noise", "--rig", str(rig_file))
    bench = next(gen)
    try:
        # the feedback loop alone (with the design's feed-forward from head 1 the splice
        # is cancelled before it reaches the guiding head: < 2 µm, see the controller table)
        loop = bench.loop(logdir=tmp_path, feedforward=False)
        loop.run(3.0)  # belt revolution 40 ft / 1500 ft/min = 1.6 s: splices at 0 and 1.6 s
        _, cols, rows = read_cycle_log(tmp_path / "cycles.csv")
        e = [abs(float(r[cols.index("error_m")])) for r in rows]
        assert max(e) < 0.2e-3
        assert max(e) > 5e-6  # the bumps were there
        assert max(e[-300:]) < 2e-6  # and rejected
    finally:
        gen.close()


def test_sensor_silence_holds_then_recovers(quiet_bench: Bench) -> None:
    loop = quiet_bench.loop()
    loop.run(1.5, on_cycle=at({0.5: inject(FaultCode.SENSOR_SILENCE, 3, 300)}))
    ev = names(loop)
    assert "web_lost" in ev and "web_recovered" in ev
    lost = first(loop, "web_lost")
    assert 0.5 < lost <= 0.5 + loop.config.sensor_timeout + 0.005  # safe state in time
    assert first(loop, "web_recovered") > 0.8


def test_slider_stall_stops_the_actuator_and_retries(quiet_bench: Bench) -> None:
    loop = quiet_bench.loop(LoopConfig(actuator_retry=0.5))

    def move(lp: GuideLoop) -> None:
        lp.config.guide_point = 2e-3

    loop.run(2.5, on_cycle=at({0.3: inject(FaultCode.SLIDER_STALL, 0, 600), 0.4: move}))
    ev = names(loop)
    assert "actuator_fault" in ev and "actuator_retry" in ev
    fault_t = first(loop, "actuator_fault")
    assert fault_t < 0.4 + loop.config.actuator_fault_time + 0.1
    assert abs(loop.status["error_mm"]) < 0.05  # guiding again after the retry


@pytest.mark.parametrize("which", ["design", "zn-pid"])
def test_at_an_end_stop_the_command_stays_with_the_slider(
    quiet_bench: Bench, tmp_path: Path, which: str
) -> None:
    """The slider's travel cut to a fifth (an end stop at 7.6 mm) while the error asks for
    more: the command must not run on to the angle limit, and the still web is no
    stuck sensor."""
    loop = quiet_bench.loop(which=which, logdir=tmp_path)

    def far(lp: GuideLoop) -> None:
        lp.config.guide_point = 15e-3

    loop.run(2.0, on_cycle=at({0.2: inject(FaultCode.ACTUATOR_SATURATION), 0.3: far}))
    _, cols, rows = read_cycle_log(tmp_path / "cycles.csv")
    u = [abs(float(r[cols.index("command_m")])) for r in rows]
    x = [abs(float(r[cols.index("stroke_m")])) for r in rows]
    assert "actuator_limit" in names(loop)
    assert "sensor_stuck" not in names(loop)
    t_stop = first(loop, "actuator_limit")
    late = [k for k, r in enumerate(rows) if float(r[cols.index("t_s")]) > t_stop + 0.05]
    gap = max(u[k] - x[k] for k in late)
    assert gap < 0.5e-3, f"command ran {gap * 1e3:.2f} mm past the stopped slider"


def test_link_drop_and_rig_restart_recover(quiet_bench: Bench) -> None:
    loop = quiet_bench.loop()
    loop.run(
        3.0,
        on_cycle=at({0.5: inject(FaultCode.LINK_DROP, 0, 300), 1.8: inject(FaultCode.RIG_RESTART)}),
    )
    ev = names(loop)
    assert ev.count("link_lost") >= 2, ev
    assert ev.count("link_recovered") >= 2, ev
    assert loop.status["flags"] == ""


def test_sensor_stuck_is_detected(noisy_bench: Bench) -> None:
    loop = noisy_bench.loop()

    def move(lp: GuideLoop) -> None:
        lp.config.guide_point = 1e-3

    loop.run(2.0, on_cycle=at({0.5: inject(FaultCode.SENSOR_STUCK, 3, 800), 0.6: move}))
    ev = names(loop)
    assert "sensor_stuck" in ev and "sensor_unstuck" in ev


def test_manual_and_servo_centre_modes(quiet_bench: Bench) -> None:
    loop = quiet_bench.loop(LoopConfig(mode=Mode.MANUAL, jog_speed=2e-3))

    def centre(lp: GuideLoop) -> None:
        lp.set_mode(Mode.SERVO_CENTRE)

    def auto(lp: GuideLoop) -> None:
        lp.set_mode(Mode.AUTO)

    loop.run(2.0, on_cycle=at({0.5: centre, 1.2: auto}))
    assert names(loop).count("mode") == 2
    assert abs(loop.status["error_mm"]) < 0.01


def test_manual_to_automatic_is_bumpless_with_an_error_standing(
    quiet_bench: Bench, tmp_path: Path
) -> None:
    """A 1 mm error stands while in manual; going to automatic must not kick the slider
    (the first automatic steps are the integral's, ~Ki Ts e = 45 um, not a Kp jump)."""
    loop = quiet_bench.loop(
        LoopConfig(mode=Mode.MANUAL, jog_speed=0.0, guide_point=1e-3), logdir=tmp_path
    )

    def auto(lp: GuideLoop) -> None:
        lp.set_mode(Mode.AUTO)

    loop.run(1.0, on_cycle=at({0.5: auto}))
    _, cols, rows = read_cycle_log(tmp_path / "cycles.csv")
    t = [float(r[cols.index("t_s")]) for r in rows]
    u = [float(r[cols.index("command_m")]) for r in rows]
    i = next(k for k, tk in enumerate(t) if tk >= 0.5)
    steps = [abs(b - a) for a, b in zip(u[i - 1 : i + 10], u[i : i + 11], strict=True)]
    assert max(steps) < 0.06e-3, steps  # a kick would ride the rate limit, 0.1016 mm a cycle


def test_can_log_replays_with_python_can(quiet_bench: Bench, tmp_path: Path) -> None:
    loop = quiet_bench.loop(logdir=tmp_path)
    loop.run(0.3)
    frames = list(can.LogReader(str(tmp_path / "can.asc")))
    assert len(frames) > 300
    ids = {m.arbitration_id for m in frames}
    codec = get_codec()
    wanted = {codec.frame_id(n) for n in ("ActuatorCommand", "EdgeSensor3", "SliderFeedback")}
    assert wanted <= ids  # our commands and the rig's frames
    assert all(m.is_extended_id for m in frames if m.arbitration_id in wanted)
