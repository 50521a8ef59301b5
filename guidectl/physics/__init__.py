"""Web physics of Shelton (1968): pure functions, SI in, dimensionless out.

Modules
-------
span
    :class:`Span`, a free span in SI units and its dimensionless groups.
static
    Ch. II: elastic curve, curvature factor, side force, moment, critical correction.
ends
    §4.1: end-condition functions f1, f2, g1, g2 (re-derived with shear), f4, f5.
dynamics
    Ch. III / IV: transfer functions of rollers and guides (python-control).
mass
    Ch. V: moment ratios and the steering guide with web inertia.
kinematics
    App. A: the double slider's exact kinematics (stroke to roller angle and shift).
numeric
    An independent numeric model: the beam boundary-value problem solved at every
    time step plus the steering laws, integrated in time.
"""

from guidectl.physics import dynamics, ends, mass, static
from guidectl.physics.span import Span

__all__ = ["Span", "dynamics", "ends", "mass", "static"]
