"""The console's pipe between its two processes, on real OS pipes: the writer never
waits, a sample is dropped when the pipe is full, must-arrive messages keep their order."""

from __future__ import annotations

import os
import time

import pytest

from guidectl.console.channel import MAX_MESSAGE, Inlet, Outlet, encode
from guidectl.console.rules import BadValueError, Command, ConsoleRules


def _pipe() -> tuple[Inlet, Outlet]:
    r, w = os.pipe()
    return Inlet(r), Outlet(w)


def _fill(out: Outlet) -> int:
    """Offer samples until the pipe is full; how many went."""
    n = 0
    while out.offer({"k": "s", "s": {"seq": n, "pad": "x" * 500}}):
        n += 1
        assert n < 100_000
    return n


def test_a_full_pipe_drops_samples_without_waiting() -> None:
    inlet, out = _pipe()
    try:
        sent = _fill(out)
        assert sent > 10
        t = time.perf_counter()
        for _ in range(1000):
            assert not out.offer({"k": "s", "s": {"seq": -1, "pad": "x" * 500}})
        # a blocking write would never return (nobody reads); a refusal that waited even
        # 10 ms for room would take 10 s here, against ~10 ms for 1000 immediate ones
        assert time.perf_counter() - t < 10.0  # liveness: 1000x the expected time
        assert out.dropped == 1001  # the one that did not fit, then these
        got: list[dict[str, object]] = []
        while len(got) < sent:
            got += inlet.read()
        assert [m["s"]["seq"] for m in got] == list(range(sent))  # type: ignore[index]
    finally:
        out.close()
        inlet.close()


def test_must_arrive_messages_wait_in_order_and_samples_do_not_jump_them() -> None:
    inlet, out = _pipe()
    try:
        sent = _fill(out)
        for i in range(5):
            out.send({"k": "r", "id": i, "ok": True, "pad": "x" * 500})  # kept: it is full
        assert len(out.backlog) == 5
        # a sample does not overtake the replies
        assert not out.offer({"k": "s", "s": {"seq": "late", "pad": "x" * 500}})
        got: list[dict[str, object]] = []
        while len(got) < sent:
            got += inlet.read()
        assert out.flush() and not out.backlog
        assert out.offer({"k": "s", "s": {"seq": "after"}})
        while len(got) < sent + 6:
            got += inlet.read()
        tail = got[sent:]
        assert [m.get("id") for m in tail[:5]] == [0, 1, 2, 3, 4]
        assert tail[5]["s"] == {"seq": "after"}
    finally:
        out.close()
        inlet.close()


def test_backlog_is_bounded() -> None:
    inlet, out = _pipe()
    out.backlog_max = 10
    try:
        _fill(out)
        for i in range(25):
            out.send({"k": "e", "e": {"i": i}, "pad": "x" * 500})
        assert len(out.backlog) == 10 and out.lost == 15
    finally:
        out.close()
        inlet.close()


def test_reader_gone_and_writer_gone() -> None:
    inlet, out = _pipe()
    out.send({"k": "m"})
    out.close()
    assert inlet.read() == [{"k": "m"}]
    assert inlet.read() == [] and inlet.eof
    inlet.close()
    inlet, out = _pipe()
    inlet.close()
    assert not out.offer({"k": "s", "s": {}})  # EPIPE: closed, not raised
    out.send({"k": "end"})
    assert out.closed
    out.close()


def test_messages_are_one_atomic_write() -> None:
    assert encode({"v": float("nan"), "w": [float("inf")]}) == b'{"v":null,"w":[null]}\n'
    with pytest.raises(ValueError, match="bytes"):
        encode({"pad": "x" * MAX_MESSAGE})
    inlet, out = _pipe()
    try:  # too long for one write: not sent, not raised (the loop's thread goes on)
        assert not out.offer({"pad": "x" * MAX_MESSAGE})
        out.send({"pad": "x" * MAX_MESSAGE})
        assert out.lost == 2 and not out.backlog
    finally:
        out.close()
        inlet.close()


def test_a_partial_line_waits_for_its_end() -> None:
    r, w = os.pipe()
    inlet = Inlet(r)
    try:
        os.write(w, b'{"k": "c", "id": 1}\n{"k": "c", ')
        assert inlet.read() == [{"k": "c", "id": 1}]
        os.write(w, b'"id": 2}\nnot json\n')
        assert inlet.read() == [{"k": "c", "id": 2}]  # the bad line is logged, skipped
    finally:
        os.close(w)
        inlet.close()


def test_rules_round_trip_and_check() -> None:
    rules = ConsoleRules(
        {"guide_point_mm": 5.0, "jog_mm_s": 10.0, "deadband_mm": 2.0}, ("a", "b"), False
    )
    again = ConsoleRules.from_dict(rules.to_dict())
    assert again == rules
    assert again.validate(Command.GUIDE_POINT, 1.5) == pytest.approx(1.5e-3)
    assert again.validate("mode", "manual") == "manual"
    with pytest.raises(BadValueError, match="unknown command 'turbo'"):
        again.validate("turbo", 1)
    with pytest.raises(BadValueError, match="without a cycle log"):
        again.validate(Command.RECORD, True)
    with pytest.raises(BadValueError, match="controller must be one of a, b"):
        again.validate(Command.CONTROLLER, "c")


def test_a_number_of_hundreds_of_digits_is_a_bad_value_not_an_overflow() -> None:
    rules = ConsoleRules(
        {"guide_point_mm": 5.0, "jog_mm_s": 10.0, "deadband_mm": 2.0}, ("a", "b"), False
    )
    with pytest.raises(BadValueError, match="402 digits"):
        rules.validate(Command.GUIDE_POINT, 10**401)
    with pytest.raises(BadValueError, match="must lie in"):
        rules.validate(Command.DEADBAND, 10**300)


def test_a_bench_request_names_its_scenarios_in_a_list() -> None:
    from pathlib import Path

    from guidectl.console.experiments import bench_args

    library = {"splice": Path("/x/splice.toml"), "speed-ramp": Path("/x/speed-ramp.toml")}
    assert bench_args({"scenarios": ["splice"]}, library)[:2] == ["bench", "/x/splice.toml"]
    for bad in ("splice", [], ["splice", "splice"], ["nope"], {"a": 1}):
        with pytest.raises(BadValueError, match="scenario"):
            bench_args({"scenarios": bad}, library)
