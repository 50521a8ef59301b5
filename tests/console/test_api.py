"""The console's HTTP API against a real ``guidectl console`` on the virtual rig,
through an independent HTTP client (httpx) and raw sockets."""

from __future__ import annotations

import itertools
import json
import socket
import subprocess
import sys
import time

import httpx
import pytest

from guidectl.loop.recorder import read_cycle_log

from .conftest import Console

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]


def test_ready_line_and_loopback(console: Console) -> None:
    r = console.ready
    assert r["ready"] is True
    assert r["port"] > 0
    assert len(r["token"]) >= 16
    assert r["url"] == f"http://127.0.0.1:{r['port']}/?token={r['token']}"


def test_state_has_the_live_fields_and_moves(console: Console) -> None:
    a = console.state()
    for key in (
        "mode", "error_mm", "true_error_mm", "stroke_mm", "command_mm", "speed_m_s",
        "tension_n", "faults", "limits_mm", "edges_mm", "events", "design", "controller",
    ):  # fmt: skip
        assert key in a, key
    assert a["mode"] in a["modes"]
    assert len(a["edges_mm"]) == 4 and all(e is not None for e in a["edges_mm"])
    assert a["speed_m_s"] == pytest.approx(7.62, rel=0.01)  # the profile's 300 ft/min
    lo, hi = a["limits_mm"]
    assert lo < 0 < hi
    assert a["design"]["phase_margin_deg"] > 30
    b = console.wait_state(lambda s: s["seq"] > a["seq"], timeout=10.0)
    assert b["seq"] > a["seq"] and b["t"] > a["t"]


def test_page_and_assets_are_local(console: Console) -> None:
    page = console.get("/").text
    assert "/static/bokeh/bokeh.min.js" in page
    assert "http://" not in page and "https://" not in page  # nothing from the internet
    js = console.get("/static/bokeh/bokeh.min.js")
    assert js.status_code == 200 and len(js.content) > 100_000
    assert console.get("/static/console/console.js").status_code == 200
    item = console.get("/api/plot").json()
    assert item["item"]["doc"]["roots"]


def test_mode_every_value(console: Console) -> None:
    try:
        for mode in ("manual", "servo-centre", "off", "auto"):
            r = console.post("/api/mode", {"mode": mode})
            assert r.status_code == 200, r.text
            assert r.json()["mode"] == mode
            assert console.state()["mode"] == mode
        names = [e["detail"] for e in console.state()["events"] if e["name"] == "mode"]
        assert "auto -> manual" in names and "off -> auto" in names
    finally:
        console.post("/api/mode", {"mode": "auto"})


def test_guide_point_and_deadband(console: Console) -> None:
    try:
        r = console.post("/api/guide-point", {"mm": 1.5})
        assert r.status_code == 200, r.text
        assert r.json()["guide_point_mm"] == pytest.approx(1.5)
        # automatic mode brings the web to the new guide point
        console.wait_state(
            lambda s: s["y_mm"] is not None and abs(s["y_mm"] - 1.5) < 0.3, timeout=10
        )
        r = console.post("/api/deadband", {"mm": 0.05})
        assert r.status_code == 200, r.text
        assert console.state()["deadband_mm"] == pytest.approx(0.05)
    finally:
        console.post("/api/guide-point", {"mm": 0})
        console.post("/api/deadband", {"mm": 0})


def test_jog_moves_the_slider(console: Console) -> None:
    try:
        assert console.post("/api/mode", {"mode": "manual"}).status_code == 200
        s0 = console.state()["stroke_mm"]
        r = console.post("/api/jog", {"mm_s": 4})
        assert r.status_code == 200 and r.json()["jog_mm_s"] == pytest.approx(4)
        console.wait_state(lambda s: s["stroke_mm"] > s0 + 2.0, timeout=5)
        assert console.post("/api/jog", {"mm_s": -4}).status_code == 200
        s1 = console.state()["stroke_mm"]
        console.wait_state(lambda s: s["stroke_mm"] < s1 - 2.0, timeout=5)
    finally:
        console.post("/api/jog", {"mm_s": 0})
        console.post("/api/mode", {"mode": "auto"})


def test_controller_choice(console: Console) -> None:
    try:
        r = console.post("/api/controller", {"controller": "zn-pid"})
        assert r.status_code == 200, r.text
        st = r.json()
        assert st["controller"] == "zn-pid" and st["mode"] == "auto"
        assert st["design"]["compensator"]["kind"] != "pi-lead"
        assert any(e["name"] == "controller" for e in st["events"])
        time.sleep(1.0)
        assert abs(console.state()["error_mm"]) < 2.0  # still guiding
    finally:
        console.post("/api/controller", {"controller": "pi-lead"})


def test_cycle_log_stop_and_start(console: Console) -> None:
    try:
        r = console.post("/api/log", {"record": False})
        assert r.status_code == 200 and r.json()["recording"] is False
        _, cols, rows = read_cycle_log(console.cycle_log)
        t_stop = float(rows[-1][cols.index("t_s")])
        time.sleep(1.0)
        r = console.post("/api/log", {"record": True})
        t_start = r.json()["t"]
        assert r.json()["recording"] is True
        deadline = time.monotonic() + 10.0  # rows reach the file in blocks
        while True:
            _, cols, rows = read_cycle_log(console.cycle_log)
            ts = [float(row[cols.index("t_s")]) for row in rows]
            if ts[-1] > t_start or time.monotonic() > deadline:
                break
            time.sleep(0.1)
        gap = [t for t in ts if t_stop + 0.01 < t < t_start - 0.05]
        assert not gap, "rows were recorded while the log was stopped"
        assert ts[-1] > t_start
    finally:
        console.post("/api/log", {"record": True})


ENDPOINTS = [
    ("/api/mode", {"mode": "off"}),
    ("/api/guide-point", {"mm": 2.0}),
    ("/api/jog", {"mm_s": 3.0}),
    ("/api/deadband", {"mm": 0.2}),
    ("/api/controller", {"controller": "zn-pid"}),
    ("/api/log", {"record": False}),
]


@pytest.mark.parametrize(("path", "body"), ENDPOINTS)
@pytest.mark.parametrize("token", [None, "wrong-token"])
def test_without_the_token_nothing_changes(
    console: Console, path: str, body: dict[str, object], token: str | None
) -> None:
    before = console.state()
    r = console.post(path, body, token=token)
    assert r.status_code == 401
    assert "token" in r.json()["error"]
    r = console.post(path + "?token=" + (token or ""), body, token=None)
    assert r.status_code == 401
    time.sleep(0.1)
    after = console.state()
    for key in ("mode", "guide_point_mm", "jog_mm_s", "deadband_mm", "controller", "recording"):
        assert after[key] == before[key], key


def test_token_in_the_query_string(console: Console) -> None:
    r = console.post(f"/api/deadband?token={console.token}", {"mm": 0.0}, token=None)
    assert r.status_code == 200, r.text


BAD = [
    ("/api/mode", {"mode": "turbo"}, "mode must be one of"),
    ("/api/mode", {"mode": 1}, "mode must be one of"),
    ("/api/mode", {}, '"mode"'),
    ("/api/guide-point", {"mm": "1.5"}, "must be a number"),
    ("/api/guide-point", {"mm": 500.0}, "within"),
    ("/api/guide-point", b'{"mm": NaN}', "finite"),
    ("/api/guide-point", {"mm": True}, "must be a number"),
    ("/api/guide-point", {"mm": 1, "um": 2}, "unknown field"),
    ("/api/jog", {"mm_s": 1e6}, "servo's rate"),
    ("/api/jog", b'{"mm_s": Infinity}', "finite"),
    ("/api/jog", b"[1, 2]", '"mm_s"'),
    ("/api/jog", b"not json", "not JSON"),
    ("/api/deadband", {"mm": -0.1}, "dead band must lie"),
    ("/api/deadband", {"mm": None}, "must be a number"),
    ("/api/controller", {"controller": "bang-bang"}, "controller must be one of"),
    ("/api/log", {"record": "yes"}, "true or false"),
]


@pytest.mark.parametrize(("path", "body", "reason"), BAD)
def test_bad_values_get_422_with_the_reason(
    console: Console, path: str, body: object, reason: str
) -> None:
    before = console.state()
    r = console.post(path, body)
    assert r.status_code == 422, r.text
    assert reason in r.json()["error"]
    # the loop kept running: its state advances (the page's state is published at a rate,
    # so two reads straight after one another may see the same cycle)
    after = console.wait_state(lambda s: s["t"] > before["t"], timeout=10.0)
    for key in ("mode", "guide_point_mm", "jog_mm_s", "deadband_mm", "controller"):
        assert after[key] == before[key], key


def test_history_since(console: Console) -> None:
    seq = console.state()["seq"]
    console.wait_state(lambda s: s["seq"] > seq, timeout=10.0)
    h = console.get(f"/api/history?since={seq}").json()
    assert h and all(s["seq"] > seq for s in h)
    assert [s["seq"] for s in h] == sorted(s["seq"] for s in h)
    assert console.get("/api/history?since=x").status_code == 422


def test_stream_pushes_at_least_10_hz(console: Console) -> None:
    samples: list[dict[str, object]] = []
    t0 = time.monotonic()
    with httpx.stream("GET", console.base + "/api/stream", timeout=10.0) as r:
        assert r.headers["content-type"].startswith("text/event-stream")
        for line in r.iter_lines():
            if line.startswith("data: "):
                samples.extend(json.loads(line[6:]))
                if len(samples) > 1 and time.monotonic() - t0 > 3.0:
                    break
    # the first event is the buffered backlog; the live ones are the last 2 s of the
    # samples' own wall times (the server's clock: a stalled reader only reads them late)
    walls = [float(s["wall"]) for s in samples]  # type: ignore[arg-type]
    live = [w for w in walls if w > walls[-1] - 2.0]
    assert len(live) >= 20, len(live)  # >= 10 Hz over the last 2 s
    seqs = [int(s["seq"]) for s in samples]  # type: ignore[call-overload]
    assert seqs == sorted(set(seqs))


def test_survives_clients_that_never_read(console: Console) -> None:
    stalled = []
    try:
        for _ in range(4):
            s = socket.socket()
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            s.connect(("127.0.0.1", console.ready["port"]))
            s.sendall(b"GET /api/stream HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
            stalled.append(s)
        half = socket.create_connection(("127.0.0.1", console.ready["port"]))
        half.sendall(b"POST /api/mode HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: 100\r\n\r\n{")
        stalled.append(half)
        a = console.state()
        # 5 s of the loop's own time: long enough for the streams to fill the sockets'
        # buffers; the state keeps answering meanwhile (each request within the client's
        # 30 s liveness timeout) and the loop runs on
        b = console.wait_state(lambda s: s["t"] - a["t"] > 5.0, timeout=60.0)
        assert b["t"] - a["t"] > 5.0
        assert console.post("/api/deadband", {"mm": 0.0}).status_code == 200
        with httpx.stream("GET", console.base + "/api/stream", timeout=5.0) as r:
            for line in r.iter_lines():
                if line.startswith("data: "):
                    break
    finally:
        for s in stalled:
            s.close()


def test_a_foreign_host_name_is_refused(console: Console) -> None:
    # DNS rebinding: another site's name resolving to 127.0.0.1
    r = console.get("/api/state", headers={"Host": "evil.example"})
    assert r.status_code == 400
    r = console.post("/api/mode", {"mode": "off"}, headers={"Host": "evil.example"})
    assert r.status_code == 400
    assert console.state()["mode"] == "auto"
    assert console.get("/api/state", headers={"Host": "localhost"}).status_code == 200


def test_non_loopback_bind_needs_allow_remote(tmp_path: object) -> None:
    p = subprocess.run(
        [sys.executable, "-m", "guidectl.cli.main", "console", "--bind", "0.0.0.0"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert p.returncode == 2
    assert "--allow-remote" in p.stderr
    assert p.stdout == ""


def test_control_stays_reachable_under_hundreds_of_hostile_connections(console: Console) -> None:
    """250 hostile connections without a token: streams that never read (past the stream
    cap: refused with 503) and slowloris clients that never finish their headers (dropped
    after the header deadline). Meanwhile /api/state keeps answering: between consecutive
    answers the loop's own time moves by less than 1 s at p99 (a blocked server shows as a
    gap there, whatever the machine's load), and within 2 s of loop time after they close."""
    from guidectl.console.server import MAX_STREAMS

    hostile: list[socket.socket] = []
    try:
        for i in range(250):
            s = socket.socket()
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            s.connect(("127.0.0.1", console.ready["port"]))
            if i % 2:
                s.sendall(b"GET /api/stream HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
            else:
                s.sendall(b"GET /api/state HTTP/1.1\r\nHost: 12")  # and never the rest
            hostile.append(s)
        with httpx.stream("GET", console.base + "/api/stream", timeout=30.0) as r:
            assert r.status_code == 503  # the cap: the stalled streams hold all 16
        assert MAX_STREAMS < 125
        t = [console.state()["t"]]
        while t[-1] - t[0] < 8.0:  # 8 s of loop time under the attack
            t.append(console.state()["t"])
        gaps = sorted(b - a for a, b in itertools.pairwise(t))
        assert gaps[int(0.99 * (len(gaps) - 1))] < 1.0, gaps[-5:]
        # the keys work meanwhile
        assert console.post("/api/mode", {"mode": "auto"}).status_code == 200
        # the slowloris connections were dropped by the server (their headers never came)
        dropped = 0
        for s in hostile[::2]:
            s.settimeout(0.05)
            try:
                dropped += s.recv(1) == b""
            except (TimeoutError, ConnectionResetError):
                dropped += 0
        assert dropped == len(hostile[::2]), dropped
    finally:
        for s in hostile:
            s.close()
    a = console.state()["t"]
    b = console.wait_state(lambda st: st["t"] > a, timeout=30.0)["t"]
    assert b - a < 2.0
    # a stream is granted again once the stalled ones are gone
    deadline = time.monotonic() + 30.0
    while True:
        with httpx.stream("GET", console.base + "/api/stream", timeout=30.0) as r:
            if r.status_code == 200:
                break
        assert time.monotonic() < deadline, "the stream cap never freed"  # liveness
        time.sleep(0.2)


def test_a_keep_alive_connection_that_trickles_its_next_request_is_dropped(
    console: Console,
) -> None:
    """The header deadline holds for every request of a connection, not only its first:
    one quick request, then the next one's headers never finished -> closed by the server
    (uvicorn's own keep-alive timer is cancelled by any byte that arrives)."""
    from guidectl.console.server import HEADER_TIMEOUT

    s = socket.create_connection(("127.0.0.1", console.ready["port"]))
    try:
        s.sendall(b"GET /api/state HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        s.settimeout(30.0)
        first = s.recv(65536)
        assert first.startswith(b"HTTP/1.1 200"), first[:80]
        s.sendall(b"GET /api/state HTTP/1.1\r\n")
        deadline = time.monotonic() + 10 * HEADER_TIMEOUT
        closed = False
        while not closed and time.monotonic() < deadline:  # liveness: 10x the deadline
            s.sendall(b"X")  # a byte now and then, as a slowloris client does
            s.settimeout(1.0)
            try:
                while s.recv(65536):  # the rest of anything it sent, then the end
                    pass
                closed = True
            except TimeoutError:
                continue
            except (ConnectionResetError, BrokenPipeError):
                closed = True
        assert closed, "the connection was never closed"
    except BrokenPipeError:
        pass  # closed while we were sending: what the test wants
    finally:
        s.close()
