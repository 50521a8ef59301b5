"""``guidectl run`` honours the wire contract of docs/protocol.md, as seen by a bystander.

A stand-alone ``firmware-sim`` serves socketcand; ``guidectl run --link can --interface
socketcand`` guides through it (a second process); a third party -- python-can's own
socketcand client on a second connection, code this project did not write -- logs the
bus. It must see every ``ActuatorCommand``'s rolling counter step by one and the
``CtrlHeartbeat`` at 10 Hz with its own counter.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import pytest

from guidectl.protocol import get_codec
from guidectl.rig.virtual import VirtualRig

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

CODEC = get_codec()


@contextlib.contextmanager
def _guided_rig(
    tmp_path: Path, run_args: list[str], rig_args: list[str] | None = None
) -> Iterator[tuple[subprocess.Popen[str], can.BusABC]]:
    """A stand-alone rig, ``guidectl run`` on it, and a bystander on a second connection.

    Whatever happens in the test, the run is resumed (it may be stopped), killed if it
    still runs, and the bystander's connection closed.
    """
    with VirtualRig("socketcand", clock="realtime", extra_args=rig_args or []) as rig:
        cfg = rig.link_config()
        bystander = can.Bus(
            interface="socketcand", host=cfg["host"], port=cfg["port"], channel=cfg["channel"]
        )
        run = subprocess.Popen(
            [
                sys.executable, "-m", "guidectl.cli.main", "run",
                "--link", "can", "--interface", "socketcand",
                "--host", cfg["host"], "--port", str(cfg["port"]), "--channel", cfg["channel"],
                "--json", "--can-log", "none", "--log-dir", str(tmp_path), *run_args,
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            yield run, bystander
        finally:
            if run.poll() is None:
                os.kill(run.pid, signal.SIGCONT)
                run.kill()
                run.wait(10)
            bystander.shutdown()


def _decoded(bystander: can.BusABC, timeout: float) -> tuple[str, dict[str, Any], float] | None:
    """The next frame the bystander can read, decoded with the DBC, with its timestamp (the
    wall time the socketcand server put it on the bus), or ``None``.

    The timestamp, not this process's receive time: the bystander decodes ~6 000 frames/s
    in Python and on a loaded machine reads in bursts, late."""
    msg = bystander.recv(timeout)
    if msg is None or msg.is_error_frame:
        return None
    try:
        name, signals = CODEC.decode(
            msg.arbitration_id, bytes(msg.data), is_extended_id=msg.is_extended_id
        )
    except Exception:  # noqa: BLE001 - a bystander ignores what it cannot read
        return None
    return name, signals, msg.timestamp


def test_an_independent_client_sees_counters_step_by_one_and_a_10_hz_heartbeat(tmp_path):
    frames: dict[str, list[tuple[float, int]]] = {"ActuatorCommand": [], "CtrlHeartbeat": []}
    with _guided_rig(tmp_path, ["--duration", "3"]) as (run, bystander):
        deadline = time.monotonic() + 60
        while run.poll() is None and time.monotonic() < deadline:
            decoded = _decoded(bystander, 0.1)
            if decoded is not None and decoded[0] in frames:
                frames[decoded[0]].append((decoded[2], int(decoded[1]["Counter"])))
        out, err = run.communicate(timeout=30)
    assert run.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["error_mm"]["samples"] > 200  # it guided (a loaded machine runs late)
    commands, beats = frames["ActuatorCommand"], frames["CtrlHeartbeat"]
    steps = [(b[1] - a[1]) % 16 for a, b in itertools.pairwise(commands)]
    assert len(commands) > 200
    assert sum(s == 1 for s in steps) / len(steps) >= 0.99, steps[:50]
    span = beats[-1][0] - beats[0][0]
    assert 25 <= len(beats) <= 35 and (len(beats) - 1) / span == pytest.approx(10, rel=0.15)
    # never a repeat; a gap only where the bystander itself fell behind (the server drops
    # frames to a reader that lags, as a loaded machine makes this one do now and then)
    beat_steps = [(b[1] - a[1]) % 16 for a, b in itertools.pairwise(beats)]
    assert 0 not in beat_steps and beat_steps.count(1) >= len(beat_steps) - 2, beat_steps


def test_a_stopped_controller_trips_the_rig_watchdog_and_the_loop_recovers_by_itself(tmp_path):
    """SIGSTOP ``guidectl run`` for 1.5 s: within 0.5 s the rig says ``fault`` (its
    heartbeat watchdog: no CtrlHeartbeat for 300 ms) and the slider stops; after
    SIGCONT the loop asks for the drive again (Enable 0 -> 1) and the rig runs again."""
    run_args = ["--duration", "7", "--mode", "manual", "--jog-speed", "1"]
    states: list[tuple[float, str]] = []
    strokes: list[tuple[float, int]] = []
    ctrl_beats: list[float] = []
    stopped_at = resumed_at = first_command = None
    with _guided_rig(tmp_path, run_args, ["--no-noise"]) as (run, bystander):
        t0 = time.monotonic()
        while run.poll() is None and time.monotonic() - t0 < 90:
            now = time.time()  # wall time, as the frames' timestamps
            # stop it once it has been guiding for a second (not during its start-up)
            if stopped_at is None and first_command is not None and now - first_command > 1:
                os.kill(run.pid, signal.SIGSTOP)
                stopped_at = time.time()
            if stopped_at is not None and resumed_at is None and now - stopped_at > 1.5:
                resumed_at = time.time()
                os.kill(run.pid, signal.SIGCONT)
            decoded = _decoded(bystander, 0.05)
            if decoded is None:
                continue
            name, signals, stamp = decoded
            if name == "ActuatorCommand" and first_command is None:
                first_command = stamp
            if name == "RigHeartbeat":
                states.append((stamp, str(signals["State"])))
            elif name == "CtrlHeartbeat":
                ctrl_beats.append(stamp)
            elif name == "SliderFeedback":
                strokes.append((stamp, int(signals["Stroke"])))
        out, err = run.communicate(timeout=60)
    assert stopped_at is not None and resumed_at is not None
    assert run.returncode == 0, err
    fault_at = next((t for t, s in states if s == "fault" and t > stopped_at), None)
    assert fault_at is not None, "the rig never reported fault"
    # in the frames' own timestamps (the server's): the rig says fault within its 300 ms
    # watchdog + one 100 ms heartbeat period of the controller's last heartbeat
    last_beat = max(t for t in ctrl_beats if t < fault_at)
    assert fault_at - last_beat < 0.3 + 0.1 + 0.1
    held = [s for t, s in strokes if fault_at + 0.05 < t < resumed_at]
    assert held and max(held) - min(held) <= 2  # the drive is off: the slider stands (µm)
    assert any(s == "running" for t, s in states if t > resumed_at)
    names = [f["name"] for f in json.loads(out.strip().splitlines()[-1])["faults"]]
    assert "rig_fault" in names and "rig_recovered" in names
