"""The kinds the hil domain branches on, as enums (never bare strings).

* :class:`Experiment` -- what a sweep measures (:mod:`hil.plans`);
* :class:`Lock` -- who keeps ``omega T1`` locked to the web speed during a point.

Both are :class:`~enum.StrEnum`: they compare equal to, and serialise as, the strings
the result files and the command line have always used (``"fixed-roller"``,
``"host"``), so stored sweeps read back unchanged.
"""

from __future__ import annotations

from enum import StrEnum

from guidectl.errors import ConfigError

__all__ = ["Experiment", "Lock"]


class Experiment(StrEnum):
    """A stepped-sine experiment (thesis §4.7 and the closed loop)."""

    FIXED_ROLLER = "fixed-roller"
    """``Y_L/Y_0`` at a fixed roller (Fig. 4.7.4)."""
    STEERING_GUIDE = "steering-guide"
    """``Y_L/Z`` of the steering guide (Figs. 4.7.7 / 4.7.8)."""
    CLOSED_LOOP = "closed-loop"
    """Loop gain, sensitivity and complementary sensitivity of the running guide loop."""

    @classmethod
    def parse(cls, value: str) -> Experiment:
        """``value`` as an experiment.

        Raises
        ------
        ConfigError
            Naming the known experiments.
        """
        try:
            return cls(value)
        except ValueError:
            raise ConfigError(
                f"experiment must be one of {', '.join(cls)} (got {value!r})"
            ) from None

    @property
    def is_web(self) -> bool:
        """Whether it measures the open web (it has a web theory and a fit)."""
        return self is not Experiment.CLOSED_LOOP


class Lock(StrEnum):
    """Who keeps a point's ``omega T1`` locked to the measured web speed."""

    HOST = "host"
    """The host converts ``omega T1`` to a fixed exciter frequency (0.001 Hz steps)."""
    RIG = "rig"
    """The rig's exciter locks ``omega T1`` itself (``ExciterCommand.omega_t1``)."""

    @classmethod
    def parse(cls, value: str) -> Lock:
        """``value`` as a lock kind.

        Raises
        ------
        ConfigError
            Naming the known kinds.
        """
        try:
            return cls(value)
        except ValueError:
            raise ConfigError(f"lock must be 'host' or 'rig' (got {value!r})") from None
