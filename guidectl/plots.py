"""Matplotlib figures shared by the command-line tools (Agg backend, no display)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from numpy.typing import NDArray  # noqa: E402

from guidectl.atomicio import Opener, atomic_open, check_output_path  # noqa: E402
from guidectl.errors import ConfigError, OutputPathError  # noqa: E402


def save_figure(fig: Figure, path: str | Path, *, dpi: int = 110, opener: Opener = open) -> Path:
    """Save ``fig`` as a PNG atomically and close it: the file is complete or absent.

    Parameters
    ----------
    fig : matplotlib.figure.Figure
        The figure (closed afterwards, also on failure).
    path : str or Path
        The PNG to write (its folder is created).
    dpi : int
        Resolution.
    opener : callable
        Opens the temporary file (see :func:`guidectl.atomicio.atomic_open`).

    Raises
    ------
    ConfigError
        If the name does not end in ``.png`` (the figure is a PNG whatever it is called).
    OutputPathError
        If the path is a device node, a FIFO, a symlink or a directory.
    OSError
        If the file cannot be written (a full disk: no 0-byte or partial PNG is left).
    """
    target = Path(path)
    try:
        check_output_path(target)  # a device node or a FIFO says so, whatever its name
    except OutputPathError:
        plt.close(fig)
        raise
    if target.suffix.lower() != ".png":
        plt.close(fig)
        raise ConfigError(f"{target}: a plot is written as PNG; name it *.png")
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        with atomic_open(target, "wb", opener=opener) as fh:
            fig.savefig(fh, dpi=dpi, format="png")
    finally:
        plt.close(fig)
    return target

__all__ = ["BodeCurve", "BodePoints", "bode_figure", "save_figure"]


@dataclass
class BodeCurve:
    """A continuous frequency response to draw as a line."""

    x: NDArray[np.float64]
    response: NDArray[np.complex128]
    label: str
    style: str = "-"


@dataclass
class BodePoints:
    """Measured points to draw as markers (optionally with error bars)."""

    x: NDArray[np.float64]
    response: NDArray[np.complex128]
    label: str
    mag_err_db: NDArray[np.float64] | None = field(default=None)
    marker: str = "o"


def bode_figure(
    curves: Sequence[BodeCurve],
    out: str | Path,
    *,
    title: str = "",
    xlabel: str = r"$\omega T_1$",
    points: Sequence[BodePoints] = (),
    opener: Opener = open,
) -> Path:
    """Draw amplitude ratio (dB) and phase (deg) against ``x`` on log axes and save a PNG.

    Parameters
    ----------
    curves : sequence of BodeCurve
        Lines (theory).
    out : str or Path
        PNG path to write.
    title, xlabel : str
        Labels.
    points : sequence of BodePoints
        Markers (measurements).
    opener : callable
        Opens the temporary PNG (see :func:`save_figure`); for tests of a failing disk.

    Returns
    -------
    Path
        The written file.
    """
    fig, (ax_m, ax_p) = plt.subplots(2, 1, sharex=True, figsize=(7, 6.5))
    for c in curves:
        ax_m.semilogx(c.x, 20 * np.log10(np.abs(c.response)), c.style, label=c.label)
        ax_p.semilogx(c.x, np.degrees(np.unwrap(np.angle(c.response))), c.style, label=c.label)
    for p in points:
        mag = 20 * np.log10(np.abs(p.response))
        if p.mag_err_db is not None:
            ax_m.errorbar(p.x, mag, yerr=p.mag_err_db, fmt=p.marker, label=p.label, ms=5)
        else:
            ax_m.semilogx(p.x, mag, p.marker, label=p.label, ms=5)
        ax_p.semilogx(p.x, np.degrees(np.angle(p.response)), p.marker, label=p.label, ms=5)
    ax_m.set_xscale("log")
    ax_m.set_ylabel("amplitude ratio (dB)")
    ax_p.set_ylabel("phase (deg)")
    ax_p.set_xlabel(xlabel)
    for ax in (ax_m, ax_p):
        ax.grid(True, which="both", alpha=0.3)
    ax_m.legend(fontsize=8)
    if title:
        ax_m.set_title(title)
    fig.tight_layout()
    return save_figure(fig, out, dpi=110, opener=opener)
