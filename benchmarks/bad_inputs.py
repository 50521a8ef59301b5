"""Bad inputs across every CLI and file format, run as subprocesses: are they refused cleanly?

Each case is a command line (``guidectl``, ``hil``, ``firmware-sim``) and the files it
reads (rig profiles and scenario files, many generated from the schemas in
:mod:`guidectl.rig.profile` and :mod:`hil.bench`, plus hand-picked ones from issue 15).
Every case runs in its own temporary directory with a timeout and is classified:

* **refused cleanly** -- exit code 2, no traceback, the last stderr line an ``error:``
  line (guidectl's ``error: ...`` or argparse's ``prog: error: ...``);
* **traceback** -- ``Traceback`` on stderr;
* **hang** -- still running at the timeout (killed);
* **silently accepted** -- exit code 0;
* **other** -- any other exit (e.g. 1 with a message).

Cases tagged ``lead`` are ``guidectl run`` options whose validation the lead applies in
guidectl/cli/run.py (the types are in guidectl/cli/common.py); they are counted apart.

Usage::

    python benchmarks/bad_inputs.py                # the whole table (a few minutes)
    python benchmarks/bad_inputs.py --sample 20    # a fixed sample (CI)
    python benchmarks/bad_inputs.py --list         # the cases only
"""

from __future__ import annotations

import argparse
import json
import os
import random
import subprocess
import sys
import tempfile
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

GUIDECTL = ("-m", "guidectl.cli.main")
HIL = ("-m", "hil.cli")
SIM = ("-m", "firmware_sim")


@dataclass
class Case:
    """One bad input: argv after ``python``, files to create, a label."""

    label: str
    argv: tuple[str, ...]
    files: dict[str, bytes] = field(default_factory=dict)
    timeout: float = 90.0
    tag: str = ""
    specials: dict[str, str] = field(default_factory=dict)
    """Paths made as something other than a regular file: ``fifo``, ``dir``, ``device``
    (a private /dev/full, made with mknod as root; a FIFO otherwise), ``symlink`` (to a
    regular file ``real``), ``huge`` (a sparse file over the 16 MiB input cap)."""


@dataclass
class Outcome:
    case: Case
    kind: str
    rc: int | None
    last: str
    seconds: float


# -- generated from the schemas -----------------------------------------------------------------


def _profile_text() -> str:
    from importlib import resources

    return (resources.files("guidectl.rig") / "profiles" / "shelton1968.toml").read_text(
        encoding="utf-8"
    )


def _replace_value(text: str, section: str, key: str, new: str | None) -> str:
    """``text`` with ``[section] key = ...`` replaced by ``key = new`` (None: removed)."""
    out, cur = [], ""
    for line in text.splitlines():
        s = line.strip()
        if s.startswith("[") and s.endswith("]"):
            cur = s.strip("[]")
        elif cur == section and s.split("=")[0].strip() == key and "=" in s:
            if new is None:
                continue
            line = f"{key} = {new}"
        out.append(line)
    return "\n".join(out) + "\n"


VALID_AFTER_ALL = {("servo", "friction", '"0 N"')}
"""Generated values that are good input for that key: a frictionless slider is a rig."""


def profile_cases() -> list[Case]:
    from guidectl.rig.profile import _SCHEMA

    base = _profile_text()
    cases = []
    bad_for = {
        "length": ['"-1 in"', '"5 parsecs"', "3", '"1e9 m"', '"nan mm"'],
        "pressure": ['"-5 psi"', '"1e30 Pa"', "true"],
        "speed": ['"1e12 m/s"', '"fast"', '"-1 ft/min"'],
        "force": ['"1e12 lbf"', '"0 N"', '"30"'],
        "frequency": ['"1e9 Hz"', '"-1 Hz"'],
        "time": ['"-1 s"', '"1e9 min"'],
        "angle": ['"90 deg"', '"1e9 rad"'],
        "density": ['"1e9 kg/m^3"'],
        "text": ["3", "true"],
    }
    for section, keys in _SCHEMA.items():
        for key, (dim, required) in keys.items():
            if f"\n{key} =" not in base and required:
                continue
            for i, v in enumerate(bad_for.get(dim, [])[:2] if section != "machine" else
                                  bad_for.get(dim, [])):  # fmt: skip
                if (section, key, v) in VALID_AFTER_ALL:
                    continue
                text = _replace_value(base, section, key, v)
                if text == base:
                    continue
                cases.append(
                    Case(
                        f"profile {section}.{key} = {v}",
                        (*GUIDECTL, "design", "--rig", "p.toml", "--json"),
                        {"p.toml": text.encode()},
                        tag=f"gen{i}",
                    )
                )
            if required:
                cases.append(
                    Case(
                        f"profile missing {section}.{key}",
                        (*GUIDECTL, "design", "--rig", "p.toml"),
                        {"p.toml": _replace_value(base, section, key, None).encode()},
                    )
                )
        cases.append(
            Case(
                f"profile unknown key in [{section}]",
                (*GUIDECTL, "design", "--rig", "p.toml"),
                {"p.toml": base.replace(f"[{section}]\n", f"[{section}]\nbogus = 1\n", 1).encode()},
            )
        )
    cases += [
        Case("profile latin-1", (*GUIDECTL, "design", "--rig", "p.toml"),
             {"p.toml": base.replace("shelton1968", "M\xfcller").encode("latin-1")}),
        Case("profile UTF-16", (*GUIDECTL, "design", "--rig", "p.toml"),
             {"p.toml": base.encode("utf-16")}),
        Case("profile binary", (*GUIDECTL, "design", "--rig", "p.toml"),
             {"p.toml": bytes(range(256))}),
        Case("profile not TOML", (*GUIDECTL, "design", "--rig", "p.toml"),
             {"p.toml": b"[web\nmodulus = \n"}),
        Case("profile empty", (*GUIDECTL, "design", "--rig", "p.toml"), {"p.toml": b""}),
        Case("profile latin-1 (firmware-sim)", (*SIM, "--rig", "p.toml"),
             {"p.toml": base.replace("shelton1968", "M\xfcller").encode("latin-1")}),
        Case("profile latin-1 (hil sweep)",
             (*HIL, "sweep", "--experiment", "fixed-roller", "--rig", "p.toml", "--out", "o"),
             {"p.toml": base.replace("shelton1968", "M\xfcller").encode("latin-1")}),
        Case("profile unknown section", (*GUIDECTL, "design", "--rig", "p.toml"),
             {"p.toml": (base + "\n[extra]\nx = 1\n").encode()}),
        Case("profile speed above max", (*GUIDECTL, "design", "--rig", "p.toml"),
             {"p.toml": _replace_value(base, "machine", "speed", '"2000 ft/min"').encode()}),
    ]  # fmt: skip
    return cases


SCENARIO = """\
name = "probe"
duration = "2 s"

[rig]
noise = false

[[events]]
at = "0.5 s"
action = "fault"
fault = "sensor_silence"
channel = 1
duration = "100 ms"

[[expect]]
check = "no_event"
event = "web_lost"
"""


def _bench(text: str | bytes, label: str, tag: str = "") -> Case:
    data = text if isinstance(text, bytes) else text.encode()
    return Case(label, (*HIL, "bench", "s.toml", "--out", "out"), {"s.toml": data}, tag=tag)


def scenario_cases() -> list[Case]:
    from hil.scenario import _RIG_KEYS, CHECK_TYPES, EVENT_TYPES

    s = SCENARIO
    cases = []
    # a misspelt key in every table of every action / check kind (the schema's keys)
    for action, event_type in EVENT_TYPES.items():
        for key in event_type.KEYS:
            ev = f'\n[[events]]\nat = "1 s"\naction = "{action}"\n{key}x = "1 s"\n'
            cases.append(_bench(s + ev, f"scenario events.{action}: unknown key {key}x", "gen"))
    for check, check_type in CHECK_TYPES.items():
        for key in check_type.KEYS or ("bogus",):
            ex = f'\n[[expect]]\ncheck = "{check}"\n{key}_typo = 1\n'
            cases.append(_bench(s + ex, f"scenario expect.{check}: unknown key {key}_typo", "gen"))
    for key in _RIG_KEYS:
        cases.append(
            _bench(s.replace("[rig]\n", f"[rig]\n{key}s = true\n"), f"scenario rig.{key}s", "gen")
        )
    hand = [
        ('noise = false', 'noise = "false"', "noise as a string"),
        ('noise = false', 'noise = 0', "noise as a number"),
        ('duration = "2 s"', 'duration = "2"', "duration without unit"),
        ('duration = "2 s"', 'duration = "-2 s"', "negative duration"),
        ('duration = "2 s"', 'duration = "1e9 s"', "huge duration"),
        ('duration = "2 s"', 'duration = "nan s"', "nan duration"),
        ('duration = "2 s"', "duration = true", "bool duration"),
        ('name = "probe"', 'name = "../../escape"', "name escapes --out"),
        ('name = "probe"', 'name = "/tmp/abs"', "absolute name"),
        ('name = "probe"', 'name = ""', "empty name"),
        ('name = "probe"', "name = 3", "name not a string"),
        ('event = "web_lost"', 'event = "web_lots"', "no_event unknown event"),
        ('event = "web_lost"', 'event = "web_lost"\nafter = "10 s"', "no_event after the end"),
        ('at = "0.5 s"', 'at = "5 s"', "event after the end"),
        ('at = "0.5 s"', 'at = "-1 s"', "event before the start"),
        ('channel = 1', 'channel = 9', "fault channel 9"),
        ('channel = 1', 'channel = true', "fault channel bool"),
        ('fault = "sensor_silence"', 'fault = "meteor"', "unknown fault"),
        ('duration = "100 ms"', 'duration = "100 days"', "fault duration bad unit"),
        ('duration = "100 ms"', 'duration = "100 s"', "fault duration beyond 65.5 s"),
        ('action = "fault"', 'action = "explode"', "unknown action"),
        ('check = "no_event"', 'check = "vibes"', "unknown check"),
        ("[rig]\n", '[rig]\nfidelity = "third"\n', "unknown fidelity"),
        ("[rig]\n", "[rig]\nprofile = 3\n", "profile not a string"),
        ("[rig]\n", '[rig]\ndisturbance = ["meteor"]\n', "unknown disturbance"),
        ("[rig]\n", '[loop]\nguide_point = "1e12 mm"\n[rig]\n', "loop guide_point 1e12 mm"),
        ("[rig]\n", '[loop]\ndeadband = "nan mm"\n[rig]\n', "loop deadband nan"),
        ("[rig]\n", '[loop]\njog_speed = "1e308 m/s"\n[rig]\n', "loop jog_speed 1e308"),
        ("[rig]\n", '[loop]\nsensor_timeout = "-5 ms"\n[rig]\n', "loop sensor_timeout < 0"),
        ("[rig]\n", '[loop]\nstale_action = "panic"\n[rig]\n', "loop stale_action"),
        ("[rig]\n", '[loop]\nsorce = "edge1"\n[rig]\n', "loop misspelt key"),
        ("[rig]\n", '[loop]\nsource = "edge9"\n[rig]\n', "loop unknown source"),
        ("[rig]\n", "rig = 3\n[rig2]\n", "rig not a table"),
    ]
    for old, new, label in hand:
        assert old in s, old
        cases.append(_bench(s.replace(old, new, 1), f"scenario {label}"))
    extra = [
        (s + '\n[[events]]\nat = "1 s"\naction = "tension"\nvalue = "1e12 lbf"\n',
         "tension 1e12 lbf"),
        (s + '\n[[events]]\nat = "1 s"\naction = "speed"\nvalue = "-3 m/s"\n', "negative speed"),
        (s + '\n[[events]]\nat = "1 s"\naction = "speed_ramp"\nvalue = "1 m/s"\nramp = "0 s"\n',
         "zero ramp"),
        (s + '\n[[events]]\nat = "1 s"\naction = "upstream"\nvalue = "1 mm"\n'
         'sine_frequency = "1 MHz"\n', "sine 1 MHz"),
        (s + '\n[[events]]\nat = "1 s"\naction = "mode"\nvalue = "turbo"\n', "unknown mode"),
        (s + '\n[[expect]]\ncheck = "event_within"\nevent = "web_lost"\nafter = "1.9 s"\n'
         'within = "1 s"\n', "event_within window past the end"),
        (s + '\n[[expect]]\ncheck = "max_abs_error"\nlimit = "0.1 mm"\nfrom = "1.5 s"\n'
         'to = "1 s"\n', "max_abs_error from > to"),
        (s + '\n[[expect]]\ncheck = "settles"\nafter = "1 s"\nwithin = "5 s"\n'
         'tolerance = "1 mm"\n', "settles window past the end"),
        (s + '\n[[expect]]\ncheck = "rejected_frames"\nmin = "many"\n', "rejected_frames min"),
        (s + "\nexpect = 3\n", "expect not an array"),
        (s.split("[[expect]]")[0], "no expect at all"),
        (s + "\nunknown_top = 1\n", "unknown top-level key"),
        (s.replace("probe", "pr\xf6be").encode("latin-1"), "latin-1 scenario"),
        (s.encode("utf-16"), "UTF-16 scenario"),
        (b"\xff\xfe\x00garbage", "binary scenario"),
        ("name = [\n", "not TOML"),
    ]  # fmt: skip
    for text, label in extra:
        cases.append(_bench(text, f"scenario {label}"))
    two = {"a.toml": s.encode(), "b.toml": s.encode()}
    cases.append(Case("two scenarios with one name", (*HIL, "bench", "a.toml", "b.toml",
                                                      "--out", "o"), two))  # fmt: skip
    return cases


# -- hand-picked command lines -------------------------------------------------------------------


def cli_cases() -> list[Case]:
    g, h, f = GUIDECTL, HIL, SIM
    sw = (*h, "sweep", "--experiment", "fixed-roller", "--out", "o")
    rows: list[tuple[str, tuple[str, ...]]] = [
        ("design --loop-rate 1e9", (*g, "design", "--loop-rate", "1e9")),
        ("design --loop-rate nan", (*g, "design", "--loop-rate", "nan")),
        ("design --loop-rate 0", (*g, "design", "--loop-rate", "0")),
        ("design --loop-rate -5", (*g, "design", "--loop-rate", "-5")),
        ("design --delay-cycles 100000", (*g, "design", "--delay-cycles", "100000")),
        ("design --delay-cycles -1", (*g, "design", "--delay-cycles", "-1")),
        ("design --delay-cycles x", (*g, "design", "--delay-cycles", "x")),
        ("design --speed nan", (*g, "design", "--speed", "nan")),
        ("design --speed -1", (*g, "design", "--speed", "-1")),
        ("design --speed 1e12 m/s", (*g, "design", "--speed", "1e12 m/s")),
        ("design --speed 5 furlongs", (*g, "design", "--speed", "5 furlongs")),
        ("design --rig nope", (*g, "design", "--rig", "nope")),
        ("design --rig missing.toml", (*g, "design", "--rig", "missing.toml")),
        ("design --rig a directory", (*g, "design", "--rig", "/")),
        ("web bode --points 1e8", (*g, "web", "bode", "--KL", "2", "--L-over-L1", "2",
                                   "--points", "1e8")),
        ("web bode --points 100000000", (*g, "web", "bode", "--KL", "2", "--L-over-L1", "2",
                                         "--points", "100000000")),
        ("web bode --points 1", (*g, "web", "bode", "--KL", "2", "--L-over-L1", "2",
                                 "--points", "1")),
        ("web bode --points -5", (*g, "web", "bode", "--KL", "2", "--L-over-L1", "2",
                                  "--points", "-5")),
        ("web bode --wT1-min 0", (*g, "web", "bode", "--KL", "2", "--L-over-L1", "2",
                                  "--wT1-min", "0")),
        ("web bode --wT1-min nan", (*g, "web", "bode", "--KL", "2", "--L-over-L1", "2",
                                    "--wT1-min", "nan")),
        ("web bode min > max", (*g, "web", "bode", "--KL", "2", "--L-over-L1", "2",
                                "--wT1-min", "10", "--wT1-max", "1")),
        ("web bode --KL nan", (*g, "web", "bode", "--KL", "nan", "--L-over-L1", "2")),
        ("web bode --KL -1", (*g, "web", "bode", "--KL", "-1", "--L-over-L1", "2")),
        ("web bode --L-over-L1 0", (*g, "web", "bode", "--KL", "2", "--L-over-L1", "0")),
        ("web bode --shear -1", (*g, "web", "bode", "--KL", "2", "--L-over-L1", "2",
                                 "--shear", "-1")),
        ("web bode --out in a missing dir", (*g, "web", "bode", "--KL", "2", "--L-over-L1",
                                             "2", "--out", "/proc/nope/b.png")),
        ("web static --KL nan", (*g, "web", "static", "--KL", "nan")),
        ("web static --KL 0", (*g, "web", "static", "--KL", "0")),
        ("web static --KL inf", (*g, "web", "static", "--KL", "inf")),
        ("web static --W-over-L -1", (*g, "web", "static", "--KL", "2", "--W-over-L", "-1")),
        ("web static --shear inf", (*g, "web", "static", "--KL", "2", "--shear", "inf")),
        ("guidectl no command", (*g,)),
        ("guidectl bogus command", (*g, "bogus")),
        ("firmware-sim --port -1", (*f, "--port", "-1")),
        ("firmware-sim --port 70000", (*f, "--port", "70000")),
        ("firmware-sim --port abc", (*f, "--port", "abc")),
        ("firmware-sim --seed -1", (*f, "--seed", "-1")),
        ("firmware-sim --seed 2**32", (*f, "--seed", str(2**32))),
        ("firmware-sim --seed x", (*f, "--seed", "x")),
        ("firmware-sim --dt 0", (*f, "--dt", "0")),
        ("firmware-sim --dt nan", (*f, "--dt", "nan")),
        ("firmware-sim --dt 1", (*f, "--dt", "1")),
        ("firmware-sim --rig nope", (*f, "--rig", "nope")),
        ("firmware-sim --fidelity x", (*f, "--fidelity", "x")),
        ("firmware-sim --disturbances meteor", (*f, "--disturbances", "meteor")),
        ("firmware-sim --host 8.8.8.8", (*f, "--host", "8.8.8.8")),
        ("firmware-sim --host not-an-ip", (*f, "--host", "not an ip")),
        ("firmware-sim --max-clients 0", (*f, "--max-clients", "0")),
        ("firmware-sim --idle-timeout 0", (*f, "--idle-timeout", "0")),
        ("firmware-sim --link bogus", (*f, "--link", "bogus")),
        ("sweep --seed -1", (*sw, "--seed", "-1")),
        ("sweep --cycles 1e9", (*sw, "--cycles", "1000000000")),
        ("sweep --cycles 0", (*sw, "--cycles", "0")),
        ("sweep --settle-t1 1e9", (*sw, "--settle-t1", "1e9")),
        ("sweep --min-time 1e9", (*sw, "--min-time", "1e9")),
        ("sweep --min-time nan", (*sw, "--min-time", "nan")),
        ("sweep --settle -1", (*sw, "--settle", "-1")),
        ("sweep --points 1e-9", (*sw, "--points", "1e-9")),
        ("sweep --points 0", (*sw, "--points", "0")),
        ("sweep --points nan", (*sw, "--points", "nan")),
        ("sweep --points empty", (*sw, "--points", ",")),
        ("sweep --points x", (*sw, "--points", "x")),
        ("sweep --points 1e9", (*sw, "--points", "1e9")),
        ("sweep 500 points", (*sw, "--points", ",".join(["1"] * 500))),
        ("sweep --freqs -1", (*sw, "--freqs", "-1")),
        ("sweep --points and --freqs", (*sw, "--points", "1", "--freqs", "1")),
        ("sweep --amplitude 1000 mm", (*sw, "--amplitude", "1000")),
        ("sweep --level nan", (*sw, "--level", "nan")),
        ("sweep --retries -1", (*sw, "--retries", "-1")),
        ("sweep --retries 1000", (*sw, "--retries", "1000")),
        ("sweep --linearity 1", (*sw, "--linearity", "1")),
        ("sweep min > max amplitude", (*sw, "--min-amplitude", "5", "--max-amplitude", "1")),
        ("sweep --interface without --link", (*sw, "--interface", "pcan")),
        ("sweep --link serial without --url", (*sw, "--link", "serial")),
        ("sweep --realtime with --link", (*sw, "--link", "can", "--realtime")),
        ("sweep --port 70000", (*sw, "--link", "can", "--port", "70000")),
        ("sweep --bitrate 0", (*sw, "--link", "can", "--bitrate", "0")),
        ("sweep --experiment bogus", (*h, "sweep", "--experiment", "bogus", "--out", "o")),
        ("sweep --rig nope", (*sw, "--rig", "nope")),
        ("sweep --out is a file", (*h, "sweep", "--experiment", "fixed-roller", "--out",
                                   "afile")),
        ("fit missing dir", (*h, "fit", "missing")),
        ("fit corrupt sweep.json", (*h, "fit", "d")),
        ("fit other format", (*h, "fit", "e")),
        ("fit --confidence 2", (*h, "fit", "d", "--confidence", "2")),
        ("fit --order 3", (*h, "fit", "d", "--order", "3")),
        ("reproduce --items bogus", (*h, "reproduce", "--out", "o", "--items", "bogus")),
        ("reproduce --points -1", (*h, "reproduce", "--out", "o", "--points", "-1")),
        ("bench missing scenario", (*h, "bench", "no-such-scenario")),
        ("bench --link bogus", (*h, "bench", "speed-ramp", "--link", "bogus")),
        ("bench --rig nope", (*h, "bench", "speed-ramp", "--rig", "nope", "--out", "o")),
        ("hil no command", (*h,)),
    ]  # fmt: skip
    files = {
        "afile": b"not a directory",
        "d/sweep.json": b'{"format": "hil-sweep/1", "header": ',
        "e/sweep.json": b'{"format": "something-else"}',
    }
    cases = [Case(label, argv, dict(files)) for label, argv in rows]
    run = (*g, "run", "--duration", "1")
    lead = [
        ("run --guide-point 1e12", (*run, "--guide-point", "1e12")),
        ("run --deadband nan", (*run, "--deadband", "nan")),
        ("run --jog-speed 1e308", (*run, "--jog-speed", "1e308")),
        ("run --seed -1", (*run, "--seed", "-1")),
        ("run --rate 1e9", (*run, "--rate", "1e9")),
        ("run --port 70000", (*run, "--link", "can", "--port", "70000")),
        ("run --lockstep without --duration", (*g, "run", "--lockstep", "--rate", "nan")),
    ]
    cases += [Case(label, argv, timeout=60, tag="lead") for label, argv in lead]
    return cases


def _sweep_json(change: dict[str, object] | None = None, header: bool = True) -> bytes:
    points = []
    for i in range(4):
        pt: dict[str, object] = {
            "index": i, "wT1": 0.5 * (i + 1), "freq_hz": 0.4 * (i + 1),
            "omega_rad_s": 2.5 * (i + 1), "mag": 1.0 / (i + 1), "phase_deg": -10.0 * i,
        }  # fmt: skip
        pt.update(change or {})
        points.append(pt)
    doc: dict[str, object] = {"format": "hil-sweep/1", "status": "complete", "points": points}
    if header:
        doc["header"] = {"experiment": "fixed-roller", "plan": {}}
    return json.dumps(doc).encode()


def hostile_file_cases() -> list[Case]:
    """Issue 21: every file a command reads or writes, made hostile -- FIFOs, device
    nodes, directories, symlinks, files over the cap, deep nesting, wrong encodings,
    values where the physics overflows, campaigns too large to enumerate."""
    g, h = GUIDECTL, HIL
    profile = _profile_text()
    deep_toml = ("x = " + "[" * 5000 + "]" * 5000 + "\n").encode()
    cases: list[Case] = []
    readers = [
        ("design --rig", (*g, "design", "--rig", "in.toml")),
        ("run --rig", (*g, "run", "--lockstep", "--duration", "0.1", "--rig", "in.toml")),
        ("firmware-sim --rig", (*SIM, "--rig", "in.toml")),
        ("sweep --rig", (*h, "sweep", "--experiment", "fixed-roller", "--out", "o", "--rig",
                         "in.toml")),
        ("bench scenario", (*h, "bench", "in.toml", "--out", "o")),
        ("campaign spec", (*h, "campaign", "in.toml", "--out", "o")),
        ("run --canopen", (*g, "run", "--actuator", "cia402", "--canopen", "in.toml")),
    ]  # fmt: skip
    for label, argv in readers:
        for kind in ("fifo", "dir", "device", "huge"):
            # (a directory of scenarios is a feature of bench: an empty one is refused)
            cases.append(Case(f"{label} is a {kind}", argv, specials={"in.toml": kind},
                              timeout=60))  # fmt: skip
        cases.append(Case(f"{label} nested 5000 deep", argv, {"in.toml": deep_toml},
                          timeout=60))  # fmt: skip
        cases.append(Case(f"{label} UTF-16", argv, {"in.toml": profile.encode("utf-16")},
                          timeout=60))  # fmt: skip
    for kind in ("fifo", "dir", "device", "huge"):
        cases.append(Case(f"fit sweep.json is a {kind}", (*h, "fit", "s"),
                          specials={"s/sweep.json": kind}, timeout=60))  # fmt: skip
    fits = {
        "negative frequency": _sweep_json({"wT1": -1.0, "freq_hz": -1.0, "omega_rad_s": -1.0}),
        "string magnitude": _sweep_json({"mag": "big"}),
        "negative magnitude": _sweep_json({"mag": -1.0}),
        "four identical points": _sweep_json({"wT1": 1.0, "freq_hz": 1.0, "omega_rad_s": 5.0}),
        "no header": _sweep_json(header=False),
        "UTF-16": _sweep_json().decode().encode("utf-16"),
        "nested 100000 deep": b"[" * 100_000 + b"]" * 100_000,
    }
    for label, data in fits.items():
        cases.append(Case(f"fit {label}", (*h, "fit", "s"), {"s/sweep.json": data}, timeout=60))
    writers = [
        ("design --plot", (*g, "design", "--plot", "out.png")),
        ("web bode --out", (*g, "web", "bode", "--KL", "2", "--L-over-L1", "2", "--out",
                            "out.png")),
    ]  # fmt: skip
    for label, argv in writers:
        for kind in ("fifo", "dir", "device", "symlink"):
            cases.append(Case(f"{label} onto a {kind}", argv, specials={"out.png": kind},
                              timeout=60))  # fmt: skip
    cases += [
        Case("design --plot x.svgx", (*g, "design", "--plot", "x.svgx"), timeout=60),
        Case("web bode --out x.pdf", (*g, "web", "bode", "--KL", "2", "--L-over-L1", "2",
                                      "--out", "x.pdf"), timeout=60),  # fmt: skip
        Case("web bode --KL 1e308", (*g, "web", "bode", "--KL", "1e308", "--L-over-L1", "2"),
             timeout=60),  # fmt: skip
        Case("web static --KL 1e5", (*g, "web", "static", "--KL", "1e5"), timeout=60),
        Case("web static --KL 1e5 --json", (*g, "web", "static", "--KL", "1e5", "--json"),
             timeout=60),  # fmt: skip
        Case("run --cpu 99", (*g, "run", "--duration", "1", "--cpu", "99"), timeout=60),
        Case("run --cpu 0 --lockstep", (*g, "run", "--lockstep", "--duration", "1", "--cpu",
                                        "0"), timeout=60),  # fmt: skip
        Case("console --can-port without --link", (*g, "console", "--can-port", "99999"),
             timeout=60),  # fmt: skip
        Case("console --can-port 99999", (*g, "console", "--link", "can", "--can-port",
                                          "99999"), timeout=60),  # fmt: skip
        Case('profile mounting_offset = "10 in"', (*g, "design", "--rig", "p.toml"),
             {"p.toml": _replace_value(profile, "sensors", "mounting_offset",
                                       '"10 in"').encode()}, timeout=60),  # fmt: skip
        Case("sweep --resume on an empty dir", (*h, "sweep", "--experiment", "fixed-roller",
                                                "--out", "empty", "--resume"),
             specials={"empty": "dir"}, timeout=60),  # fmt: skip
        Case("campaign --scheduler not a url", (*h, "campaign", "c.toml", "--out", "o",
                                                "--scheduler", "not a url"),
             {"c.toml": b'[campaign]\nduration = "1 s"\n'}, timeout=60),  # fmt: skip
        Case("campaign --scheduler nobody there", (*h, "campaign", "c.toml", "--out", "o",
                                                   "--scheduler", "tcp://127.0.0.1:1"),
             {"c.toml": b'[campaign]\nduration = "1 s"\n'}, timeout=90),  # fmt: skip
        Case("campaign 10^9 seeds", (*h, "campaign", "c.toml", "--out", "o"),
             {"c.toml": b'[campaign]\nduration = "1 s"\nseeds = 1000000000\n'},
             timeout=60),  # fmt: skip
        Case("campaign 10^6 grid points", (*h, "campaign", "c.toml", "--out", "o"),
             {"c.toml": ('[campaign]\nduration = "1 s"\n[grid]\nspeed = ['
                         + ", ".join(["1.0"] * 1000) + "]\n" + "guide_point = ["
                         + ", ".join(['"1 um"'] * 1000) + "]\n").encode()},
             timeout=60),  # fmt: skip
        Case("campaign metrics_from after the end", (*h, "campaign", "c.toml", "--out", "o"),
             {"c.toml": b'[campaign]\nduration = "1 s"\nmetrics_from = "5 s"\n'},
             timeout=60),  # fmt: skip
    ]
    return cases


def campaign_grid_cases() -> list[Case]:
    """Every rig-profile parameter a campaign can vary, given values no parser may take:
    no quantity, the wrong kind of quantity, a boolean, an empty list."""
    from guidectl.rig.profile import _SCHEMA

    wrong_kind = {"length": '"3 kg"', "speed": '"3 in"', "force": '"3 s"', "time": '"3 N"'}
    cases = []
    for section, keys in _SCHEMA.items():
        for key, (dim, _required) in keys.items():
            if dim == "text":
                continue
            wrong = wrong_kind.get(dim, '"3 furlongs"')
            values = ['["fast"]', "[true]", "[]", f"[{wrong}]"]
            for v in values:
                spec = f'[campaign]\nduration = "0.05 s"\n[grid]\n"{section}.{key}" = {v}\n'
                cases.append(
                    Case(
                        f"campaign grid {section}.{key} = {v}",
                        (*HIL, "campaign", "c.toml", "--out", "o", "--workers", "0"),
                        {"c.toml": spec.encode()},
                        timeout=60,
                        tag="grid",
                    )
                )
    return cases


def all_cases() -> list[Case]:
    return (
        cli_cases()
        + profile_cases()
        + scenario_cases()
        + hostile_file_cases()
        + campaign_grid_cases()
    )


# -- running -----------------------------------------------------------------------------------


def classify(rc: int | None, stderr: str) -> tuple[str, str]:
    lines = [ln for ln in stderr.strip().splitlines() if ln.strip()]
    last = lines[-1] if lines else ""
    if rc is None:
        return "hang", last
    if "Traceback (most recent call last)" in stderr or "Fatal Python error" in stderr:
        return "traceback", last
    if rc == 0:
        return "silently accepted", last
    if rc == 2 and (last.startswith("error:") or ": error:" in last):
        return "refused cleanly", last
    return "other", last


def _make_special(p: Path, kind: str) -> None:
    p.parent.mkdir(parents=True, exist_ok=True)
    if kind == "fifo":
        os.mkfifo(p)
    elif kind == "dir":
        p.mkdir()
    elif kind == "device":
        try:  # a private /dev/full (1, 7): never the machine's own node
            os.mknod(p, 0o20666, os.makedev(1, 7))
        except PermissionError:
            os.mkfifo(p)
    elif kind == "symlink":
        (p.parent / "real").write_bytes(b"keep")
        p.symlink_to(p.parent / "real")
    elif kind == "huge":
        with p.open("wb") as f:
            f.truncate(17 * 1024 * 1024)  # sparse
    else:
        raise ValueError(kind)


def run_case(case: Case) -> Outcome:
    with tempfile.TemporaryDirectory(prefix="bad-input-") as tmp:
        for name, data in case.files.items():
            p = Path(tmp) / name
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_bytes(data)
        for name, kind in case.specials.items():
            _make_special(Path(tmp) / name, kind)
        env = dict(os.environ, PYTHONPATH=str(ROOT), MPLBACKEND="Agg")
        t0 = time.monotonic()
        proc = subprocess.Popen(
            [sys.executable, *case.argv],
            cwd=tmp,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
            start_new_session=True,
        )
        try:
            _, err = proc.communicate(timeout=case.timeout)
            rc: int | None = proc.returncode
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, 9)  # the case's own process group (it may have a rig child)
            _, err = proc.communicate()
            rc = None
        kind, last = classify(rc, err or "")
        return Outcome(case, kind, rc, last, time.monotonic() - t0)


KINDS = ("refused cleanly", "traceback", "hang", "silently accepted", "other")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sample", type=int, help="run a fixed random sample of this many cases")
    p.add_argument("--seed", type=int, default=15, help="sample seed (default 15)")
    p.add_argument("--jobs", type=int, default=2, help="cases run at once (default 2)")
    p.add_argument("--list", action="store_true", help="print the cases and stop")
    p.add_argument("--json", type=Path, help="write every outcome to this JSON file")
    p.add_argument("--no-lead", action="store_true", help="skip the cases the lead applies")
    p.add_argument("--match", help="only cases whose label contains this text")
    args = p.parse_args(argv)
    cases = all_cases()
    if args.no_lead:
        cases = [c for c in cases if c.tag != "lead"]
    if args.match:
        cases = [c for c in cases if args.match in c.label]
    if args.sample:
        cases = random.Random(args.seed).sample(
            [c for c in cases if c.tag != "lead"], min(args.sample, len(cases))
        )
    if args.list:
        for c in cases:
            print(f"{c.tag or '-':5s} {c.label}")
        print(f"{len(cases)} cases")
        return 0
    t0 = time.monotonic()
    with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        outcomes = list(pool.map(run_case, cases))
    wall = time.monotonic() - t0
    main_o = [o for o in outcomes if o.case.tag != "lead"]
    lead_o = [o for o in outcomes if o.case.tag == "lead"]
    for o in outcomes:
        if o.kind != "refused cleanly":
            rc = "timeout" if o.rc is None else f"rc {o.rc}"
            print(f"{o.kind:18s} {rc:8s} {o.case.label}: {o.last[:140]}")
    counts = Counter(o.kind for o in main_o)
    print()
    print(f"{'tried':>6s} " + " ".join(f"{k:>18s}" for k in KINDS))
    print(f"{len(main_o):6d} " + " ".join(f"{counts[k]:18d}" for k in KINDS))
    if lead_o:
        lc = Counter(o.kind for o in lead_o)
        print(
            f"guidectl run (validation applied by the lead in run.py): {len(lead_o)} tried, "
            + ", ".join(f"{k} {lc[k]}" for k in KINDS if lc[k])
        )
    print(f"wall time {wall:.0f} s, {args.jobs} at once")
    if args.json:
        args.json.write_text(
            json.dumps(
                [
                    {"label": o.case.label, "argv": list(o.case.argv), "kind": o.kind,
                     "rc": o.rc, "last": o.last, "seconds": round(o.seconds, 2),
                     "tag": o.case.tag}
                    for o in outcomes
                ],
                indent=1,
            ),
            encoding="utf-8",
        )  # fmt: skip
    bad = sum(counts[k] for k in ("traceback", "hang", "silently accepted"))
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
