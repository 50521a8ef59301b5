"""One BLAS thread per process: importing guidectl before numpy leaves no OpenBLAS worker
threads (they spin after every tiny matrix call and take CPU from the loop and the rig)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from guidectl._threads import BLAS_THREAD_VARIABLES

pytestmark = pytest.mark.integration

COUNT = "import os; print(len(os.listdir('/proc/self/task')), os.environ['OPENBLAS_NUM_THREADS'])"


def _run(code: str, **env: str) -> list[str]:
    clean = {k: v for k, v in os.environ.items() if k not in BLAS_THREAD_VARIABLES}
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
        env={**clean, **env},
    )
    return out.stdout.split()


@pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="needs Linux /proc")
def test_guidectl_first_means_no_blas_worker_threads() -> None:
    for first in ("guidectl", "firmware_sim", "hil"):
        threads, setting = _run(f"import {first}, numpy, numpy.linalg; {COUNT}")
        assert (threads, setting) == ("1", "1"), first


def test_the_environments_own_setting_wins() -> None:
    _, setting = _run(f"import guidectl, numpy; {COUNT}", OPENBLAS_NUM_THREADS="2")
    assert setting == "2"
