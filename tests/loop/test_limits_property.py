"""The limits are invariants: over random sequences of frames, modes and faults -- spoofed
slider feedback, heads far outside their band, any tension the DBC can carry, a rig in fault,
a dead link -- no command leaves the loop past its present limits, every command is finite,
and the loop never raises (issue: safe under hostile and unlucky input)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import pytest
from fakes import FakeRig
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from guidectl.design import design_for_profile
from guidectl.loop.engine import GuideLoop, LoopConfig, Mode
from guidectl.port import HeadInput, RigInputs, SliderInput
from guidectl.protocol.messages import EdgeStatus, NodeState, SliderStatus
from guidectl.rig import load_profile

pytestmark = pytest.mark.timeout(300)

PROFILE = load_profile()
DESIGN = design_for_profile(PROFILE)
DT = 1e-3
TRAVEL = PROFILE.guide_max_stroke


@dataclass
class HostileRig(FakeRig):
    """The fake rig with a second node on its bus: what it reports may be spoofed."""

    spoof_stroke: float | None = None
    spoof_head: float | None = None
    spoof_head_index: int = 0

    def read(self) -> RigInputs:
        inputs = super().read()
        if self.spoof_stroke is not None and inputs.slider is not None:
            s = inputs.slider
            inputs.slider = SliderInput(self.spoof_stroke, s.status, True, 0)
        if self.spoof_head is not None:
            h = inputs.heads[self.spoof_head_index]
            inputs.heads[self.spoof_head_index] = HeadInput(
                self.spoof_head, EdgeStatus.VALID, True, 0, h.t_rx
            )
        return inputs


phase = st.fixed_dictionaries(
    {
        "cycles": st.integers(1, 400),
        "mode": st.sampled_from(list(Mode)),
        "tension": st.floats(0.0, 500.0),  # the DBC's WebState range
        "speed": st.floats(0.0, 10.0),
        "spoof_stroke": st.none() | st.floats(-0.06, 0.06),
        "spoof_head": st.none() | st.floats(-0.1, 0.1),
        "spoof_head_index": st.integers(0, 3),
        "head_status": st.sampled_from(list(EdgeStatus)),
        "head_silent": st.booleans(),
        "rig_state": st.sampled_from(list(NodeState)),
        "slider_status": st.sampled_from(list(SliderStatus)),
        "slider_stalled": st.booleans(),
        "link_dead": st.booleans(),
        "disturbance": st.floats(-0.03, 0.03),
    }
)


@settings(
    max_examples=60,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
@given(st.lists(phase, min_size=1, max_size=8))
def test_no_command_ever_leaves_the_limits(phases: list[dict[str, object]]) -> None:
    rig = HostileRig()
    loop = GuideLoop(rig, PROFILE, DESIGN.controller("design"), LoopConfig())
    t = 0.0
    for p in phases:
        cycles = int(p.pop("cycles"))  # type: ignore[call-overload]
        mode = p.pop("mode")
        for k, v in p.items():
            setattr(rig, k, v)
        loop.set_mode(mode)  # type: ignore[arg-type]
        for _ in range(cycles):
            loop.cycle(t)
            t += DT
            cmd = rig.commands[-1]
            lim = loop.policy.limits
            assert math.isfinite(cmd.stroke), cmd
            assert -TRAVEL <= lim.lo <= 0.0 <= lim.hi <= TRAVEL
            assert lim.lo <= cmd.stroke <= lim.hi, (cmd, lim.lo, lim.hi, p)
