"""``guidectl run`` honours the wire contract of docs/protocol.md, as seen by a bystander.

A stand-alone ``firmware-sim`` serves socketcand; ``guidectl run --link can --interface
socketcand`` guides through it (a second process); a third party -- python-can's own
socketcand client on a second connection, code this project did not write -- logs the
bus. It must see every ``ActuatorCommand``'s rolling counter step by one and the
``CtrlHeartbeat`` at 10 Hz with its own counter.
"""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
import time

import can
import pytest

from guidectl.protocol import get_codec
from guidectl.rig.virtual import VirtualRig

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

CODEC = get_codec()


def test_an_independent_client_sees_counters_step_by_one_and_a_10_hz_heartbeat(tmp_path):
    with VirtualRig("socketcand", clock="realtime") as rig:
        cfg = rig.link_config()
        bystander = can.Bus(
            interface="socketcand", host=cfg["host"], port=cfg["port"], channel=cfg["channel"]
        )
        run = subprocess.Popen(
            [
                sys.executable, "-m", "guidectl.cli.main", "run",
                "--link", "can", "--interface", "socketcand",
                "--host", cfg["host"], "--port", str(cfg["port"]), "--channel", cfg["channel"],
                "--duration", "3", "--json", "--can-log", "none",
                "--log-dir", str(tmp_path),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        frames: dict[str, list[tuple[float, int]]] = {"ActuatorCommand": [], "CtrlHeartbeat": []}
        try:
            deadline = time.monotonic() + 60
            while run.poll() is None and time.monotonic() < deadline:
                msg = bystander.recv(0.1)
                if msg is None or msg.is_error_frame:
                    continue
                try:
                    name, signals = CODEC.decode(
                        msg.arbitration_id, bytes(msg.data), is_extended_id=msg.is_extended_id
                    )
                except Exception:  # noqa: BLE001 - a bystander ignores what it cannot read
                    continue
                if name in frames:
                    frames[name].append((time.monotonic(), int(signals["Counter"])))
            out, err = run.communicate(timeout=30)
        finally:
            if run.poll() is None:
                run.kill()
                run.wait(10)
            bystander.shutdown()
    assert run.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["error_mm"]["samples"] > 200  # it guided (a loaded machine runs late)
    commands, beats = frames["ActuatorCommand"], frames["CtrlHeartbeat"]
    steps = [(b[1] - a[1]) % 16 for a, b in itertools.pairwise(commands)]
    assert len(commands) > 200
    assert sum(s == 1 for s in steps) / len(steps) >= 0.99, steps[:50]
    span = beats[-1][0] - beats[0][0]
    assert 25 <= len(beats) <= 35 and (len(beats) - 1) / span == pytest.approx(10, rel=0.15)
    assert all((b[1] - a[1]) % 16 == 1 for a, b in itertools.pairwise(beats))
