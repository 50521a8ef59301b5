"""Input files are read safely: ``--rig /dev/zero`` is refused instead of filling the memory,
a FIFO instead of hanging, a file past the size cap or nested past the depth cap with one
line, for every format a user names (profile, scenario, campaign spec, CANopen settings,
a stored sweep)."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import pytest

from guidectl.canopen.config import load_canopen_config
from guidectl.errors import ConfigError, ExperimentError, GuidectlError
from guidectl.inputs import MAX_INPUT_BYTES, check_depth, parse_json, read_input_text
from guidectl.rig import load_profile
from hil.campaign import load_spec
from hil.scenario import load_scenario
from hil.sweep_results import ResultWriter

pytestmark = pytest.mark.timeout(60)  # a FIFO that were opened blocking would hang here


def _fifo(d: Path, name: str) -> Path:
    p = d / name
    os.mkfifo(p)
    return p


def _huge(d: Path, name: str) -> Path:
    p = d / name
    with p.open("wb") as f:
        f.truncate(MAX_INPUT_BYTES + 1)  # sparse: no disk used
    return p


def _sweep_dir(d: Path, make: Callable[[Path, str], Path]) -> Path:
    out = d / "sweep"
    out.mkdir()
    make(out, "sweep.json")
    return out


LOADERS: dict[str, Callable[[Path], object]] = {
    "profile": lambda p: load_profile(str(p)),
    "scenario": load_scenario,
    "campaign spec": load_spec,
    "CANopen settings": load_canopen_config,
}


@pytest.mark.parametrize("what", list(LOADERS))
@pytest.mark.parametrize("make", [_fifo, _huge], ids=["fifo", "over-the-cap"])
def test_every_format_refuses_a_fifo_and_a_huge_file(
    tmp_path: Path, what: str, make: Callable[[Path, str], Path]
) -> None:
    p = make(tmp_path, "input.toml")
    with pytest.raises(GuidectlError, match="regular file|bytes") as err:
        LOADERS[what](p)
    assert str(p) in str(err.value) and isinstance(err.value, ConfigError)


def test_a_device_node_is_refused_without_reading_it() -> None:
    with pytest.raises(ConfigError, match="device node"):
        load_profile("/dev/zero")
    with pytest.raises(ConfigError, match="device node"):
        read_input_text("/dev/urandom", "scenario")


@pytest.mark.parametrize("make", [_fifo, _huge], ids=["fifo", "over-the-cap"])
def test_a_stored_sweep_is_read_safely(tmp_path: Path, make: Callable[[Path, str], Path]) -> None:
    out = _sweep_dir(tmp_path, make)
    with pytest.raises((ExperimentError, ConfigError)):
        ResultWriter.load(out)


def test_deep_nesting_is_one_clear_error(tmp_path: Path) -> None:
    deep = "x = " + "[" * 10_000 + "]" * 10_000 + "\n"
    p = tmp_path / "deep.toml"
    p.write_text("[machine]\n" + deep)
    with pytest.raises(ConfigError, match="nested"):
        load_profile(str(p))
    p.write_text("[meta]\nname = 'x'\n" + deep)
    with pytest.raises(ConfigError, match="nested"):
        load_scenario(p)
    with pytest.raises(ConfigError, match="nested"):
        parse_json("[" * 100_000 + "]" * 100_000, "body")
    with pytest.raises(ConfigError, match="nested deeper than 32"):
        check_depth(parse_json("[" * 40 + "]" * 40, "body"), "body")
    check_depth(parse_json("[" * 30 + "]" * 30, "body"), "body")  # shallow enough


def test_an_integer_of_401_digits_is_no_traceback() -> None:
    assert parse_json("1" * 401, "body") == int("1" * 401)
    with pytest.raises(ConfigError, match="body"):
        parse_json("1" * 5000, "body")  # past Python's int-string limit
