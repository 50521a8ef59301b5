"""Suite-wide test settings (repo root, not tests/: a conftest there would put tests/ first on
sys.path and shadow the hil package with tests/hil): the Hypothesis profile a landing run uses.

``.ci/run`` selects ``--hypothesis-profile=guidectl-ci``: every property test draws the same
examples on every run (``derandomize=True``), so a landing run is reproducible and never red by
luck of the draw. Developers' runs keep Hypothesis' default random draws, and
``benchmarks/fuzz_campaign.py`` is the long randomized search.

A fixed ``--hypothesis-seed`` is not used: on a CI machine (``CI`` set) Hypothesis loads its
own ``ci`` profile, which derandomizes, and newer Hypothesis versions warn that the seed then has
no effect; with ``filterwarnings = error`` that warning failed every property test.
"""

from __future__ import annotations

import subprocess
from collections.abc import Iterator
from typing import Any

import pytest
from hypothesis import settings

settings.register_profile("guidectl-ci", derandomize=True, database=None, print_blob=True)


# -- the tiers ---------------------------------------------------------------------------
# ``pytest`` runs the fast tier: unit and in-process tests. ``pytest -m integration`` runs
# the cross-process, browser and CANopen tests, ``pytest -m slow`` the long numerical checks
# and sweeps. Named tests (``pytest tests/console/test_browser.py``, a node id) run whatever
# their tier. A test of the fast tier that starts a process belongs to the integration
# tier: it fails here, naming the marker, so the fast tier stays fast and in-process.
_REAL_POPEN_INIT = subprocess.Popen.__init__
TIERS = ("integration", "slow")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Without ``-m`` and without test paths, deselect the integration and slow tiers."""
    if config.option.markexpr or config.args_source == pytest.Config.ArgsSource.ARGS:
        return
    keep, dropped = [], []
    for item in items:
        (dropped if any(item.get_closest_marker(t) for t in TIERS) else keep).append(item)
    if dropped:
        config.hook.pytest_deselected(items=dropped)
        items[:] = keep


def pytest_report_header(config: pytest.Config) -> str | None:
    if config.option.markexpr or config.args_source == pytest.Config.ArgsSource.ARGS:
        return None
    return "tier: fast (pytest -m integration / pytest -m slow run the others)"


@pytest.fixture(autouse=True)
def _fast_tier_starts_no_process(request: pytest.FixtureRequest) -> Iterator[None]:
    if request.node.get_closest_marker("integration") is not None:
        yield
        return
    nodeid = request.node.nodeid

    def refuse(self: subprocess.Popen[Any], args: Any, *a: Any, **kw: Any) -> None:
        raise AssertionError(
            f"{nodeid} starts a process ({args!r}): mark it pytest.mark.integration"
        )

    subprocess.Popen.__init__ = refuse  # type: ignore[assignment,method-assign]
    try:
        yield
    finally:
        subprocess.Popen.__init__ = _REAL_POPEN_INIT  # type: ignore[method-assign]
