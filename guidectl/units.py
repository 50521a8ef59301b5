"""Unit conversions for the edges of the program (rig profiles, CLIs, thesis data).

Code inside guidectl works in SI units. The thesis works in inches, pounds force
and seconds; these constants convert at the boundary only.
"""

from __future__ import annotations

INCH = 0.0254
"""One inch in metres."""
FOOT = 12 * INCH
"""One foot in metres."""
FT_PER_MIN = FOOT / 60.0
"""One foot per minute in metres per second."""
LBF = 4.4482216152605
"""One pound force in newtons."""
PSI = LBF / INCH**2
"""One pound per square inch in pascals."""
G_STANDARD = 9.80665
"""Standard gravity, m/s^2 (the thesis uses g = 386 in/s^2)."""
LB_PER_IN3_WEIGHT = 0.45359237 / INCH**3
"""Mass density (kg/m^3) of a material whose weight density is 1 lb/in^3."""
DEG = 3.141592653589793 / 180.0
"""One degree in radians."""
