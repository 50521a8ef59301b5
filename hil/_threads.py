"""One BLAS / OpenMP thread per process unless the environment says otherwise (see
:mod:`hil`); imported by :mod:`hil` before anything else, so before :mod:`numpy` loads
OpenBLAS, which reads these variables once."""

from __future__ import annotations

import os

BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
"""What Dask sets for its workers too (``distributed.nanny.pre-spawn-environ``)."""

for _var in BLAS_THREAD_VARIABLES:
    os.environ.setdefault(_var, "1")
