"""Experiments from the console's API: ``hil sweep`` / ``hil bench`` on their own virtual rig,
started, watched, refused and cancelled through a real ``guidectl console`` (httpx)."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import pytest

from hil.sweep_results import SweepResult
from hil.theory import EXPERIMENTS

from .conftest import Console

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]

LIBRARY = Path(__file__).resolve().parents[2] / "hil" / "scenarios"

FAST = {"cycles": 1, "min_time": 0.2, "settle_t1": 1.0}
"""Sweep settings that measure a point in well under a second of rig time."""


def _root(console: Console) -> Path:
    return Path(console.ready["experiments_dir"])


def _wait(console: Console, exp_id: str, timeout: float = 180.0) -> list[dict[str, Any]]:
    """Poll the experiment until it is no longer active; every snapshot seen."""
    seen = []
    end = time.monotonic() + timeout
    while True:
        r = console.get(f"/api/experiments/{exp_id}")
        assert r.status_code == 200, r.text
        seen.append(r.json())
        if seen[-1]["status"] not in ("running", "cancelling"):
            return seen
        # liveness: stops a hang
        assert time.monotonic() < end, f"experiment still {seen[-1]['status']}: {seen[-1]}"
        time.sleep(0.2)


def test_listing_names_what_can_run(console: Console) -> None:
    r = console.get("/api/experiments")
    assert r.status_code == 200
    info = r.json()
    assert info["sweep_experiments"] == list(EXPERIMENTS)  # hil's own list
    assert info["scenarios"] == sorted(p.stem for p in LIBRARY.glob("*.toml"))
    assert "shelton1968" in info["profiles"]
    assert Path(info["root"]) == _root(console).resolve()
    assert info["running"] is None


BAD = [
    ("sweep", {}, "missing field(s): experiment"),
    ("sweep", {"experiment": "free-span"}, "experiment must be one of"),
    ("sweep", {"experiment": "fixed-roller", "points": []}, "list of 1 to 100"),
    ("sweep", {"experiment": "fixed-roller", "points": 2}, "list of 1 to 100"),
    ("sweep", {"experiment": "fixed-roller", "points": ["1"]}, "not a finite number"),
    ("sweep", {"experiment": "fixed-roller", "points": [0.001]}, "exciter's range"),
    ("sweep", {"experiment": "fixed-roller", "points": [100]}, "exciter's range"),
    ("sweep", {"experiment": "fixed-roller", "points": [1], "freqs": [1]}, "not both"),
    ("sweep", {"experiment": "fixed-roller", "cycles": 0}, "cycles must lie in"),
    ("sweep", {"experiment": "fixed-roller", "cycles": 1.5}, "cycles must be an integer"),
    ("sweep", {"experiment": "fixed-roller", "seed": -1}, "seed must lie in"),
    ("sweep", {"experiment": "fixed-roller", "min_time": True}, "must be a number"),
    ("sweep", {"experiment": "fixed-roller", "fidelity": "exact"}, "fidelity must be one of"),
    ("sweep", {"experiment": "fixed-roller", "rig": "/etc/passwd"}, "rig must be one of"),
    ("sweep", {"experiment": "fixed-roller", "noise": "off"}, "true or false"),
    ("sweep", {"experiment": "fixed-roller", "out": "/tmp/x"}, "unknown field(s): out"),
    ("sweep", {"experiment": "fixed-roller", "name": "../escape"}, "one plain directory name"),
    ("sweep", {"experiment": "fixed-roller", "name": ".hidden"}, "one plain directory name"),
    ("sweep", {"experiment": "fixed-roller", "name": "a/b"}, "one plain directory name"),
    ("sweep", b"[1, 2]", "JSON object"),
    ("sweep", b"{nope", "not JSON"),
    ("bench", {}, "missing field(s): scenarios"),
    ("bench", {"scenarios": []}, "list of scenario names"),
    ("bench", {"scenarios": ["no-such"]}, "no scenario 'no-such'"),
    ("bench", {"scenarios": ["/etc/hosts"]}, "no scenario"),
    ("bench", {"scenarios": ["splice", "splice"]}, "at most once"),
]


@pytest.mark.parametrize(("kind", "body", "reason"), BAD)
def test_bad_requests_get_422_and_start_nothing(
    console: Console, kind: str, body: object, reason: str
) -> None:
    before = console.get("/api/experiments").json()["experiments"]
    r = console.post(f"/api/experiments/{kind}", body)
    assert r.status_code == 422, r.text
    assert reason in r.json()["error"]
    assert console.get("/api/experiments").json()["experiments"] == before
    assert not any(p.name.endswith(".partial") for p in _root(console).iterdir())


@pytest.mark.parametrize("token", [None, "wrong-token"])
@pytest.mark.parametrize(
    ("path", "body"),
    [
        ("/api/experiments/sweep", {"experiment": "fixed-roller", "points": [1]}),
        ("/api/experiments/bench", {"scenarios": ["splice"]}),
        ("/api/experiments/x/cancel", {}),
    ],
)
def test_without_the_token_nothing_starts(
    console: Console, path: str, body: object, token: str | None
) -> None:
    before = console.get("/api/experiments").json()["experiments"]
    r = console.post(path, body, token=token)
    assert r.status_code == 401
    assert "token" in r.json()["error"]
    assert console.get("/api/experiments").json()["experiments"] == before


def test_unknown_experiment_is_404(console: Console) -> None:
    assert console.get("/api/experiments/nope").status_code == 404
    assert console.post("/api/experiments/nope/cancel", {}).status_code == 404


def test_a_sweep_grows_completes_and_is_busy_meanwhile(console: Console) -> None:
    t0 = console.state()["t"]
    body = {"experiment": "fixed-roller", "points": [1, 2], "name": "sweep-a", **FAST}
    r = console.post("/api/experiments/sweep", body)
    assert r.status_code == 202, r.text
    exp = r.json()
    assert exp["id"] == "sweep-a" and exp["status"] == "running" and exp["total"] == 2
    assert r.headers["location"] == "/api/experiments/sweep-a"
    # one at a time: both kinds refused while it runs, and nothing of theirs is created
    busy = console.post("/api/experiments/sweep", {"experiment": "fixed-roller", "points": [1]})
    assert busy.status_code == 409 and "sweep-a is running" in busy.json()["error"]
    assert console.post("/api/experiments/bench", {"scenarios": ["splice"]}).status_code == 409
    assert console.get("/api/experiments").json()["running"] == "sweep-a"
    root = _root(console)
    assert (root / ".sweep-a.partial").is_dir() and not (root / "sweep-a").exists()
    seen = _wait(console, "sweep-a")
    final = seen[-1]
    assert final["status"] == "complete", final
    done = [s["done"] for s in seen]
    assert done == sorted(done)  # points only ever come
    assert len(final["points"]) == 2
    # the result: moved into place whole, and what hil itself reads back
    assert final["out"] == str((root / "sweep-a").resolve())
    assert not (root / ".sweep-a.partial").exists()
    result = SweepResult.load(root / "sweep-a")
    assert result.status == "complete" and len(result.points) == 2
    assert (root / "sweep-a" / "points.csv").is_file()
    assert (root / "sweep-a" / "bode.png").stat().st_size > 10_000
    for api, stored in zip(final["points"], result.points, strict=True):
        assert api["wT1"] == pytest.approx(stored["wT1"])
        assert api["phase_deg"] == pytest.approx(stored["phase_deg"])
        assert abs(api["err_db"]) < 0.5  # the fixed roller against the thesis' theory
    # the live loop ran on beside it
    st = console.state()
    assert st["t"] > t0 + 1.0 and st["mode"] == "auto"
    # its name is taken now
    again = console.post("/api/experiments/sweep", {"experiment": "fixed-roller", **body})
    assert again.status_code == 422 and "already exists" in again.json()["error"]
    assert console.post("/api/experiments/sweep-a/cancel", {}).status_code == 409


def test_bench_verdicts_then_a_cancelled_bench_leaves_nothing(console: Console) -> None:
    r = console.post("/api/experiments/bench", {"scenarios": ["guide-point-step"]})
    assert r.status_code == 202, r.text
    final = _wait(console, r.json()["id"])[-1]
    assert final["status"] == "complete", final
    (v,) = final["verdicts"]
    assert v["name"] == "guide-point-step" and v["passed"] is True
    assert {c["check"] for c in v["checks"]} >= {"settles", "no_lost_log_records"}
    report = json.loads((Path(final["out"]) / "report.json").read_text())
    assert [s["name"] for s in report["scenarios"]] == ["guide-point-step"]

    r = console.post("/api/experiments/bench", {"scenarios": ["splice", "camber-drift"]})
    assert r.status_code == 202, r.text
    exp_id = r.json()["id"]
    root = _root(console)
    time.sleep(2.0)  # the hil process is up and working
    c = console.post(f"/api/experiments/{exp_id}/cancel", {})
    assert c.status_code == 200, c.text
    assert c.json()["status"] in ("cancelling", "cancelled")
    final = _wait(console, exp_id, timeout=30)[-1]
    assert final["status"] == "cancelled" and final["out"] is None
    assert not (root / exp_id).exists() and not (root / f".{exp_id}.partial").exists()
    assert console.post(f"/api/experiments/{exp_id}/cancel", {}).status_code == 409
    assert console.get("/api/experiments").json()["running"] is None
