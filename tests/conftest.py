"""Suite-wide test configuration.

Hypothesis profiles: ``dev`` (the default) draws fresh random examples every run, which is
how the property and fuzz tests keep finding new cases on developers' machines; ``ci``
(``HYPOTHESIS_PROFILE=ci``, set by ``.ci/run``) derandomizes them, so a landing run is
reproducible and never red by luck of the draw. The long randomized search is
``benchmarks/fuzz_campaign.py``.
"""

from __future__ import annotations

import os

from hypothesis import settings

settings.register_profile("dev", print_blob=True)
settings.register_profile("ci", derandomize=True, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "dev"))
