"""The ``guidectl web`` command line."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from guidectl.cli.main import main


def test_web_bode_json_and_png(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "bode.png"
    assert (
        main(
            [
                "web",
                "bode",
                "--KL",
                "10",
                "--L-over-L1",
                "3.47",
                "--out",
                str(out),
                "--json",
                "--points",
                "20",
            ]
        )
        == 0
    )
    data = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert data["static_steering_factor"] == pytest.approx(3.12, abs=0.01)
    assert len(data["points"]) == 20
    first = data["points"][0]
    assert first["first"]["mag_db"] == pytest.approx(20 * __import__("math").log10(3.47), abs=0.01)
    assert out.stat().st_size > 10_000


def test_web_static_table(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["web", "static", "--KL", "1", "--json"]) == 0
    row = json.loads(capsys.readouterr().out)["rows"][0]
    assert row["Kc"] == pytest.approx(0.6774, abs=1e-4)


def test_bad_input_is_one_clear_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["web", "static", "--KL", "-1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: KL must be finite and > 0")
    assert "Traceback" not in err


@pytest.mark.parametrize(
    "argv",
    [
        ["web", "bode", "--KL", "1e308", "--L-over-L1", "2"],
        ["web", "static", "--KL", "1e5"],
        ["web", "static", "--KL", "1e5", "--json"],
    ],
)
def test_a_kl_where_the_functions_overflow_is_one_line_not_nan(
    argv: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(argv) == 2
    out, err = capsys.readouterr()
    assert err.startswith("error: --KL ") and "not finite" in err and len(err.splitlines()) == 1
    assert "nan" not in out and "Traceback" not in err
