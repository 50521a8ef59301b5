"""firmware_sim: the virtual rig -- a simulated 1968 web-guiding test machine that speaks
the guidectl rig protocol from another process. Its physics comes from guidectl.physics."""

import guidectl  # noqa: F401  (first: one BLAS thread per process, see guidectl._threads)
