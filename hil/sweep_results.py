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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import control
import numpy as np
from numpy.typing import NDArray

from guidectl.atomicio import Opener, atomic_open, atomic_write_text
from guidectl.errors import ConfigError, ExperimentError

__all__ = ["POINT_COLUMNS", "ResultWriter", "SweepResult", "json_safe"]

log = logging.getLogger(__name__)

FORMAT = "hil-sweep/1"
JSON_NAME = "sweep.json"
CSV_NAME = "points.csv"
PLOT_NAME = "bode.png"

POINT_COLUMNS: tuple[str, ...] = (
    "index",
    "wT1",
    "freq_hz",
    "omega_rad_s",
    "mag",
    "phase_deg",
    "theory_mag",
    "theory_phase_deg",
    "theory1_mag",
    "theory1_phase_deg",
    "err_db",
    "err_deg",
    "mag_err_db",
    "phase_err_deg",
    "coherence",
    "thd",
    "thd_in",
    "amplitude_m",
    "input_amp_m",
    "output_amp_m",
    "cycles",
    "samples",
    "settle_s",
    "settled",
    "attempts",
    "speed_m_s",
    "tension_N",
    "T1_s",
    "rel_mag",
    "rel_phase_deg",
    "linearity_db",
    "linearity_deg",
    "linearity_err_db",
    "linearity_err_deg",
    "S_mag",
    "S_phase_deg",
    "T_mag",
    "T_phase_deg",
    "theory_S_mag",
    "theory_S_phase_deg",
    "theory_T_mag",
    "theory_T_phase_deg",
    "t_start_s",
    "notes",
)
"""Columns of ``points.csv`` (experiment-specific ones are empty where they do not apply)."""


def json_safe(obj: Any) -> Any:
    """``obj`` with numpy scalars made plain and non-finite floats made ``None``."""
    if isinstance(obj, Mapping):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return [json_safe(v) for v in obj.tolist()]
    if isinstance(obj, bool | np.bool_):
        return bool(obj)
    if isinstance(obj, int | np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        v = float(obj)
        return v if math.isfinite(v) else None
    if obj is None or isinstance(obj, str):
        return obj
    return str(obj)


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
            doc = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            raise ExperimentError(f"{path}: cannot read the stored sweep ({exc})") from exc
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
            If ``out`` holds no sweep.
        """
        doc = ResultWriter.load(out)
        if doc is None:
            raise ExperimentError(f"{out}: no {JSON_NAME} here")
        return cls(doc["header"], list(doc.get("points", [])), doc.get("status", "?"), Path(out))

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
            if self.experiment == "closed-loop":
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
        from guidectl.plots import BodeCurve, BodePoints, bode_figure
        from hil.theory import WebParameters, web_response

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
        if self.experiment == "closed-loop":
            curve = h.get("prediction_curve") or {}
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
            title = f"{title}\n{where}"
            return bode_figure(
                curves, path, title=title, xlabel="frequency (Hz)", points=pts, opener=opener
            )
        th = h.get("theory", {})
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
        eqs = {"fixed-roller": ("4.2.7", "3.2.3"), "steering-guide": ("4.4.4", "3.3.4")}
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
        if self.experiment == "steering-guide":
            kc = th.get("Kc_L_over_L1")
            desc += "" if kc is None else f", Kc L/L1 = {float(kc):.3g}"
        return bode_figure(
            curves, path, title=f"{title}\n{desc}; {where}", points=pts, opener=opener
        )
