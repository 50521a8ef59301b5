"""CI's fast subset of benchmarks/bad_inputs.py: a fixed sample, each refused cleanly."""

from __future__ import annotations

import importlib.util
import random
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]


def _module():
    path = ROOT / "benchmarks" / "bad_inputs.py"
    spec = importlib.util.spec_from_file_location("bad_inputs", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["bad_inputs"] = mod
    spec.loader.exec_module(mod)
    return mod


BAD = _module()
CASES = [c for c in BAD.all_cases() if c.tag != "lead"]
# a fixed sample, fast ones only (no profile cases, which build a design when accepted)
SAMPLE = random.Random(15).sample([c for c in CASES if not c.label.startswith("profile ")], 16)
SAMPLE += [
    c for c in CASES if c.label in ("profile latin-1", 'profile machine.tension = "1e12 lbf"')
]


def test_the_table_is_big_enough() -> None:
    assert len(CASES) >= 150


def test_classify() -> None:
    assert BAD.classify(2, "usage: x\nx: error: argument --a: bad")[0] == "refused cleanly"
    assert BAD.classify(2, "error: bad key")[0] == "refused cleanly"
    assert BAD.classify(0, "")[0] == "silently accepted"
    assert BAD.classify(None, "")[0] == "hang"
    assert BAD.classify(1, "Traceback (most recent call last):\n  x\nValueError")[0] == "traceback"


@pytest.mark.parametrize("case", SAMPLE, ids=[c.label for c in SAMPLE])
def test_bad_input_refused_cleanly(case) -> None:
    case.timeout = min(case.timeout, 60.0)
    out = BAD.run_case(case)
    assert out.kind == "refused cleanly", (out.kind, out.rc, out.last)
