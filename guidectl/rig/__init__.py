"""Rig profiles (TOML with units) shared by the controller, the virtual rig and hil."""

from guidectl.rig.profile import (
    DEFAULT_PROFILE,
    RigProfile,
    list_profiles,
    load_profile,
    parse_profile,
)

__all__ = ["DEFAULT_PROFILE", "RigProfile", "list_profiles", "load_profile", "parse_profile"]
