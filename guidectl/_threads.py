"""One BLAS / OpenMP thread per process, unless the environment says otherwise.

guidectl's matrices are tiny (the rig's 3x3 matrix exponentials, the design's state-space
models): a BLAS call costs microseconds, and OpenBLAS's worker threads, which spin after
each call waiting for the next, only take CPU from the loop, the rig and each other -- on
a shared 2-core machine every tiny matrix call became ~200x dearer. This module is
imported first by :mod:`guidectl` (and so by ``firmware_sim`` and ``hil``, which import
it), before :mod:`numpy` loads OpenBLAS, which reads these variables once. A value the
environment already has wins; a program that imports numpy before guidectl keeps
numpy's default.
"""

from __future__ import annotations

import os

BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
"""What Dask sets for its workers too (``distributed.nanny.pre-spawn-environ``)."""

for _var in BLAS_THREAD_VARIABLES:
    os.environ.setdefault(_var, "1")
