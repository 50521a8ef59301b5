"""Shared, session-cached designs for the loop-design tests (designing is the slow part)."""

from __future__ import annotations

import pytest

from guidectl.design import GainSchedule, ScheduleCheck, design_schedules
from guidectl.rig import RigProfile, list_profiles, load_profile

PROFILES = list_profiles()


@pytest.fixture(scope="session")
def profiles() -> dict[str, RigProfile]:
    return {name: load_profile(name) for name in PROFILES}


@pytest.fixture(scope="session")
def schedules(
    profiles: dict[str, RigProfile],
) -> dict[str, tuple[GainSchedule, ScheduleCheck, GainSchedule, ScheduleCheck]]:
    """``name -> (design schedule, its check, ZN schedule, its check)``, default options."""
    return {name: design_schedules(p) for name, p in profiles.items()}
