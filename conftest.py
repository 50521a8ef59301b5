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

from hypothesis import settings

settings.register_profile("guidectl-ci", derandomize=True, database=None, print_blob=True)
