"""Sweep results: written point by point, read back as :class:`SweepResult` objects.

A result directory holds

* ``sweep.json`` -- ``{"format", "header", "status", "points", "history"}``: the run's
  header (experiment, rig, web, measured speed and tension, KL, theory parameters,
  settings, frequency list), every finished point, the status (``running``,
  ``complete``, ``interrupted``, ``aborted: ...``) and one history entry per
  (resumed) run (with the writer's process id, so that a ``running`` entry whose
  process is gone reads back as ``stale``). It is rewritten atomically (temporary
  file + fsync + rename) after every point, so a killed sweep or a full disk leaves
  a complete file with every finished point;
* ``points.csv`` -- the same points, one row each (``# key: value`` header lines
  first), rewritten atomically from the JSON's points *after* the JSON: it is never
  ahead of the JSON, and a resume rewrites it from the JSON, so the two agree and a
  resumed sweep neither loses nor duplicates a point;
* ``bode.png`` -- measured points over the theory curves (:meth:`SweepResult.plot`).

:class:`ResultWriter` is the runner's subscriber that writes them;
:class:`SweepResult` is what :func:`hil.experiments.sweep` returns and :meth:`SweepResult.load`
reads back (python-control style: it unpacks as ``mag, phase, omega`` and converts
with :meth:`~SweepResult.to_frd`).
"""

from __future__ import annotations

import csv
import datetime as dt
import json
import logging
import math
import os
import socket
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path
from typing import Any

import control
import numpy as np
from numpy.typing import NDArray

from guidectl.atomicio import Opener, atomic_open, atomic_write_text
from guidectl.errors import ConfigError, ExperimentError, StoredSweepError
from guidectl.inputs import load_json
from guidectl.jsonsafe import json_safe
from hil.kinds import Experiment

__all__ = ["POINT_COLUMNS", "ResultWriter", "SweepPoint", "SweepResult", "json_safe"]

log = logging.getLogger(__name__)

FORMAT = "hil-sweep/1"
JSON_NAME = "sweep.json"
CSV_NAME = "points.csv"
PLOT_NAME = "bode.png"


@dataclass(frozen=True, kw_only=True)
class SweepPoint:
    """One measured point of a sweep: the schema of ``points.csv`` and of ``sweep.json``.

    Every field is a column of ``points.csv``, in this order
    (:data:`POINT_COLUMNS`); a point's record in ``sweep.json`` is :meth:`to_record`
    (the fields that apply, JSON-safe). Fields that only one experiment measures are
    ``None`` (an empty cell) for the others. SI units; phases in degrees.

    Attributes
    ----------
    index : int
        Position in the sweep's frequency list.
    wT1, freq_hz, omega_rad_s : float
        The point's ``omega T1`` (with the measured ``T1``), Hz, rad/s.
    wT1_requested, hz_requested : float, optional
        What the frequency list asked for (one of them).
    mag, phase_deg : float
        The measured response (web sweeps ``Y_L/Y_0`` or ``Y_L/Z``; closed loop ``L``).
    theory_mag, theory_phase_deg : float
        The theory at the point (second order; closed loop: the design's prediction).
    theory1_mag, theory1_phase_deg : float, optional
        First-order theory (web sweeps).
    err_db, err_deg : float
        Measured minus theory.
    mag_err_db, phase_err_deg, coherence : float
        Noise figures of the response (:class:`hil.frequency_response.Ratio`).
    thd, thd_in : float
        Harmonic distortion, worst of input and output / the input's.
    amplitude_m, input_amp_m, output_amp_m : float
        Excitation amplitude (closed loop: the guide point's), fitted input and output
        amplitudes.
    noise_in_m, noise_out_m : float, optional
        Residual noise of the input and output fits (web sweeps).
    cycles, samples, attempts : int
        Integrated cycles, samples in the window, measurements made.
    lost_samples : int, optional
        Rig cycles missing from the window (web sweeps).
    settle_s : float
        Settling time before the window.
    settled : bool
        Whether the window's two halves agreed.
    halves_differ : float, optional
        Their relative difference (web sweeps).
    speed_m_s, tension_N, T1_s : float
        The web during the window.
    KL : float, optional
        ``K L`` at the measured speed and tension (web sweeps).
    exciter : str, optional
        ``"fixed Hz"`` or ``"rig-locked wT1"`` (web sweeps).
    rel_mag, rel_phase_deg : float, optional
        Steering guide: ``(Y_L - Z)/Z``, what the roller-mounted head saw (Eq. 4.7.1).
    linearity_amplitude_m, linearity_db, linearity_deg, linearity_err_db, linearity_err_deg
        The linearity repeat (``SweepSettings.linearity``): its amplitude, the change of
        the response and the noise of that change.
    S_*, T_*, theory_S_*, theory_T_*, S_err_*, T_err_*, S_coherence, T_coherence
        Closed loop: sensitivity and complementary sensitivity, measured and predicted.
    C_*, theory_C_*, P_*, theory_P_*, u_per_r
        Closed loop: compensator ``U/E`` and plant ``Y/U``, measured and predicted, and
        the command amplitude per guide-point amplitude.
    t_start_s : float
        Rig time at the start of the point.
    notes : list of str
        What the measurement had to do (re-levelled, re-locked, ...).
    """

    index: int
    wT1: float
    wT1_requested: float | None = None
    hz_requested: float | None = None
    freq_hz: float
    omega_rad_s: float
    mag: float
    phase_deg: float
    theory_mag: float
    theory_phase_deg: float
    theory1_mag: float | None = None
    theory1_phase_deg: float | None = None
    err_db: float
    err_deg: float
    mag_err_db: float
    phase_err_deg: float
    coherence: float
    thd: float
    thd_in: float
    amplitude_m: float
    input_amp_m: float
    output_amp_m: float
    noise_in_m: float | None = None
    noise_out_m: float | None = None
    cycles: int
    samples: int
    lost_samples: int | None = None
    settle_s: float
    settled: bool
    halves_differ: float | None = None
    attempts: int
    speed_m_s: float
    tension_N: float
    T1_s: float
    KL: float | None = None
    exciter: str | None = None
    # steering guide
    rel_mag: float | None = None
    rel_phase_deg: float | None = None
    # linearity repeat
    linearity_amplitude_m: float | None = None
    linearity_db: float | None = None
    linearity_deg: float | None = None
    linearity_err_db: float | None = None
    linearity_err_deg: float | None = None
    # closed loop
    S_mag: float | None = None
    S_phase_deg: float | None = None
    T_mag: float | None = None
    T_phase_deg: float | None = None
    theory_S_mag: float | None = None
    theory_S_phase_deg: float | None = None
    theory_T_mag: float | None = None
    theory_T_phase_deg: float | None = None
    S_err_db: float | None = None
    S_err_deg: float | None = None
    T_err_db: float | None = None
    T_err_deg: float | None = None
    S_coherence: float | None = None
    T_coherence: float | None = None
    C_mag: float | None = None
    C_phase_deg: float | None = None
    theory_C_mag: float | None = None
    theory_C_phase_deg: float | None = None
    P_mag: float | None = None
    P_phase_deg: float | None = None
    theory_P_mag: float | None = None
    theory_P_phase_deg: float | None = None
    u_per_r: float | None = None
    t_start_s: float
    notes: list[str] = field(default_factory=list)

    def to_record(self) -> dict[str, Any]:
        """The point's ``sweep.json`` record: every field that applies (not ``None``).

        Non-finite values are stored as ``null`` (:func:`json_safe`).
        """
        rec: dict[str, Any] = json_safe({f.name: getattr(self, f.name) for f in fields(self)})
        # a field that does not apply is left out; a measured non-finite value stays (null)
        return {k: v for k, v in rec.items() if getattr(self, k) is not None}

    @classmethod
    def from_record(cls, record: Mapping[str, Any]) -> SweepPoint:
        """A stored record back as a point (``null`` in a float field: not finite).

        Raises
        ------
        ExperimentError
            If the record lacks a field every point has.
        """
        required = {f.name for f in fields(cls) if f.default is MISSING}
        required -= {f.name for f in fields(cls) if f.default_factory is not MISSING}
        missing = sorted(required - set(record))
        if missing:
            raise ExperimentError(f"a stored sweep point lacks {', '.join(missing)}")
        kw: dict[str, Any] = {}
        for f in fields(cls):
            if f.name in record:
                v = record[f.name]
                kw[f.name] = math.nan if v is None and f.name in required else v
        return cls(**kw)


POINT_COLUMNS: tuple[str, ...] = tuple(f.name for f in fields(SweepPoint))
"""Columns of ``points.csv``: the fields of :class:`SweepPoint` (experiment-specific ones
are empty where they do not apply)."""


_POSITIVE = ("wT1", "freq_hz", "omega_rad_s", "mag")
"""Fields of a stored point that, where present and not null, must be positive numbers."""


def _check_point(point: Mapping[str, Any], where: str) -> None:
    for key in (*_POSITIVE, "phase_deg"):
        v = point.get(key)
        if v is None:
            continue
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise StoredSweepError(f"{where}: {key} must be a number (got {v!r})")
        try:
            v = float(v)
        except OverflowError:  # an integer of hundreds of digits
            raise StoredSweepError(f"{where}: {key} is too large a number") from None
        if key in _POSITIVE and not (math.isfinite(v) and v > 0) and not math.isnan(v):
            raise StoredSweepError(f"{where}: {key} must be positive (got {v!r})")


def _now() -> str:
    return dt.datetime.now(dt.UTC).isoformat(timespec="seconds")


class ResultWriter:
    """Write a run's header and records to ``out`` as they arrive (a runner subscriber).

    Parameters
    ----------
    out : str or Path
        Result directory (created).
    resume : bool
        Continue the run in ``out``: keep its header and points, append new ones. The
        new header's ``plan`` must equal the stored one.
    columns : sequence of str
        CSV columns.
    opener : callable
        Opens the temporary files (default :func:`open`); tests pass one that fails
        like a full disk.
    """

    def __init__(
        self,
        out: str | Path,
        *,
        resume: bool = False,
        columns: Sequence[str] = POINT_COLUMNS,
        opener: Opener = open,
    ) -> None:
        self.out = Path(out)
        self.resume = resume
        self.columns = tuple(columns)
        self.header: dict[str, Any] = {}
        self.records: list[dict[str, Any]] = []
        self.history: list[dict[str, Any]] = []
        self.status = "new"
        self.opener: Opener = opener
        self.write_failed: OSError | None = None

    @staticmethod
    def load(out: str | Path) -> dict[str, Any] | None:
        """The stored ``sweep.json`` document of ``out``, or ``None`` if there is none.

        Raises
        ------
        ExperimentError
            If the file exists but cannot be read.
        """
        path = Path(out) / JSON_NAME
        if not path.exists():
            return None
        try:
            doc = load_json(path, "stored sweep")
        except (OSError, ValueError) as exc:
            raise StoredSweepError(f"{path}: cannot read the stored sweep ({exc})") from exc
        if not isinstance(doc, dict) or doc.get("format") != FORMAT:
            raise ExperimentError(f"{path}: not a {FORMAT} file")
        if doc.get("status") == "running" and not _writer_alive(doc.get("history") or []):
            doc["status"] = "stale"  # its writer was killed (or the disk filled at the end)
        return doc

    # -- subscriber -------------------------------------------------------------------------
    def start(self, header: Mapping[str, Any]) -> None:
        """Open the run (or re-open the stored one when resuming)."""
        self.out.mkdir(parents=True, exist_ok=True)
        safe: dict[str, Any] = json_safe(dict(header))
        stored = self.load(self.out)
        if self.resume and stored is not None:
            if stored["header"].get("plan") != safe.get("plan"):
                raise ConfigError(
                    f"{self.out}: the stored sweep was planned differently; resume it with the "
                    "same experiment, rig, frequencies and settings (or use another output "
                    "directory)"
                )
            self.header = stored["header"]
            self.records = list(stored.get("points", []))
            self.history = list(stored.get("history", []))
            for h in self.history:
                if h.get("status") == "running":  # its process died without closing it
                    h["status"] = "stale"
        else:
            if stored is not None and stored.get("points"):
                raise ConfigError(
                    f"{self.out} already holds a sweep; resume it (--resume; "
                    "resume=True in Python) or use another output directory"
                )
            self.header = safe
            self.records, self.history = [], []
        self.history.append(
            {
                "started": _now(),
                "status": "running",
                "link": safe.get("link"),
                "pid": os.getpid(),
                "host": socket.gethostname(),
            }
        )
        self.status = "running"
        self._write_json()
        self._write_csv()  # from the JSON's points: never a row the JSON lacks

    def point(self, record: Mapping[str, Any]) -> None:
        """Add one finished record: JSON rewritten, then the CSV (both atomically).

        Raises
        ------
        OSError
            If the JSON cannot be written (e.g. the disk is full): the point is then
            not kept, so memory matches the disk and ``--resume`` measures it again.
        """
        rec = json_safe(dict(record))
        self.records.append(rec)
        try:
            self._write_json()
        except OSError:
            self.records.pop()
            raise
        self._write_csv()

    def stop(self, status: str) -> None:
        """Close the run with ``status``.

        A failing disk is reported (logged once, :attr:`write_failed` set), not raised:
        the files on disk stay the last complete ones, and their ``running`` status reads
        back as ``stale`` once this process has ended.
        """
        self.status = status
        if self.history:
            self.history[-1].update(status=status, stopped=_now())
        try:
            self._write_json()
            self._write_csv()
        except OSError as exc:
            self.write_failed = exc
            log.warning(
                "%s: could not record the final status %r (%s); the files hold every point "
                "saved before",
                self.out,
                status,
                exc.strerror or exc,
            )

    # -- files ------------------------------------------------------------------------------
    def _row(self, rec: Mapping[str, Any]) -> list[str]:
        row = []
        for c in self.columns:
            v = rec.get(c)
            if v is None:
                row.append("")
            elif isinstance(v, list):
                row.append("; ".join(str(x) for x in v))
            elif isinstance(v, float):
                row.append(f"{v:.10g}")
            else:
                row.append(str(v))
        return row

    def _write_csv(self) -> None:
        with atomic_open(self.out / CSV_NAME, "w", newline="", opener=self.opener) as fh:
            for key, value in self.header.items():
                if key != "prediction_curve":
                    fh.write(f"# {key}: {json.dumps(value)}\n")
            w = csv.writer(fh)
            w.writerow(self.columns)
            for rec in self.records:
                w.writerow(self._row(rec))

    def _write_json(self) -> None:
        doc = {
            "format": FORMAT,
            "header": self.header,
            "status": self.status,
            "points": self.records,
            "history": self.history,
        }
        text = json.dumps(doc, indent=1, allow_nan=False)
        atomic_write_text(self.out / JSON_NAME, text, opener=self.opener)


def _writer_alive(history: Sequence[Mapping[str, Any]]) -> bool:
    """Whether the process of the last ``running`` history entry still runs (here)."""
    if not history:
        return False
    last = history[-1]
    pid, host = last.get("pid"), last.get("host")
    if not isinstance(pid, int) or host != socket.gethostname():
        return host is not None and host != socket.gethostname()  # another machine's: unknown
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _arr(points: Sequence[Mapping[str, Any]], key: str) -> NDArray[np.float64]:
    return np.array(
        [math.nan if p.get(key) is None else float(p[key]) for p in points], dtype=float
    )


def _complex(mag: NDArray[np.float64], deg: NDArray[np.float64]) -> NDArray[np.complex128]:
    return np.asarray(mag * np.exp(1j * np.radians(deg)), dtype=np.complex128)


@dataclass
class SweepResult:
    """A measured frequency response and its run description.

    Unpacks like python-control's frequency responses, ``mag, phase, omega = result``
    (phase in rad, omega in rad/s), and converts with :meth:`to_frd`.

    Attributes
    ----------
    header : dict
        Run description (see :mod:`hil.sweep_results`).
    points : list of dict
        One record per measured point, in frequency-list order.
    status : str
        ``complete``, ``interrupted``, ``aborted: ...``; ``stale`` for a run whose
        process ended without closing it (killed, or the disk filled).
    out : Path, optional
        The result directory.
    """

    header: dict[str, Any]
    points: list[dict[str, Any]] = field(default_factory=list)
    status: str = "complete"
    out: Path | None = None

    def __post_init__(self) -> None:
        self.points = sorted(self.points, key=lambda p: p.get("index", 0))

    @classmethod
    def load(cls, out: str | Path) -> SweepResult:
        """Read a result directory.

        Raises
        ------
        ExperimentError
            If ``out`` holds no sweep, or one whose header or points are not what a sweep
            writes (a point's frequency or magnitude not a positive number, names it).
        """
        doc = ResultWriter.load(out)
        if doc is None:
            raise ExperimentError(f"{out}: no {JSON_NAME} here")
        header, points = doc.get("header"), doc.get("points", [])
        where = Path(out) / JSON_NAME
        if not isinstance(header, dict):
            raise StoredSweepError(f"{where}: no header (not a sweep this tool wrote)")
        if not isinstance(points, list) or not all(isinstance(p, dict) for p in points):
            raise StoredSweepError(f"{where}: 'points' must be a list of points")
        for i, point in enumerate(points):
            _check_point(point, f"{where}: point {point.get('index', i)}")
        return cls(header, list(points), doc.get("status", "?"), Path(out))

    def sweep_points(self) -> list[SweepPoint]:
        """The points as typed :class:`SweepPoint` objects.

        Raises
        ------
        ExperimentError
            If a stored point lacks a field every point has.
        """
        return [SweepPoint.from_record(p) for p in self.points]

    # -- arrays -----------------------------------------------------------------------------
    @property
    def experiment(self) -> str:
        """``fixed-roller``, ``steering-guide`` or ``closed-loop``."""
        return str(self.header.get("experiment", ""))

    def column(self, key: str) -> NDArray[np.float64]:
        """One numeric field of every point (nan where missing)."""
        return _arr(self.points, key)

    @property
    def wT1(self) -> NDArray[np.float64]:
        """``omega T1`` of each point (with the measured speed)."""
        return self.column("wT1")

    @property
    def freq_hz(self) -> NDArray[np.float64]:
        """Excitation frequency, Hz."""
        return self.column("freq_hz")

    @property
    def omega(self) -> NDArray[np.float64]:
        """Excitation frequency, rad/s."""
        return self.column("omega_rad_s")

    @property
    def response(self) -> NDArray[np.complex128]:
        """Measured complex response (the loop gain for ``closed-loop``)."""
        return _complex(self.column("mag"), self.column("phase_deg"))

    @property
    def theory(self) -> NDArray[np.complex128]:
        """Theory (second order / design prediction) at each point."""
        return _complex(self.column("theory_mag"), self.column("theory_phase_deg"))

    @property
    def magnitude(self) -> NDArray[np.float64]:
        """``|H|``."""
        return self.column("mag")

    @property
    def phase(self) -> NDArray[np.float64]:
        """``arg H``, rad."""
        return np.radians(self.column("phase_deg"))

    def errors(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Measured minus theory: ``(dB, degrees)`` per point."""
        return self.column("err_db"), self.column("err_deg")

    def __iter__(self) -> Iterator[NDArray[np.float64]]:
        return iter((self.magnitude, self.phase, self.omega))

    def __len__(self) -> int:
        return len(self.points)

    def to_frd(self, which: str = "measured") -> control.FrequencyResponseData:
        """The points as a :class:`control.FrequencyResponseData`.

        Parameters
        ----------
        which : {"measured", "theory", "S", "T"}
            Measured response (loop gain in closed loop), the theory at the same
            frequencies, or the measured sensitivity / complementary sensitivity.
        """
        if which == "measured":
            H = self.response
        elif which == "theory":
            H = self.theory
        elif which in ("S", "T"):
            H = _complex(self.column(f"{which}_mag"), self.column(f"{which}_phase_deg"))
        else:
            raise ConfigError(f"to_frd: which must be measured, theory, S or T (got {which!r})")
        order = np.argsort(self.omega)
        return control.FrequencyResponseData(H[order], self.omega[order], name=self.experiment)

    def summary(self) -> dict[str, Any]:
        """The ``hil sweep --json`` line: points, the rig's (true) values, the directory."""
        keys = (
            "wT1",
            "freq_hz",
            "mag",
            "phase_deg",
            "theory_mag",
            "theory_phase_deg",
            "thd",
            "coherence",
            "err_db",
            "err_deg",
            "mag_err_db",
            "phase_err_deg",
            "amplitude_m",
            "cycles",
        )
        extra = ("S_mag", "S_phase_deg", "T_mag", "T_phase_deg")
        pts = []
        for p in self.points:
            d = {k: p.get(k) for k in keys}
            if self.experiment == Experiment.CLOSED_LOOP:
                d.update({k: p.get(k) for k in extra})
            pts.append(d)
        return json_safe(
            {
                "experiment": self.experiment,
                "status": self.status,
                "points": pts,
                "rig": self.header.get("rig", {}),
                "out": None if self.out is None else str(self.out),
                "plot": None if self.out is None else str(self.out / PLOT_NAME),
            }
        )

    # -- figure -----------------------------------------------------------------------------
    def plot(self, path: str | Path | None = None, *, opener: Opener = open) -> Path:
        """Bode figure: measured points over the theory curves (thesis Figs. 4.7.4, 4.7.7/8).

        Parameters
        ----------
        path : str or Path, optional
            PNG to write (default ``bode.png`` in the result directory).
        opener : callable
            Opens the temporary PNG (the file is written atomically; see
            :func:`guidectl.plots.save_figure`).

        Returns
        -------
        Path
        """
        if path is None:
            if self.out is None:
                raise ConfigError("plot: give a path (this result has no directory)")
            path = self.out / PLOT_NAME
        h = self.header
        title = str(h.get("title", self.experiment))
        rig = h.get("rig", {})
        where = f"{rig.get('name', '?')}" + (
            f" (virtual, {rig.get('fidelity')})" if rig.get("virtual") else ""
        )
        if self.experiment == Experiment.CLOSED_LOOP:
            return self._plot_loop(Path(path), f"{title}\n{where}", opener)
        return self._plot_web(Path(path), title, where, opener)

    def _plot_loop(self, path: Path, title: str, opener: Opener) -> Path:
        """``L, S, T`` measured over the design's predicted curves."""
        from guidectl.plots import BodeCurve, BodePoints, bode_figure

        curve = self.header.get("prediction_curve") or {}
        fhz = np.asarray(curve.get("freq_hz", []), dtype=float)
        curves = []
        for key, style in (("L", "-"), ("S", "--"), ("T", ":")):
            if fhz.size:
                resp = _complex(
                    np.asarray(curve[f"{key}_mag"], dtype=float),
                    np.asarray(curve[f"{key}_phase_deg"], dtype=float),
                )
                curves.append(BodeCurve(fhz, resp, f"{key} predicted (design)", style))
        pts = []
        for key, marker, mk, pk in (
            ("L", "o", "mag", "phase_deg"),
            ("S", "s", "S_mag", "S_phase_deg"),
            ("T", "^", "T_mag", "T_phase_deg"),
        ):
            resp = _complex(self.column(mk), self.column(pk))
            pts.append(BodePoints(self.freq_hz, resp, f"{key} measured", marker=marker))
        return bode_figure(
            curves, path, title=title, xlabel="frequency (Hz)", points=pts, opener=opener
        )

    def _plot_web(self, path: Path, title: str, where: str, opener: Opener) -> Path:
        """The web sweep over the second- and first-order theory (Figs. 4.7.4, 4.7.7/8)."""
        from guidectl.plots import BodeCurve, BodePoints, bode_figure
        from hil.theory import WebParameters, web_response

        th = self.header.get("theory", {})
        params = WebParameters(
            KL=float(th["KL"]),
            T1=float(th["T1_s"]),
            L_over_L1=float(th.get("L_over_L1") or 1.0),
            shear=float(th.get("shear") or 0.0),
        )
        w = self.wT1
        lo = float(np.nanmin(w)) / 2 if w.size else 0.1
        hi = float(np.nanmax(w)) * 2 if w.size else 20.0
        x = np.logspace(np.log10(lo), np.log10(hi), 300)
        omega = x / params.T1
        eqs: dict[str, tuple[str, str]] = {
            Experiment.FIXED_ROLLER: ("4.2.7", "3.2.3"),
            Experiment.STEERING_GUIDE: ("4.4.4", "3.3.4"),
        }
        e2, e1 = eqs.get(self.experiment, ("2nd order", "1st order"))
        curves = [
            BodeCurve(x, web_response(self.experiment, omega, params, 2), f"Eq. {e2} (2nd order)"),
            BodeCurve(
                x, web_response(self.experiment, omega, params, 1), f"Eq. {e1} (1st order)", "--"
            ),
        ]
        pts = [
            BodePoints(
                w,
                self.response,
                "measured",
                mag_err_db=np.nan_to_num(3 * self.column("mag_err_db")),
            )
        ]
        desc = f"KL = {params.KL:.3g}"
        if self.experiment == Experiment.STEERING_GUIDE:
            kc = th.get("Kc_L_over_L1")
            desc += "" if kc is None else f", Kc L/L1 = {float(kc):.3g}"
        return bode_figure(
            curves, path, title=f"{title}\n{desc}; {where}", points=pts, opener=opener
        )
