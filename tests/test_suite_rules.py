"""The suite's own rules, checked over its source (README, "Development").

A test asserts behaviour. Durations are bounded in simulated time, loop time, message
timestamps or CPU time, never against the wall clock of a shared machine; the only wall-clock
bounds allowed are liveness timeouts (at least 10x the expected time, there only to stop a
hang) and lower bounds (a machine under load only makes things slower). Either kind says so on
its line or the comment line above it, ``# liveness: ...`` or ``# lower bound: ...`` (or
``# cpu time: ...`` where CPU time is divided by the wall time it was spent in), so that a
reader and this checker can tell it from a latency target, which belongs in ``benchmarks/``.

The checker reads every test module's syntax tree: a value is *wall-clock* if it comes from
``time.monotonic()``, ``time.perf_counter()``, ``time.time()`` (or their ``_ns`` forms), or is
computed from such a value in the same function (arithmetic passes it on; a call such as
``wait_for(since=t0)`` returns a message, not a time); an ``assert`` that compares one by size
must carry one of the marks.
"""

from __future__ import annotations

import ast
import io
import tokenize
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent
WALL_CLOCKS = frozenset(
    {"monotonic", "perf_counter", "time", "monotonic_ns", "perf_counter_ns", "time_ns"}
)
MARKS = ("# liveness", "# lower bound", "# cpu time")


def _is_clock_call(node: ast.AST) -> bool:
    if not isinstance(node, ast.Call):
        return False
    f = node.func
    return (
        isinstance(f, ast.Attribute)
        and f.attr in WALL_CLOCKS
        and isinstance(f.value, ast.Name)
        and f.value.id == "time"
    )


ARITHMETIC = frozenset({"abs", "max", "min", "round", "float", "int", "sum", "sorted"})


def _uses(node: ast.AST, tainted: set[str]) -> bool:
    """Whether *node* computes with a wall-clock value.

    A call passes one through only if it is arithmetic (``max``, ``abs``...): what
    ``wait_for(..., since=t0)`` returns is a message, not a time.
    """
    if _is_clock_call(node) or (isinstance(node, ast.Name) and node.id in tainted):
        return True
    if isinstance(node, ast.Call) and not (
        isinstance(node.func, ast.Name) and node.func.id in ARITHMETIC
    ):
        return False
    if isinstance(node, ast.ListComp | ast.SetComp | ast.GeneratorExp):
        # the elements carry a clock's value; a filter on one (``if t > t0``) does not
        return _uses(node.elt, tainted) or any(_uses(g.iter, tainted) for g in node.generators)
    return any(_uses(child, tainted) for child in ast.iter_child_nodes(node))


ORDERING = (ast.Lt, ast.LtE, ast.Gt, ast.GtE)


def _bounds(test: ast.AST, tainted: set[str]) -> bool:
    """Whether an assert's test compares a wall-clock value by size (``<``, ``>=``...).

    A comprehension's filter (``any(... for t, s in states if t > t0)``) selects, it does not
    bound, so it is not read.
    """
    if (
        isinstance(test, ast.Compare)
        and any(isinstance(op, ORDERING) for op in test.ops)
        and any(_uses(side, tainted) for side in [test.left, *test.comparators])
    ):
        return True
    if isinstance(test, ast.comprehension):
        return _bounds(test.iter, tainted)
    return any(_bounds(child, tainted) for child in ast.iter_child_nodes(test))


def _targets(node: ast.AST) -> list[str]:
    names: list[str] = []
    targets = node.targets if isinstance(node, ast.Assign) else [node.target]  # type: ignore[attr-defined]
    for t in targets:
        names += [n.id for n in ast.walk(t) if isinstance(n, ast.Name)]
    return names


def wall_clock_asserts(source: str) -> list[int]:
    """Line numbers of the asserts in *source* that bound a wall-clock value without a mark.

    Parameters
    ----------
    source : str
        The text of one Python module.

    Returns
    -------
    list of int
        The offending lines, in order.
    """
    tree = ast.parse(source)
    comments: dict[int, str] = {}
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            comments[tok.start[0]] = tok.string
    bad: list[int] = []
    scopes = [n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef)]
    for fn in scopes:
        tainted: set[str] = set()
        body = sorted((n for n in ast.walk(fn) if isinstance(n, ast.stmt)), key=lambda n: n.lineno)
        for _ in range(2):  # twice: a loop may use a name before the line that taints it
            for stmt in body:
                if not isinstance(stmt, ast.Assign | ast.AugAssign | ast.AnnAssign):
                    continue
                if stmt.value is None:
                    continue
                pairs = [(stmt, stmt.value)]
                if (
                    isinstance(stmt, ast.Assign)
                    and isinstance(stmt.targets[0], ast.Tuple)
                    and isinstance(stmt.value, ast.Tuple)
                    and len(stmt.targets[0].elts) == len(stmt.value.elts)
                ):
                    pairs = list(zip(stmt.targets[0].elts, stmt.value.elts, strict=True))
                for target, value in pairs:
                    if _uses(value, tainted):
                        tainted.update(
                            _targets(target)
                            if isinstance(target, ast.stmt)
                            else [n.id for n in ast.walk(target) if isinstance(n, ast.Name)]
                        )
        for stmt in body:
            if isinstance(stmt, ast.Assert) and _bounds(stmt.test, tainted):
                end = stmt.end_lineno or stmt.lineno
                marked = any(  # on the assert's lines or the comment line just above
                    comments.get(line, "").startswith(MARKS)
                    for line in range(stmt.lineno - 1, end + 1)
                )
                if not marked:
                    bad.append(stmt.lineno)
    return sorted(set(bad))


def test_no_test_bounds_the_wall_clock() -> None:
    found = []
    for path in sorted(TESTS.rglob("*.py")):
        for line in wall_clock_asserts(path.read_text()):
            found.append(f"{path.relative_to(TESTS.parent)}:{line}")
    assert not found, "wall-clock asserts without a liveness/lower-bound mark:\n" + "\n".join(found)


@pytest.mark.parametrize(
    ("source", "expected"),
    [
        ("def f():\n    t = time.monotonic()\n    g()\n    assert time.monotonic() - t < 1\n", [4]),
        (
            "def f():\n    t0 = time.perf_counter()\n    dt = time.perf_counter() - t0\n"
            "    assert dt < 0.1\n",
            [4],
        ),
        ("def f():\n    t = time.monotonic()\n    assert t > 0  # liveness: 100x\n", []),
        ("def f():\n    t = time.process_time()\n    assert time.process_time() - t < 1\n", []),
        ("def f():\n    t = sim.time()\n    assert t < 1\n", []),
        ("def f():\n    t0 = time.time()\n    m = wait_for(since=t0)\n    assert m\n", []),
        (
            "def f():\n    t0, c0 = time.time(), time.thread_time()\n"
            "    assert time.thread_time() - c0 < 1\n    assert max(t0, 1) > 0\n",
            [4],
        ),
        (
            "def f():\n    while True:\n        assert elapsed < 5\n"
            "        elapsed = time.monotonic() - t0\n",
            [3],
        ),
    ],
)
def test_the_checker_finds_wall_clock_bounds(source: str, expected: list[int]) -> None:
    assert wall_clock_asserts(source) == expected
