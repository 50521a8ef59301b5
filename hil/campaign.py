"""Parameter campaigns: many independent closed-loop runs on the in-process rig, on Dask.

A campaign is a TOML spec (examples in ``hil/campaigns/``) expanded into runs: the full
grid of ``[grid]`` values, times ``seeds`` replicates, each replicate drawing the
``[random]`` parameters afresh. Every run is independent and seeded from
``(campaign seed, run index)`` through :class:`numpy.random.SeedSequence`, and the draws
happen when the spec is expanded, so the results do not depend on how many workers run
them, or on which. A run builds the profile with its values, designs the controller
(cached per worker), closes :class:`~guidectl.loop.engine.GuideLoop` (or a bench
scenario through :mod:`hil.bench`) around the in-process lockstep rig
(:mod:`firmware_sim.inproc`) and returns one row of metrics.

See :data:`SPEC_HELP` for the spec format (it is also ``hil campaign --help``).

Results are streamed to ``DIR/results.csv`` (one line per finished run, flushed) and
written sorted to ``DIR/results.parquet`` at the end; ``DIR/summary.json`` and
``DIR/p99.png`` summarise. Killed and restarted with the same spec and ``--out``, a
campaign keeps the finished runs (a run that failed is finished too: its row holds the
error) and runs only the rest. A spec that changed is refused (another ``--out``).

Scaling past one machine: start ``dask scheduler`` somewhere, ``dask worker
tcp://HOST:8786`` on each machine (with this package installed), and give
``--scheduler tcp://HOST:8786``. A run reads nothing but its task (the profile and
scenario texts travel with it) and returns its row; only the client writes files.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import hashlib
import itertools
import json
import logging
import math
import os
import sys
import time
import tomllib
import traceback
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from guidectl.atomicio import atomic_write_text
from guidectl.errors import ConfigError, ExperimentError
from guidectl.inputs import parse_toml, read_input_text
from guidectl.jsonsafe import json_safe
from guidectl.plots import save_figure
from guidectl.rig.profile import _SCHEMA, RigProfile, load_profile, parse_profile
from guidectl.units import parse_quantity

__all__ = [
    "SPEC_HELP",
    "CampaignResult",
    "CampaignSpec",
    "RunTask",
    "execute",
    "expand",
    "load_spec",
    "run_campaign",
]

log = logging.getLogger(__name__)

SPEC_HELP = """\
campaign spec (TOML; quantities carry units as in rig profiles: "1500 ft/min", "30 lbf"):

  [campaign]
  name = "speed-kl"          # optional; default: the file name
  scenario = "run"           # "run" (guide for `duration`), or a bench scenario: a name
                             #   of hil/scenarios (upstream-step, sensor-silence, ...) or a
                             #   .toml path; a scenario brings its own duration and events
  duration = "10 s"          # for scenario = "run"
  seed = 1                   # campaign seed: run i is seeded from (seed, i)
  seeds = 10                 # replicates per grid point (new draws and rig seed each)
  metrics_from = "0.5 s"     # error statistics from this loop time on (default 0 s)
  rig = "shelton1968"        # base profile: a shipped name or a path
  # any parameter below may also be given here, as the campaign's fixed value

  [grid]                     # full factorial: every combination is run `seeds` times
  speed = ["500 ft/min", "1500 ft/min"]
  controller = ["design", "simc-pi", "zn-pid"]

  [random]                   # drawn per run; the rig's truth only (tolerances: the
                             # controller is designed on the nominal values)
  modulus = { normal = "510000 psi", sd = "25000 psi" }
  thickness = { normal = "0.009 in", rel_sd = 0.03 }
  span = { uniform = ["60 in", "66 in"] }
  sensor_noise = { choice = ["10 um", "25 um"] }

parameters:
  modulus, thickness, width     web E, thickness, width (profile web.*)
  span, exiting_span            entering / exiting span length (spans.*)
  speed, tension                machine.speed (<= machine.max_speed), machine.tension
  sensor_noise                  sensors.noise (1 sigma)
  SECTION.KEY                   any numeric rig-profile key, e.g. "servo.corner_frequency",
                                "disturbance.upstream_step" (the disturbance program)
  controller                    "design" (gain-scheduled PI-lead), or a baseline: "simc-pi"
                                (Skogestad's SIMC PI) or "zn-pid" (Ziegler-Nichols PID)
  fidelity                      rig web model: "first", "second", "numeric"
  noise                         sensor noise on the rig (true/false)
  disturbance                   the profile's disturbance program: true, false or a list
                                of parts ("steps", "sine", "splice", "camber")

grid and campaign values set the operating point the controller knows (it is designed
for them); random draws change only the simulated rig. A scenario's own [rig] settings
(noise, disturbance, fidelity) apply unless the campaign gives them.

results (DIR/results.csv, streamed; DIR/results.parquet sorted, at the end): one row per
run: run, seed, every parameter (SI: m, m/s, N, Pa, Hz, s), KL and T1 of the rig and of
the design, the design's margins, true_* (error of the real web edge, noise-free) and
meas_* (the controller's measured error) p99 / max / rms (m) and IAE (m s), faults (loop
fault events) and their names, passed and failed checks (scenarios; runs: no fault),
status ("ok" / "error"), error (the exception), sim_s, wall_s and cpu_s (the run's
simulated, wall and CPU seconds; on a cluster the design is made once, apart, and is
not included).
"""

_ALIASES: dict[str, str] = {
    "modulus": "web.modulus",
    "thickness": "web.thickness",
    "width": "web.width",
    "span": "spans.entering",
    "exiting_span": "spans.exiting",
    "speed": "machine.speed",
    "tension": "machine.tension",
    "sensor_noise": "sensors.noise",
}
_SI_UNITS = {
    "length": "m",
    "speed": "m/s",
    "force": "N",
    "pressure": "Pa",
    "density": "kg/m^3",
    "angle": "rad",
    "frequency": "Hz",
    "time": "s",
}
CONTROLLERS = ("design", "simc-pi", "zn-pid")
FIDELITIES = ("first", "second", "numeric")
DISTURBANCE_PARTS = ("steps", "sine", "splice", "camber")
RUN_KEYS = ("controller", "fidelity", "noise", "disturbance")
MAX_RUNS = 100_000
"""Largest campaign (grid points x seeds): ~11 days of 10 s runs on one core."""

_CAMPAIGN_KEYS = ("name", "scenario", "duration", "seed", "seeds", "metrics_from", "rig")

METRICS = (
    "KL",
    "T1_s",
    "design_KL",
    "design_T1_s",
    "phase_margin_deg",
    "gain_margin_db",
    "true_p99_m",
    "true_max_m",
    "true_rms_m",
    "true_iae_m_s",
    "meas_p99_m",
    "meas_max_m",
    "meas_rms_m",
    "meas_iae_m_s",
    "samples",
    "faults",
    "fault_names",
    "passed",
    "failed_checks",
    "status",
    "error",
    "sim_s",
    "wall_s",
    "cpu_s",
)
"""Result columns after ``run``, ``seed`` and the parameters."""


# -- the spec -------------------------------------------------------------------------------


def _profile_key(key: str, where: str) -> tuple[str, str] | None:
    """``(field, dimension)`` of a rig-profile parameter, or None if not one."""
    dotted = _ALIASES.get(key, key)
    section, _, name = dotted.partition(".")
    dim = _SCHEMA.get(section, {}).get(name, (None, False))[0]
    if dim is None:
        return None
    if dim == "text":
        raise ConfigError(f"{where}: {key!r} is not a numeric rig-profile value")
    return f"{section}_{name}", dim


def _parse_value(key: str, raw: Any, where: str) -> Any:
    """One parameter value in SI (profile keys) or its typed form (run keys)."""
    pk = _profile_key(key, where)
    if pk is not None:
        return parse_quantity(raw, pk[1], where)
    if key == "controller":
        if raw not in CONTROLLERS:
            raise ConfigError(f"{where}: controller must be one of {CONTROLLERS} (got {raw!r})")
        return raw
    if key == "fidelity":
        if raw not in FIDELITIES:
            raise ConfigError(f"{where}: fidelity must be one of {FIDELITIES} (got {raw!r})")
        return raw
    if key == "noise":
        if not isinstance(raw, bool):
            raise ConfigError(f"{where}: noise must be true or false (got {raw!r})")
        return raw
    if key == "disturbance":
        if isinstance(raw, bool):
            return raw
        if isinstance(raw, list) and all(p in DISTURBANCE_PARTS for p in raw):
            return tuple(raw)
        raise ConfigError(
            f"{where}: disturbance must be true, false or a list of {DISTURBANCE_PARTS}"
        )
    known = ", ".join([*_ALIASES, *RUN_KEYS, "SECTION.KEY of a rig profile"])
    raise ConfigError(f"{where}: unknown parameter {key!r}; known: {known}")


def _column(key: str) -> str:
    return key


def _unit(key: str) -> str:
    pk = _profile_key(key, key)
    return "" if pk is None else _SI_UNITS.get(pk[1], "")


@dataclass(frozen=True)
class Draw:
    """One ``[random]`` parameter: ``normal`` (``sd`` or ``rel_sd``), ``uniform`` or ``choice``."""

    key: str
    kind: str
    args: tuple[Any, ...]

    def sample(self, rng: np.random.Generator) -> Any:
        """Draw one value (SI, or the choice)."""
        if self.kind == "normal":
            mean, sd = self.args
            return float(mean + sd * rng.standard_normal())
        if self.kind == "uniform":
            lo, hi = self.args
            return float(lo + (hi - lo) * rng.random())
        return self.args[int(rng.integers(len(self.args)))]


def _parse_draw(key: str, raw: Any, where: str) -> Draw:
    if not isinstance(raw, dict) or len(set(raw) & {"normal", "uniform", "choice"}) != 1:
        raise ConfigError(
            f"{where}: expected one of {{normal = ..., sd|rel_sd = ...}}, "
            f"{{uniform = [low, high]}} or {{choice = [...]}} (got {raw!r})"
        )
    if "normal" in raw:
        extra = set(raw) - {"normal", "sd", "rel_sd"}
        if extra or len(set(raw) & {"sd", "rel_sd"}) != 1:
            raise ConfigError(f"{where}: normal needs exactly one of sd or rel_sd")
        mean = _parse_value(key, raw["normal"], f"{where}.normal")
        if not isinstance(mean, float):
            raise ConfigError(f"{where}: normal applies to quantities only")
        if "sd" in raw:
            sd = _parse_value(key, raw["sd"], f"{where}.sd")
        else:
            rel = raw["rel_sd"]
            if isinstance(rel, bool) or not isinstance(rel, int | float):
                raise ConfigError(f"{where}.rel_sd must be a number (got {rel!r})")
            sd = abs(mean) * float(rel)
        if not (math.isfinite(sd) and sd >= 0):
            raise ConfigError(f"{where}: the standard deviation must be >= 0")
        return Draw(key, "normal", (mean, sd))
    if "uniform" in raw:
        pair = raw["uniform"]
        if set(raw) != {"uniform"} or not isinstance(pair, list) or len(pair) != 2:
            raise ConfigError(f"{where}: uniform = [low, high]")
        lo, hi = (_parse_value(key, v, f"{where}.uniform") for v in pair)
        if not (isinstance(lo, float) and lo <= hi):
            raise ConfigError(f"{where}: uniform needs quantities with low <= high")
        return Draw(key, "uniform", (lo, hi))
    values = raw["choice"]
    if set(raw) != {"choice"} or not isinstance(values, list) or not values:
        raise ConfigError(f"{where}: choice = [a non-empty list]")
    return Draw(key, "choice", tuple(_parse_value(key, v, f"{where}.choice") for v in values))


@dataclass(frozen=True)
class CampaignSpec:
    """A parsed campaign spec (see :data:`SPEC_HELP`)."""

    name: str
    scenario: str
    """``"run"`` or the TOML text of a bench scenario (with :attr:`scenario_name`)."""
    scenario_name: str
    duration: float
    seed: int
    seeds: int
    metrics_from: float
    rig_text: str
    """The base profile's TOML text (travels with each task)."""
    rig_name: str
    fixed: Mapping[str, Any]
    grid: Mapping[str, tuple[Any, ...]]
    random: Mapping[str, Draw]
    digest: str
    """SHA-256 of the spec (and of the profile and scenario it names)."""
    source: str = ""

    @property
    def parameters(self) -> tuple[str, ...]:
        """Parameter columns, in order: fixed, grid, random."""
        seen: dict[str, None] = {}
        for k in (*self.fixed, *self.grid, *self.random):
            seen.setdefault(k)
        return tuple(seen)

    @property
    def runs(self) -> int:
        return math.prod(len(v) for v in self.grid.values()) * self.seeds

    def units(self) -> dict[str, str]:
        """SI unit of each quantity column."""
        out = {k: _unit(k) for k in self.parameters if _unit(k)}
        out.update(
            {
                "T1_s": "s",
                "design_T1_s": "s",
                "sim_s": "s",
                "wall_s": "s",
                "phase_margin_deg": "deg",
                "gain_margin_db": "dB",
            }
        )
        out.update({m: "m" for m in METRICS if m.endswith("_m")})
        out.update({m: "m s" for m in METRICS if m.endswith("_m_s")})
        return out


def _profile_text(rig: str) -> tuple[str, str]:
    """The TOML text and the name of a profile (shipped name or path)."""
    from importlib import resources

    path = Path(rig)
    if path.suffix == ".toml" or path.exists():
        try:
            return read_input_text(path, "profile"), str(path)
        except OSError as exc:
            raise ConfigError(f"rig profile {rig!r}: cannot read ({exc.strerror})") from exc
    load_profile(rig)  # a clear error for an unknown name
    res = resources.files("guidectl.rig") / "profiles" / f"{rig}.toml"
    return res.read_text(encoding="utf-8"), f"guidectl:{rig}"


def _scenario_text(name: str, base: Path) -> tuple[str, str]:
    from hil.bench import load_scenario, shipped_scenarios

    path = Path(name)
    if not (path.suffix == ".toml" or path.exists()):
        shipped = {p.stem: p for p in shipped_scenarios()}
        if name not in shipped:
            raise ConfigError(
                f"campaign.scenario: unknown scenario {name!r}; "
                f"'run' or one of {', '.join(sorted(shipped))} or a .toml path"
            )
        path = shipped[name]
    elif not path.is_absolute():
        path = base / path
    sc = load_scenario(path)  # errors name the file and key
    return read_input_text(path, "scenario"), sc.name


def _read_toml(p: Path) -> tuple[str, dict[str, Any]]:
    try:
        text = read_input_text(p, "campaign spec")
        return text, parse_toml(text, str(p))
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read ({exc.strerror})") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from exc


def _campaign_section(camp: dict[str, Any], where: str, base_dir: Path) -> dict[str, Any]:
    """The ``[campaign]`` settings (scenario text, duration, seeds, ...) and its fixed values."""
    fixed = {
        key: _parse_value(key, camp[key], f"{where}.campaign.{key}")
        for key in camp
        if key not in _CAMPAIGN_KEYS
    }
    scenario = camp.get("scenario", "run")
    if not isinstance(scenario, str) or not scenario:
        raise ConfigError(f"{where}.campaign.scenario must be 'run' or a scenario name/path")
    if scenario == "run":
        if "duration" not in camp:
            raise ConfigError(f"{where}.campaign: scenario 'run' needs a duration")
        sc_text, sc_name = "run", "run"
    else:
        sc_text, sc_name = _scenario_text(scenario, base_dir)
    times = {
        key: parse_quantity(camp[key], "time", f"{where}.campaign.{key}") if key in camp else 0.0
        for key in ("duration", "metrics_from")
    }
    if scenario == "run" and not 0 < times["duration"] <= 3600:
        raise ConfigError(f"{where}.campaign.duration must lie in (0, 3600] s")
    if scenario == "run" and not 0 <= times["metrics_from"] < times["duration"]:
        raise ConfigError(
            f"{where}.campaign.metrics_from must lie in [0, duration) = [0, "
            f"{times['duration']:g}) s (got {times['metrics_from']:g} s): no sample to score"
        )
    seed, seeds = camp.get("seed", 0), camp.get("seeds", 1)
    for key, v, lo in (("seed", seed, 0), ("seeds", seeds, 1)):
        if isinstance(v, bool) or not isinstance(v, int) or v < lo:
            raise ConfigError(f"{where}.campaign.{key} must be an int >= {lo} (got {v!r})")
    rig_text, rig_name = _profile_text(str(camp.get("rig", "shelton1968")))
    return {
        "fixed": fixed,
        "scenario": sc_text,
        "scenario_name": sc_name,
        **times,
        "seed": seed,
        "seeds": seeds,
        "rig_text": rig_text,
        "rig_name": rig_name,
    }


def _check_speeds(
    where: str, base: RigProfile, fixed: Mapping[str, Any], grid: Mapping[str, tuple[Any, ...]]
) -> None:
    limit = max(
        [base.machine_max_speed, fixed.get("machine.max_speed", 0.0)]
        + list(grid.get("machine.max_speed", ()))
    )
    speeds = [fixed["speed"]] if "speed" in fixed else []
    for v in [*speeds, *grid.get("speed", ())]:
        if v > limit * (1 + 1e-9):
            raise ConfigError(
                f"{where}: speed {v:.4g} m/s exceeds machine.max_speed ({limit:.4g} m/s); "
                "give a larger machine.max_speed too"
            )


def load_spec(path: str | Path) -> CampaignSpec:
    """Parse a campaign spec; errors name the file and the key.

    Raises
    ------
    ConfigError
        Bad TOML, unknown sections, keys, parameters or units, bad draws.
    """
    p = Path(path)
    text, data = _read_toml(p)
    where = p.name
    for section in data:
        if section not in ("campaign", "grid", "random"):
            raise ConfigError(
                f"{where}: unknown section [{section}]; expected campaign, grid, random"
            )
    c = _campaign_section(dict(data.get("campaign", {})), where, p.parent)
    raw_grid = data.get("grid", {})
    if not isinstance(raw_grid, dict):
        raise ConfigError(f"{where}: [grid] must be a table of lists")
    # counted before anything is expanded or parsed: a campaign of 10^9 runs is refused
    # here, not enumerated in memory
    runs = c["seeds"]
    for key, values in raw_grid.items():
        if not isinstance(values, list) or not values:
            raise ConfigError(f"{where}.grid.{key} must be a non-empty list")
        runs *= len(values)
    if runs > MAX_RUNS:
        raise ConfigError(
            f"{where}: {runs} runs (grid points x seeds); at most {MAX_RUNS} in one campaign"
        )
    grid: dict[str, tuple[Any, ...]] = {}
    for key, values in raw_grid.items():
        w = f"{where}.grid.{key}"
        grid[key] = tuple(_parse_value(key, v, f"{w}[{i}]") for i, v in enumerate(values))
    random = {
        key: _parse_draw(key, raw, f"{where}.random.{key}")
        for key, raw in data.get("random", {}).items()
    }
    both = set(grid) & set(random)
    if both:
        raise ConfigError(f"{where}: {sorted(both)} both in [grid] and [random]")
    _check_speeds(where, parse_profile(c["rig_text"], c["rig_name"]), c["fixed"], grid)
    digest = hashlib.sha256(
        json.dumps([text, c["rig_text"], c["scenario"]], sort_keys=True).encode()
    ).hexdigest()
    return CampaignSpec(
        name=str(data.get("campaign", {}).get("name", p.stem)),
        grid=grid,
        random=random,
        digest=digest,
        source=str(p),
        **c,
    )


# -- runs -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class RunTask:
    """Everything one run needs (picklable; no file is read on the worker)."""

    index: int
    seed: int
    """The rig's seed (sensor noise, frame corruption), from ``(campaign seed, index)``."""
    known: tuple[tuple[str, Any], ...]
    """Fixed and grid values: the operating point the controller is designed for."""
    drawn: tuple[tuple[str, Any], ...]
    """``[random]`` draws: the rig's truth only."""
    scenario: str
    scenario_name: str
    duration: float
    metrics_from: float
    rig_text: str
    rig_name: str

    def parameters(self) -> dict[str, Any]:
        return {**dict(self.known), **dict(self.drawn)}


def expand(spec: CampaignSpec) -> list[RunTask]:
    """The campaign's runs, in index order: grid-major, then replicate.

    Run ``i`` draws its ``[random]`` values and its rig seed from
    ``SeedSequence(spec.seed, spawn_key=(i,))`` -- nothing depends on other runs.
    """
    keys = list(spec.grid)
    tasks = []
    index = 0
    for combo in itertools.product(*(spec.grid[k] for k in keys)):
        for _rep in range(spec.seeds):
            ss = np.random.SeedSequence(spec.seed, spawn_key=(index,))
            rig_seed = int(ss.generate_state(1, dtype=np.uint32)[0])
            rng = np.random.default_rng(ss.spawn(1)[0])
            drawn = tuple((k, d.sample(rng)) for k, d in spec.random.items())
            known = (*spec.fixed.items(), *zip(keys, combo, strict=True))
            tasks.append(
                RunTask(
                    index=index,
                    seed=rig_seed,
                    known=tuple(known),
                    drawn=drawn,
                    scenario=spec.scenario,
                    scenario_name=spec.scenario_name,
                    duration=spec.duration,
                    metrics_from=spec.metrics_from,
                    rig_text=spec.rig_text,
                    rig_name=spec.rig_name,
                )
            )
            index += 1
    return tasks


def _with(profile: RigProfile, values: Iterable[tuple[str, Any]]) -> RigProfile:
    """``profile`` with the rig-profile parameters among ``values`` replaced (checked)."""
    from guidectl.rig.profile import _check_consistency

    changes = {}
    for key, v in values:
        pk = _profile_key(key, key)
        if pk is not None:
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"{key} = {v!r} is not physical")
            changes[pk[0]] = v
    if not changes:
        return profile
    new = dataclasses.replace(profile, **changes)
    _check_consistency(new)
    return new


@functools.lru_cache(maxsize=1)
def _base_profile(text: str, name: str) -> RigProfile:
    return parse_profile(text, name)


@functools.lru_cache(maxsize=16)
def _design(profile: RigProfile) -> Any:
    """The design of ``profile`` (cached per worker process: designing takes seconds)."""
    from guidectl.design import design_for_profile

    return design_for_profile(profile)


def _design_profile(profile: RigProfile, base: RigProfile) -> RigProfile:
    """The design does not depend on machine.speed (the schedule spans every speed; the
    speed only picks where margins are reported): share one design across speeds."""
    return dataclasses.replace(
        profile, machine_speed=min(base.machine_speed, profile.machine_max_speed)
    )


_TRUE_ATTR = {"EdgeSensor1": "y0", "EdgeSensor2": "yL", "EdgeSensor3": "y2", "EdgeSensor4": "y2"}


def _source_messages(source: Any) -> list[str]:
    from guidectl.loop.config import SOURCE_HEADS
    from guidectl.protocol.messages import EDGE_SENSOR_MESSAGES

    return [EDGE_SENSOR_MESSAGES[h - 1] for h in SOURCE_HEADS[source]]


class _Truth:
    """``on_cycle`` hook: the true (noise-free) error at the guiding head, per cycle."""

    def __init__(self, plant: Any, source_messages: Sequence[str], inner: Any = None) -> None:
        self.plant = plant
        self.attrs = [_TRUE_ATTR[m] for m in source_messages]
        self.inner = inner
        self.errors: list[float] = []

    def __call__(self, loop: Any, t: float) -> None:
        if self.inner is not None:
            self.inner(loop, t)
        vals = [getattr(self.plant, a, math.nan) for a in self.attrs]
        self.errors.append(loop.config.guide_point - float(sum(vals) / len(vals)))


class _Rows:
    def __init__(self) -> None:
        self.rows: list[Sequence[Any]] = []

    def append(self, values: Sequence[Any]) -> None:
        self.rows.append(values)

    def close(self) -> None:
        pass


def _stats(prefix: str, e: np.ndarray, dt: float) -> dict[str, float]:
    if e.size == 0:
        return {f"{prefix}_{k}": math.nan for k in ("p99_m", "max_m", "rms_m", "iae_m_s")}
    a = np.abs(e)
    return {
        f"{prefix}_p99_m": float(np.percentile(a, 99)),
        f"{prefix}_max_m": float(a.max()),
        f"{prefix}_rms_m": float(np.sqrt(np.mean(e * e))),
        f"{prefix}_iae_m_s": float(a.sum() * dt),
    }


def _error_metrics(
    t: np.ndarray, y: np.ndarray, error: np.ndarray, true: np.ndarray, dt: float, t0: float
) -> dict[str, Any]:
    n = min(t.size, true.size)
    t, y, error, true = t[:n], y[:n], error[:n], true[:n]
    after = t >= t0 - 1e-12
    meas = after & np.isfinite(y)
    return {
        **_stats("true", true[after & np.isfinite(true)], dt),
        **_stats("meas", error[meas], dt),
        "samples": int(meas.sum()),
    }


def _run_loop(
    task: RunTask, known: RigProfile, truth: RigProfile, controller: Any
) -> dict[str, Any]:
    from firmware_sim.inproc import open_inproc_rig
    from guidectl.loop.engine import LOG_COLUMNS, GuideLoop, LoopConfig

    p = task.parameters()
    cfg = LoopConfig(sensor_timeout=known.sensors_timeout)
    with open_inproc_rig(
        truth,
        seed=task.seed,
        fidelity=p.get("fidelity", "second"),
        noise=p.get("noise", True),
        disturbances=_disturbances(p.get("disturbance", True)),
    ) as rig:
        rows = _Rows()
        sampler = _Truth(rig.plant, _source_messages(cfg.source))
        loop = GuideLoop(rig.link, known, controller, cfg, clock=rig.clock, cycle_log=rows)  # type: ignore[arg-type]
        loop.run(task.duration, on_cycle=sampler)
        col = {n: i for i, n in enumerate(LOG_COLUMNS)}
        arr = np.array([[float(r[col[c]]) for c in ("t_s", "y_m", "error_m")] for r in rows.rows])
        arr = arr.reshape(-1, 3)
        faults = [e.name for e in loop.events if e.name != "mode"]
    out = _error_metrics(
        arr[:, 0],
        arr[:, 1],
        arr[:, 2],
        np.array(sampler.errors),
        1 / cfg.rate_hz,
        task.metrics_from,
    )
    out.update(
        faults=len(faults),
        fault_names=";".join(sorted(set(faults))),
        passed=not faults,
        failed_checks="",
        sim_s=float(arr[-1, 0] + 1 / cfg.rate_hz) if arr.size else 0.0,
    )
    return out


def _disturbances(value: Any) -> bool | list[str]:
    return value if isinstance(value, bool) else list(value)


def _run_scenario(
    task: RunTask, known: RigProfile, truth: RigProfile, controller: Any
) -> dict[str, Any]:
    import tempfile

    from firmware_sim.inproc import open_inproc_rig
    from guidectl.loop.engine import LoopConfig
    from hil.bench import evaluate, load_scenario, scenario_plan
    from hil.runner import Runner

    with tempfile.TemporaryDirectory() as tmp:  # load_scenario reads a file
        path = Path(tmp) / f"{task.scenario_name}.toml"
        path.write_text(task.scenario, encoding="utf-8")
        sc = load_scenario(path)
    p = task.parameters()
    cfg = LoopConfig(sensor_timeout=known.sensors_timeout, **sc.loop)
    with open_inproc_rig(
        truth,
        seed=task.seed,
        fidelity=p.get("fidelity", sc.fidelity),
        noise=p.get("noise", sc.noise),
        disturbances=_disturbances(p.get("disturbance", sc.disturbance)),
    ) as rig:
        truth_of: list[_Truth] = []

        def with_truth(plan: Iterator[Any]) -> Iterator[Any]:
            """Plan preprocessor: sample the truth in the run_loop's on_cycle."""
            result = None
            while True:
                try:
                    msg = plan.send(result)  # type: ignore[attr-defined]
                except StopIteration as stop:
                    return stop.value
                if msg.command == "run_loop":
                    spec = msg.args[0]
                    sampler = _Truth(rig.plant, _source_messages(spec.config.source), spec.on_cycle)
                    truth_of.append(sampler)
                    msg = dataclasses.replace(
                        msg, args=(dataclasses.replace(spec, on_cycle=sampler),)
                    )
                result = yield msg

        runner = Runner(rig.link, known, clock="lockstep", stepper=rig.clock.stepper)
        plan = scenario_plan(
            sc, cfg, controller, speed=truth.machine_speed, tension=truth.machine_tension
        )
        rec = runner.run(with_truth(plan))
        rejected = sum(rig.link.stats.rx_rejected.values())
    checks = evaluate(sc, rec, cfg.rate_hz, rejected)
    true = np.array(truth_of[0].errors if truth_of else [])
    out = _error_metrics(rec.t, rec.y, rec.error, true, 1 / cfg.rate_hz, task.metrics_from)
    faults = [e["name"] for e in rec.events if e["name"] != "mode"]
    out.update(
        faults=len(faults),
        fault_names=";".join(sorted(set(faults))),
        passed=all(c.passed for c in checks),
        failed_checks=";".join(c.check for c in checks if not c.passed),
        sim_s=float(rec.t[-1] + 1 / cfg.rate_hz) if rec.t.size else 0.0,
    )
    return out


def design_key(task: RunTask) -> RigProfile:
    """The profile the run's controller is designed for (runs sharing it share a design)."""
    base = _base_profile(task.rig_text, task.rig_name)
    return _design_profile(_with(base, task.known), base)


def execute(task: RunTask, design: Any = None) -> dict[str, Any]:
    """Run one task; return its result row. Never raises: a failure is the row's error.

    ``design`` is the :class:`~guidectl.design.Design` of :func:`design_key` if the
    caller has it (a Dask future's result); otherwise it is made here (cached).
    """
    t0, c0 = time.perf_counter(), time.process_time()
    row: dict[str, Any] = {"run": task.index, "seed": task.seed, **task.parameters()}
    row.update({m: math.nan for m in METRICS})
    try:
        base = _base_profile(task.rig_text, task.rig_name)
        known = _with(base, task.known)
        truth = _with(known, task.drawn)
        if design is None:
            design = _design(_design_profile(known, base))
        which = dict(task.known).get("controller", "design")
        controller = design.controller(which)
        # the design's baselines are computed when first read: only the one this run uses
        d = getattr(design, {"zn-pid": "zn", "simc-pi": "simc"}.get(which, "design")).to_dict()
        ks, ts = known.entering_span(), truth.entering_span()
        row.update(
            KL=ts.KL,
            T1_s=ts.T1,
            design_KL=ks.KL,
            design_T1_s=ks.T1,
            phase_margin_deg=_num(d.get("phase_margin_deg")),
            gain_margin_db=_num(d.get("gain_margin_db")),
        )
        run = _run_loop if task.scenario == "run" else _run_scenario
        row.update(run(task, known, truth, controller))
        row.update(status="ok", error="")
    except Exception as exc:  # a run that fails is a result, never lost
        log.info("run %d failed: %s", task.index, exc)
        tb = traceback.format_exception(exc)
        row.update(
            status="error",
            error=_one_line(f"{type(exc).__name__}: {exc} | {''.join(tb[-3:])}")[:2000],
            passed=False,
        )
    row["wall_s"] = time.perf_counter() - t0
    row["cpu_s"] = time.process_time() - c0
    return row


def _one_line(text: str) -> str:
    """``text`` on one line (one CSV line per run, whatever the error says)."""
    return " ".join(text.split())


def _num(v: Any) -> float:
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else math.nan


# -- the results file -----------------------------------------------------------------------


def _cell(v: Any) -> str:
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, tuple):
        return ",".join(v)
    return str(v)


class ResultsFile:
    """``results.csv``: header, then one flushed line per finished run (append-only).

    On opening an existing file, a torn last line (the writer was killed mid-line) is
    cut off; :attr:`done` holds the run indices already there.
    """

    def __init__(self, path: Path, columns: Sequence[str]) -> None:
        self.path = path
        self.columns = list(columns)
        self.done: dict[int, dict[str, str]] = {}
        if path.exists():
            self._recover()
        else:
            with path.open("w", newline="") as f:
                csv.writer(f).writerow(self.columns)
        self._f: TextIO = path.open("a", newline="")
        self._w = csv.writer(self._f)

    def _recover(self) -> None:
        raw = self.path.read_bytes()
        cut = raw.rfind(b"\n") + 1
        if cut < len(raw):
            with self.path.open("r+b") as f:
                f.truncate(cut)
            raw = raw[:cut]
        lines = raw.decode("utf-8").splitlines(keepends=True)
        reader = csv.reader(lines)
        header = next(reader, None)
        if header != self.columns:
            raise ConfigError(
                f"{self.path}: columns differ from this campaign's; use another --out"
            )
        for rec in reader:
            if len(rec) == len(self.columns):
                row = dict(zip(self.columns, rec, strict=True))
                self.done[int(row["run"])] = row

    def write(self, row: Mapping[str, Any]) -> None:
        self._w.writerow([_cell(row.get(c, "")) for c in self.columns])
        self._f.flush()
        self.done[int(row["run"])] = {c: _cell(row.get(c, "")) for c in self.columns}

    def close(self) -> None:
        self._f.close()


# -- running a campaign ---------------------------------------------------------------------


@dataclass
class CampaignResult:
    """What :func:`run_campaign` did."""

    out: Path
    runs: int
    ran: int
    skipped: int
    errors: int
    wall_s: float
    workers: int
    summary: dict[str, Any] = field(default_factory=dict)

    @property
    def results_csv(self) -> Path:
        return self.out / "results.csv"


class Progress:
    """``[ 412/1000]  41.2 %  6.3 runs/s  ETA 1m33s  errors 0`` on a stream."""

    def __init__(self, total: int, done: int, stream: TextIO | None) -> None:
        self.total, self.done0, self.done = total, done, done
        self.errors = 0
        self.stream = stream
        self.t0 = time.monotonic()
        self._last = 0.0
        self._tty = bool(stream is not None and getattr(stream, "isatty", lambda: False)())

    def update(self, error: bool) -> None:
        self.done += 1
        self.errors += int(error)
        now = time.monotonic()
        if self.stream is None or (now - self._last < 0.5 and self.done < self.total):
            return
        self._last = now
        rate = (self.done - self.done0) / max(now - self.t0, 1e-9)
        left = (self.total - self.done) / rate if rate > 0 else math.inf
        eta = "--" if not math.isfinite(left) else f"{int(left // 60)}m{int(left % 60):02d}s"
        text = (
            f"[{self.done:>{len(str(self.total))}}/{self.total}] "
            f"{100 * self.done / self.total:5.1f} %  {rate:5.2f} runs/s  ETA {eta}  "
            f"errors {self.errors}"
        )
        self.stream.write(("\r" + text) if self._tty else text + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.stream is not None and self._tty:
            self.stream.write("\n")
            self.stream.flush()


def check_scheduler(address: str) -> str:
    """A Dask scheduler address, ``tcp://HOST:PORT`` (or ``tls://``); else one clear error.

    Raises
    ------
    ConfigError
        If ``address`` is not such a URL.
    """
    from urllib.parse import urlsplit

    try:
        u = urlsplit(address)
        port = u.port
    except ValueError:
        port = None
        u = urlsplit("")
    if u.scheme not in ("tcp", "tls") or not u.hostname or port is None or not 0 < port < 65536:
        raise ConfigError(
            f"--scheduler must be a Dask scheduler's address, tcp://HOST:PORT (got {address!r})"
        )
    return address


def _cluster(scheduler: str | None, workers: int | None) -> tuple[Any, Any, int]:
    from dask.distributed import Client, LocalCluster

    if scheduler:
        check_scheduler(scheduler)
        try:
            client = Client(scheduler, timeout="20s")
        except OSError as exc:  # nothing listens there, or it does not answer in time
            raise ConfigError(f"--scheduler {scheduler}: cannot connect ({exc})") from None
        return client, None, len(client.scheduler_info().get("workers", {}))
    if not log.isEnabledFor(logging.INFO):  # distributed logs its life cycle at INFO
        logging.getLogger("distributed").setLevel(logging.WARNING)
    n = workers if workers else (os.cpu_count() or 1)
    cluster = LocalCluster(
        n_workers=n,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",  # loopback only; the scheduler's HTTP server too, on a free port
        dashboard_address="127.0.0.1:0",  # (None still binds 0.0.0.0:8787, and warns if taken)
        silence_logs=logging.ERROR,
    )
    return Client(cluster), cluster, n


def execute_batch(tasks: Sequence[RunTask], design: Any = None) -> list[dict[str, Any]]:
    """:func:`execute` each task (one Dask task for several runs: less scheduling per run)."""
    return [execute(t, design) for t in tasks]


def batch_size(runs: int, workers: int) -> int:
    """Runs per Dask task: about 20 tasks per worker (the last task of a worker is the
    only one that can leave the other idle), at most 25 runs."""
    return max(1, min(25, runs // (20 * max(workers, 1))))


def _by_design(tasks: Sequence[RunTask]) -> tuple[dict[RigProfile, list[RunTask]], list[RunTask]]:
    """The tasks grouped by their design profile, and those whose profile is bad (the run
    itself records the error)."""
    groups: dict[RigProfile, list[RunTask]] = {}
    bad: list[RunTask] = []
    for t in tasks:
        try:
            key = design_key(t)
        except Exception:
            bad.append(t)
        else:
            groups.setdefault(key, []).append(t)
    return groups, bad


def _start(
    scheduler: str | None, workers: int | None, first: RigProfile | None
) -> tuple[Any, Any, int, Any]:
    """Start (or reach) the cluster and, meanwhile, make the first design here: the
    workers would otherwise wait for it. ``(client, cluster, workers, design or None)``."""
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(1, thread_name_prefix="cluster-start") as pool:
        starting = pool.submit(_cluster, scheduler, workers)
        design = None
        if first is not None:
            try:
                design = _design(first)
            except Exception as exc:  # made again on the cluster: its runs record the error
                log.info("design failed here (%s); its runs will record it", exc)
        client, cluster, n = starting.result()
    return client, cluster, n, design


def _results(
    tasks: Sequence[RunTask], scheduler: str | None, workers: int | None
) -> Iterator[tuple[dict[str, Any], int]]:
    """Rows as they finish (``workers=0``: in this process, no cluster), with the worker count.

    One design per distinct design profile: the first made here while the cluster starts,
    the others on the cluster; runs go in batches
    (:func:`batch_size`) of one design each.
    """
    if workers == 0 and scheduler is None:
        for t in tasks:
            yield execute(t), 1
        return
    from dask.distributed import as_completed

    groups, bad = _by_design(tasks)
    first = next(iter(groups), None)
    client, cluster, n, design = _start(scheduler, workers, first)
    try:
        size = batch_size(len(tasks), n)
        futures = {}
        for key, group in groups.items():
            if key is first and design is not None:
                dfut = client.scatter(design, broadcast=True, hash=False)
            else:
                dfut = client.submit(_design, key, pure=False, priority=1)
            for k in range(0, len(group), size):
                batch = group[k : k + size]
                futures[client.submit(execute_batch, batch, dfut, pure=False)] = batch
        for k in range(0, len(bad), size):
            futures[client.submit(execute_batch, bad[k : k + size], pure=False)] = bad[k : k + size]
        for fut in as_completed(futures):
            batch = futures[fut]
            try:
                rows = fut.result()
            except Exception as exc:  # its design failed, or its worker died
                rows = [_failed_row(task, exc) for task in batch]
            for row in rows:
                yield row, n
            fut.release()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _failed_row(task: RunTask, exc: BaseException) -> dict[str, Any]:
    row: dict[str, Any] = {"run": task.index, "seed": task.seed, **task.parameters()}
    row.update(status="error", error=_one_line(f"{type(exc).__name__}: {exc}"), passed=False)
    return row


def _claim(out_dir: Path, spec: CampaignSpec, columns: Sequence[str], runs: int) -> None:
    """Write ``campaign.json``, or check that ``out_dir`` holds this very campaign."""
    manifest = out_dir / "campaign.json"
    if manifest.exists():
        old = json.loads(manifest.read_text())
        if old.get("digest") != spec.digest:
            raise ConfigError(
                f"{out_dir} holds another campaign ({old.get('name')!r}); use another --out"
            )
        return
    meta = {
        "name": spec.name,
        "digest": spec.digest,
        "source": spec.source,
        "runs": runs,
        "scenario": spec.scenario_name,
        "columns": list(columns),
        "units": spec.units(),
    }
    atomic_write_text(manifest, json.dumps(meta, indent=2))


def run_campaign(
    spec: CampaignSpec | str | Path,
    out: str | Path,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    progress: TextIO | None = None,
    plot: bool = True,
    on_row: Callable[[Mapping[str, Any]], None] | None = None,
) -> CampaignResult:
    """Run (or resume) a campaign; write results, summary and plot into ``out``.

    Parameters
    ----------
    spec : CampaignSpec or path
        The campaign.
    out : path
        Output directory (created). A directory of the same spec is resumed.
    workers : int, optional
        LocalCluster worker processes (default: one per core); 0 runs in this process.
    scheduler : str, optional
        ``tcp://HOST:PORT`` of a running Dask scheduler (its workers are used).
    progress : text stream, optional
        Where to draw the progress line (``None``: silent).
    plot : bool
        Write ``p99.png``.
    on_row : callable, optional
        Called with every new result row.

    Raises
    ------
    ConfigError
        A bad spec, or ``out`` holding another campaign.
    """
    if not isinstance(spec, CampaignSpec):
        spec = load_spec(spec)
    if workers is not None and (isinstance(workers, bool) or workers < 0):
        raise ConfigError(f"workers must be >= 0 (got {workers!r})")
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    tasks = expand(spec)
    columns = ["run", "seed", *(_column(k) for k in spec.parameters), *METRICS]
    _claim(out_dir, spec, columns, len(tasks))
    results = ResultsFile(out_dir / "results.csv", columns)
    todo = [t for t in tasks if t.index not in results.done]
    skipped = len(tasks) - len(todo)
    bar = Progress(len(tasks), skipped, progress)
    t0 = time.monotonic()
    n_workers = workers or 0
    errors = 0
    try:
        for row, n_workers in _results(todo, scheduler, workers) if todo else ():  # noqa: B007
            results.write(row)
            errors += row.get("status") != "ok"
            bar.update(row.get("status") != "ok")
            if on_row is not None:
                on_row(row)
    finally:
        results.close()
        bar.close()
    wall = time.monotonic() - t0
    rows = [results.done[i] for i in sorted(results.done)]
    summary = _summary(spec, rows, wall, len(todo), skipped, n_workers)
    if _write_parquet(out_dir / "results.parquet", out_dir / "results.csv", columns):
        summary["parquet"] = str(out_dir / "results.parquet")
    if plot and rows:
        summary["plot"] = _plot(rows, out_dir / "p99.png", spec)
    atomic_write_text(out_dir / "summary.json", json.dumps(json_safe(summary), indent=2))
    return CampaignResult(out_dir, len(tasks), len(todo), skipped, errors, wall, n_workers, summary)


def _f(v: str) -> float:
    try:
        return float(v)
    except ValueError:
        return math.nan


def _summary(
    spec: CampaignSpec,
    rows: Sequence[Mapping[str, str]],
    wall: float,
    ran: int,
    skipped: int,
    workers: int,
) -> dict[str, Any]:
    ok = [r for r in rows if r["status"] == "ok"]
    sim = sum(_f(r["sim_s"]) for r in rows if r["status"] == "ok")
    cpu = sum(_f(r["cpu_s"]) for r in rows if r["status"] == "ok")
    new_sim = sim * ran / max(len(rows), 1)
    by: dict[str, dict[str, Any]] = {}
    for ctrl in sorted({r.get("controller", "design") or "design" for r in ok}):
        sel = [r for r in ok if (r.get("controller") or "design") == ctrl]
        tp = np.array([_f(r["true_p99_m"]) for r in sel])
        mp = np.array([_f(r["meas_p99_m"]) for r in sel])
        by[ctrl] = {
            "runs": len(sel),
            "true_p99_mm_median": float(np.nanmedian(tp) * 1e3) if tp.size else None,
            "true_p99_mm_max": float(np.nanmax(tp) * 1e3) if tp.size else None,
            "meas_p99_mm_median": float(np.nanmedian(mp) * 1e3) if mp.size else None,
            "runs_with_faults": sum(_f(r["faults"]) > 0 for r in sel),
            "passed": sum(r["passed"] == "True" for r in sel),
        }
    return {
        "name": spec.name,
        "scenario": spec.scenario_name,
        "runs": len(rows),
        "ok": len(ok),
        "errors": len(rows) - len(ok),
        "ran_now": ran,
        "skipped_finished": skipped,
        "workers": workers,
        "wall_s": wall,
        "runs_per_s": ran / wall if wall > 0 else None,
        "simulated_s": sim,
        "realtime_factor_per_core": (new_sim / wall / max(workers, 1)) if wall > 0 else None,
        "realtime_factor_per_cpu_s": sim / cpu if cpu > 0 else None,
        "by_controller": by,
        "results": "results.csv",
        "units": spec.units(),
    }


def _write_parquet(path: Path, csv_path: Path, columns: Sequence[str]) -> bool:
    try:
        import pyarrow.compute as pc
        import pyarrow.csv as pacsv
        import pyarrow.parquet as pq
    except ImportError:
        log.warning("pyarrow not installed: no results.parquet (results.csv has everything)")
        return False
    table = pacsv.read_csv(
        csv_path,
        convert_options=pacsv.ConvertOptions(
            column_types={c: "string" for c in ("error", "fault_names", "failed_checks")},
            strings_can_be_null=False,
        ),
    )
    table = table.take(pc.sort_indices(table, [("run", "ascending")]))
    pq.write_table(table, path)
    return True


def _plot(rows: Sequence[Mapping[str, str]], path: Path, spec: CampaignSpec) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = [r for r in rows if r["status"] == "ok"]
    ctrls = sorted({r.get("controller") or "design" for r in ok}) or ["design"]
    fig, axes = plt.subplots(1, len(ctrls), figsize=(5 * len(ctrls), 4), squeeze=False, sharey=True)
    xkey = "speed" if "speed" in spec.parameters else "KL"
    kl_all = [_f(r["KL"]) for r in ok]
    lo, hi = (min(kl_all), max(kl_all)) if kl_all else (0.0, 1.0)
    sc = None
    for ax, ctrl in zip(axes[0], ctrls, strict=True):
        sel = [r for r in ok if (r.get("controller") or "design") == ctrl]
        x = np.array([_f(r[xkey]) for r in sel]) * (196.850394 if xkey == "speed" else 1.0)
        true = np.array([_f(r["true_p99_m"]) for r in sel])
        meas = np.array([_f(r["meas_p99_m"]) for r in sel])
        y = np.where(np.isfinite(true), true, meas) * 1e3
        sc = ax.scatter(x, y, c=[_f(r["KL"]) for r in sel], cmap="viridis", vmin=lo, vmax=hi, s=18)
        ax.set_title(ctrl)
        ax.set_xlabel("speed (ft/min)" if xkey == "speed" else "KL")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("true p99 |guiding error| (mm)")
    if sc is not None:
        fig.colorbar(sc, ax=axes[0].tolist(), label="KL (rig)")
    fig.suptitle(f"{spec.name}: {len(ok)} runs ({spec.scenario_name})")
    save_figure(fig, path, dpi=100)  # atomic, and closes the figure
    return str(path)


# -- the command line (hil campaign) --------------------------------------------------------


def add_campaign_parser(sub: Any) -> None:
    """Register ``hil campaign``."""
    import argparse

    from guidectl.cli.common import add_common_options

    p = sub.add_parser(
        "campaign",
        help="run a parameter campaign (grid / Monte-Carlo) on Dask",
        description="Run every run of a campaign spec on the in-process virtual rig, in "
        "parallel on a Dask cluster (a LocalCluster of one worker process per core unless "
        "--scheduler is given); stream one result row per run to DIR/results.csv, then write "
        "DIR/results.parquet, DIR/summary.json and DIR/p99.png. Rerun with the same --out to "
        "resume: finished runs are kept and skipped.",
        epilog=SPEC_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("spec", type=Path, metavar="SPEC.toml", help="the campaign spec")
    p.add_argument(
        "--out", type=Path, required=True, help="output directory (resumed if it exists)"
    )
    p.add_argument(
        "--workers", type=int, help="LocalCluster workers (default: cores; 0: no cluster)"
    )
    p.add_argument("--scheduler", help="use a running Dask scheduler, tcp://HOST:PORT")
    p.add_argument("--no-plot", action="store_true", help="skip p99.png")
    p.add_argument("--json", action="store_true", help="end with the summary as one JSON line")
    add_common_options(p)
    p.set_defaults(func=campaign_command)


def campaign_command(args: Any) -> int:
    """``hil campaign``: run, print a summary; exit 1 if any run failed."""
    from guidectl.cli.common import emit_json

    if args.workers is not None and args.workers < 0:
        raise ConfigError(f"--workers must be >= 0 (got {args.workers})")
    if args.scheduler is not None:
        check_scheduler(args.scheduler)  # before anything is written
    res = run_campaign(
        args.spec,
        args.out,
        workers=args.workers,
        scheduler=args.scheduler,
        progress=sys.stderr,
        plot=not args.no_plot,
    )
    s = res.summary
    if args.json:
        emit_json(json_safe(s))
    else:
        print(
            f"{s['name']}: {s['runs']} runs ({res.ran} now, {res.skipped} already done), "
            f"{s['errors']} failed, {res.wall_s:.1f} s wall, "
            f"{(s['runs_per_s'] or 0):.2f} runs/s, "
            f"{(s['realtime_factor_per_core'] or 0):.1f}x real time per core; {res.out}"
        )
        for ctrl, b in s["by_controller"].items():
            tp = b["true_p99_mm_median"]
            print(
                f"  {ctrl:<8} {b['runs']:5d} runs  true p99 median "
                f"{tp if tp is None else f'{tp:.4f}'} mm  with faults {b['runs_with_faults']}"
            )
    if s["errors"]:
        raise ExperimentError(f"{s['errors']} run(s) failed; see {res.results_csv} (error column)")
    return 0
