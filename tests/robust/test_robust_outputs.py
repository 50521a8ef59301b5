"""Output paths replace only what they should: a regular file or a new path. A device node,
a FIFO, a socket, a directory or a symbolic link is refused with one line, and left as it was
(``guidectl design --plot /dev/null`` run as root replaced the machine's /dev/null)."""

from __future__ import annotations

import os
import socket
import stat
from collections.abc import Callable
from pathlib import Path

import pytest

from guidectl.atomicio import atomic_write_text, check_output_path
from guidectl.cli.main import main
from guidectl.errors import ConfigError, OutputPathError


def _fifo(d: Path) -> Path:
    p = d / "fifo.png"
    os.mkfifo(p)
    return p


def _symlink(d: Path) -> Path:
    (d / "real.png").write_bytes(b"keep")
    p = d / "link.png"
    p.symlink_to(d / "real.png")
    return p


def _directory(d: Path) -> Path:
    p = d / "dir.png"
    p.mkdir()
    return p


def _socket(d: Path) -> Path:
    p = d / "sock.png"
    s = socket.socket(socket.AF_UNIX)
    s.bind(str(p))
    s.close()
    return p


def _char_device(d: Path) -> Path:
    p = d / "null.png"
    try:  # a private /dev/null (1, 3): root may make one; the test never touches the real one
        os.mknod(p, stat.S_IFCHR | 0o666, os.makedev(1, 3))
    except PermissionError:
        pytest.skip("making a device node needs root")
    return p


KINDS: dict[str, Callable[[Path], Path]] = {
    "a FIFO": _fifo,
    "a symbolic link": _symlink,
    "a directory": _directory,
    "a socket": _socket,
    "a device node": _char_device,
}


def _snapshot(p: Path) -> tuple[int, int, int]:
    st = os.lstat(p)
    return st.st_mode, st.st_ino, st.st_rdev


@pytest.mark.parametrize("kind", list(KINDS))
def test_the_atomic_writer_refuses_what_is_no_regular_file(tmp_path: Path, kind: str) -> None:
    p = KINDS[kind](tmp_path)
    before = _snapshot(p)
    with pytest.raises(OutputPathError, match=kind.split()[-1]) as err:
        atomic_write_text(p, "x")
    assert isinstance(err.value, OSError) and str(p) in str(err.value)
    assert _snapshot(p) == before  # the node itself, not replaced
    assert not [q for q in tmp_path.iterdir() if q.name.endswith(".tmp")]


@pytest.mark.parametrize("kind", list(KINDS))
def test_the_cli_refuses_them_with_one_line(
    tmp_path: Path, kind: str, capsys: pytest.CaptureFixture[str]
) -> None:
    p = KINDS[kind](tmp_path)
    before = _snapshot(p)
    rc = main(["web", "bode", "--KL", "2", "--L-over-L1", "2", "--out", str(p)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc != 0 and len(err) == 1, err
    assert err[0].startswith("error: ") and str(p) in err[0] and "regular file" in err[0]
    assert _snapshot(p) == before


def test_a_symlink_is_followed_only_when_asked(tmp_path: Path) -> None:
    link = _symlink(tmp_path)
    assert check_output_path(link, follow_symlinks=True) == (tmp_path / "real.png").resolve()
    new = tmp_path / "new.png"
    assert check_output_path(new) == new and check_output_path(tmp_path / "real.png")
    assert check_output_path(tmp_path / "no" / "such" / "dir.png")  # the writer makes folders


def test_a_plot_not_named_png_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "x.svgx"
    rc = main(["web", "bode", "--KL", "2", "--L-over-L1", "2", "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc != 0 and len(err) == 1 and "*.png" in err[0], err
    assert not out.exists()
    import matplotlib.pyplot as plt

    from guidectl.plots import save_figure

    with pytest.raises(ConfigError, match="png"):
        save_figure(plt.figure(), tmp_path / "y.svg")
