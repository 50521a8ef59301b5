"""The loop's state machine, in-process against a fake rig port (no subprocess).

Every mode, every fault and its recovery, bumpless transfer, and runtime control --
each test a few thousand cycles, milliseconds of wall time.
"""

from __future__ import annotations

import threading

import pytest
from fakes import FakeRig

from guidectl.design import design_for_profile
from guidectl.loop.engine import GuideLoop, LoopConfig, Mode
from guidectl.port import RigPort
from guidectl.protocol.messages import ActuatorMode, EdgeStatus, NodeState, SliderStatus
from guidectl.rig import load_profile

pytestmark = pytest.mark.timeout(60)

PROFILE = load_profile()
DESIGN = design_for_profile(PROFILE)
DT = 1e-3


def make(config: LoopConfig | None = None, **rig: object) -> tuple[GuideLoop, FakeRig]:
    fake = FakeRig(**rig)  # type: ignore[arg-type]
    loop = GuideLoop(fake, PROFILE, DESIGN.controller("design"), config or LoopConfig())
    return loop, fake


def run(loop: GuideLoop, t0: float, seconds: float) -> float:
    n = round(seconds / DT)
    for k in range(n):
        loop.cycle(t0 + k * DT)
    return t0 + n * DT


def names(loop: GuideLoop) -> list[str]:
    return [e.name for e in loop.events]


def test_the_fake_is_a_rig_port():
    assert isinstance(FakeRig(), RigPort)


def test_auto_rejects_a_disturbance_and_reports_true_error():
    loop, fake = make(disturbance=2e-3)
    run(loop, 0.0, 3.0)
    assert abs(fake.web) < 20e-6  # integral action: no steady-state error
    assert fake.stroke == pytest.approx(-2e-3, abs=50e-6)
    s = loop.summary()
    assert s["true_error_mm"]["samples"] == s["error_mm"]["samples"] > 2900
    assert fake.commands[-1].enable and fake.commands[-1].mode == ActuatorMode.POSITION


def test_off_disables_the_drive_and_follows_the_slider():
    loop, fake = make(LoopConfig(mode=Mode.OFF), disturbance=1e-3)
    run(loop, 0.0, 0.5)
    assert all(not c.enable and c.mode == ActuatorMode.OFF for c in fake.commands)
    assert fake.stroke == 0.0


def test_manual_jogs_at_the_set_speed_then_auto_takes_over_without_a_bump():
    loop, fake = make(LoopConfig(mode=Mode.MANUAL, jog_speed=2e-3))
    t = run(loop, 0.0, 1.0)
    assert loop.policy.command == pytest.approx(2e-3, rel=0.01)
    before = loop.policy.command
    loop.set_mode(Mode.AUTO)
    loop.cycle(t)
    # the first automatic command continues from the manual one plus one integral step
    # (Ki_h (e + e1)); a transfer that is not bumpless would add the proportional kick
    # Kp * e (0.5 mm here) on top
    g = loop.controller.gains()
    e = loop.config.guide_point - fake.web
    change = abs(fake.commands[-1].stroke - before)
    assert change <= 1.1 * 2 * g["Ki_h"] * abs(e)
    assert change < 0.25 * g["Kp"] * abs(e)
    run(loop, t + DT, 3.0)
    assert abs(fake.web) < 20e-6
    assert "mode" in names(loop)


def test_servo_centre_slews_to_mid_stroke_at_the_rate_limit():
    loop, fake = make(LoopConfig(mode=Mode.MANUAL, jog_speed=10e-3))
    t = run(loop, 0.0, 1.0)
    assert loop.policy.command == pytest.approx(10e-3, rel=0.01)
    loop.set_mode(Mode.SERVO_CENTRE)
    cmds = []
    for k in range(300):
        loop.cycle(t + k * DT)
        cmds.append(loop.policy.command)
    steps = [a - b for a, b in zip(cmds, cmds[1:], strict=False)]
    assert max(steps) <= PROFILE.servo_max_rate * DT * (1 + 1e-9)
    assert cmds[-1] == 0.0


def test_a_silent_head_is_web_lost_holds_and_recovers_bumplessly():
    loop, fake = make(disturbance=1e-3)
    t = run(loop, 0.0, 2.0)
    fake.head_silent = True
    t = run(loop, t, 0.5)
    assert "web_lost" in names(loop)
    held = {round(c.stroke, 12) for c in fake.commands[-400:]}
    assert len(held) == 1  # hold: the command does not move while the web is lost
    fake.head_silent = False
    fake.disturbance = 1.5e-3
    t = run(loop, t, 2.0)
    assert names(loop).count("web_recovered") == 1
    assert abs(fake.web) < 30e-6


def test_web_lost_with_stale_action_centre_goes_to_mid_stroke():
    loop, fake = make(LoopConfig(stale_action="centre"), disturbance=2e-3)
    t = run(loop, 0.0, 2.0)
    fake.head_status = EdgeStatus.NO_WEB
    run(loop, t, 1.0)
    assert "web_lost" in names(loop)
    assert fake.commands[-1].stroke == 0.0


def test_a_frozen_reading_while_the_guide_moves_is_sensor_stuck():
    loop, fake = make(LoopConfig(mode=Mode.MANUAL, jog_speed=2e-3))
    fake.head_frozen = 0.5e-3
    run(loop, 0.0, 1.0)
    assert "sensor_stuck" in names(loop)
    fake.head_frozen = None
    run(loop, 1.0, 0.2)
    assert "sensor_unstuck" in names(loop)


def test_a_saturated_head_slews_at_the_reduced_rate():
    cfg = LoopConfig(mode=Mode.MANUAL, jog_speed=1.0)  # asks far beyond the servo's rate
    loop, fake = make(cfg, head_status=EdgeStatus.SATURATED)
    run(loop, 0.0, 0.1)
    assert "sensor_saturated" in names(loop)
    step = fake.commands[-1].stroke - fake.commands[-2].stroke
    assert step == pytest.approx(cfg.saturated_rate_fraction * PROFILE.servo_max_rate * DT)


def test_a_stalled_slider_is_an_actuator_fault_then_retried():
    cfg = LoopConfig(mode=Mode.MANUAL, jog_speed=10e-3, actuator_retry=0.5)
    loop, fake = make(cfg, slider_stalled=True)
    t = run(loop, 0.0, 0.6)
    assert "actuator_fault" in names(loop)
    assert not fake.commands[-1].enable
    fake.slider_stalled = False
    run(loop, t, 0.6)
    assert "actuator_retry" in names(loop)
    assert fake.commands[-1].enable


def test_an_end_stop_is_not_a_fault_and_the_command_stays_at_the_slider():
    loop, fake = make(LoopConfig(mode=Mode.MANUAL, jog_speed=5e-3))
    t = run(loop, 0.0, 0.2)
    fake.slider_stalled = True
    fake.slider_status = SliderStatus.RIGHT_LIMIT
    run(loop, t, 1.0)
    assert "actuator_limit" in names(loop) and "actuator_fault" not in names(loop)
    assert fake.commands[-1].stroke <= fake.stroke + 1e-4 + 1e-12


def test_a_dead_link_stops_commanding_and_recovers_on_fresh_data():
    loop, fake = make(LoopConfig(link_timeout=0.05, reconnect_after=0.0), disturbance=1e-3)
    t = run(loop, 0.0, 1.0)
    fake.link_dead = True
    n_before = len(fake.commands)
    t = run(loop, t, 0.3)
    assert "link_lost" in names(loop)
    lost_at = next(e.t for e in loop.events if e.name == "link_lost")
    written_after = [w for w in fake.writes_at[n_before:] if w > lost_at]
    assert written_after == []  # nothing is commanded while the link is lost
    assert fake.reconnects > 0
    fake.link_dead = False
    run(loop, t, 1.0)
    assert "link_recovered" in names(loop)
    assert abs(fake.web) < 50e-6


def test_a_rig_in_fault_is_asked_again_with_an_enable_edge():
    loop, fake = make(LoopConfig(rig_retry=0.1), disturbance=1e-3)
    t = run(loop, 0.0, 1.0)
    fake.rig_state = NodeState.FAULT
    i0 = len(fake.commands)
    t = run(loop, t, 0.45)
    assert "rig_fault" in names(loop)
    enables = [c.enable for c in fake.commands[i0:]]
    edges = sum(1 for a, b in zip(enables, enables[1:], strict=False) if not a and b)
    assert not enables[1] and edges >= 1  # off first, then re-asked with a 0 -> 1 edge
    fake.rig_state = NodeState.RUNNING
    run(loop, t, 1.0)
    assert "rig_recovered" in names(loop)
    assert fake.commands[-1].enable and abs(fake.web) < 50e-6


def test_runtime_settings_from_another_thread_apply_at_the_next_cycle():
    loop, fake = make()
    loop._loop_thread = threading.get_ident()  # as inside run(): this thread runs the loop
    other = threading.Thread(
        target=lambda: (loop.set_guide_point(1e-3), loop.set_mode("manual"))
    )
    other.start()
    other.join()
    assert loop.config.guide_point == 0.0 and loop.mode == Mode.AUTO  # queued, not applied
    loop.cycle(0.0)
    assert loop.config.guide_point == 1e-3 and loop.mode == Mode.MANUAL


def test_bad_runtime_values_are_refused_by_name():
    loop, _ = make()
    with pytest.raises(ValueError, match="guide point"):
        loop.set_guide_point(float("nan"))
    with pytest.raises(ValueError, match="dead band"):
        loop.set_deadband(-1e-3)
    with pytest.raises(ValueError):
        loop.set_mode("turbo")


def test_run_until_stop_and_shutdown_switches_the_drive_off():
    loop, fake = make()

    def stop_after_200(lp: GuideLoop, t: float) -> None:
        if t >= 0.2:
            lp.stop()

    from guidectl.loop.clock import LockstepClock

    class _Stepper:
        link = None
        steps = 0
        sim_time = 0.0

        def step(self, advance_us: int, on_message: object = None) -> int:
            self.steps += 1
            return self.steps * advance_us

    loop.clock = LockstepClock(_Stepper())  # type: ignore[arg-type]
    loop.run(None, on_cycle=stop_after_200)
    assert 0.2 <= loop.summary()["duration_s"] < 0.21
    stop = fake.commands[-1]  # the last command written switches the drive off
    assert fake.closed and not stop.enable and stop.mode == ActuatorMode.OFF


@pytest.mark.parametrize("tension", [133.0, 300.0, 400.0, 444.8, 500.0])
def test_a_high_tension_keeps_the_limits_inside_the_travel(tension: float) -> None:
    """Up to the DBC's 500 N (and a profile's ``100 lbf``): at high tension the slack-edge
    angle lies past the mechanism's reach, and the limits are the travel itself, never a
    stroke converted back a hair past it (which raised and ended the run)."""
    loop, fake = make(tension=tension, disturbance=1e-3)
    run(loop, 0.0, 0.5)
    lim = loop.policy.limits
    travel = PROFILE.guide_max_stroke
    assert -travel <= lim.lo < 0.0 < lim.hi <= travel
    assert all(lim.lo <= c.stroke <= lim.hi for c in fake.commands)
    assert fake.commands[-1].enable and fake.commands[-1].mode == ActuatorMode.POSITION


@pytest.mark.parametrize("tension", [5e-324, 1e-300, 1e-6])
def test_a_vanishing_tension_narrows_the_limits_without_raising(tension: float) -> None:
    loop, fake = make(tension=tension)
    run(loop, 0.0, 0.2)
    lim = loop.policy.limits
    assert -1e-6 <= lim.lo <= 0.0 <= lim.hi <= 1e-6  # a slack web: next to no angle
    assert all(lim.lo <= c.stroke <= lim.hi for c in fake.commands)


def test_implausible_feedback_holds_the_guide_with_a_named_fault_and_recovers() -> None:
    """The port refuses a head beyond its band (or frames of two sources) and counts them;
    the loop says ``feedback_implausible``, holds the command, and guides again 0.2 s after
    the last refused frame (``feedback_plausible``). A single genuine step (5 refused jumps,
    then believed) is no fault."""

    class Spoofed(FakeRig):
        refused = 0
        what = ""

        def read(self):  # type: ignore[no-untyped-def]
            inputs = super().read()
            inputs.implausible, inputs.implausible_what = self.refused, self.what
            return inputs

    loop, fake = make(disturbance=1e-3)
    fake.__class__ = Spoofed
    t = run(loop, 0.0, 1.0)
    fake.refused, fake.what = 5, "EdgeSensor3:jump"  # one genuine step
    t = run(loop, t, 0.5)
    assert "feedback_implausible" not in names(loop)
    held_from = len(fake.commands)
    for _ in range(300):  # a wild head: a range refusal every cycle for 0.3 s
        fake.refused += 1
        fake.what = "EdgeSensor3:range"
        fake.disturbance = -fake.disturbance  # the web moves; a held guide does not follow
        loop.cycle(t)
        t += DT
    assert "feedback_implausible" in names(loop)
    held = [c.stroke for c in fake.commands[held_from + 1 :]]
    assert max(held) - min(held) < 1e-9 and all(c.enable for c in fake.commands[held_from:])
    t = run(loop, t, 0.19)
    assert "feedback_plausible" not in names(loop)
    run(loop, t, 0.5)
    assert names(loop).count("feedback_plausible") == 1
    assert fake.commands[-1].stroke != held[-1]  # guiding again
