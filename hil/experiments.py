"""``sweep(...)``: one stepped-sine experiment from start to result, as a plain function.

It picks the rig (a profile; with no real link it starts the virtual rig,
``firmware-sim``, itself), opens the link, writes the results point by point
(:class:`~hil.sweep_results.ResultWriter`), runs the experiment's plan
(:mod:`hil.plans`) with the :class:`~hil.runner.Runner`, and returns a
:class:`~hil.sweep_results.SweepResult` (after drawing ``bode.png``).
"""

from __future__ import annotations

import contextlib
import datetime as dt
import logging
import math
from collections.abc import Iterator, Mapping, Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

from guidectl.atomicio import Opener
from guidectl.design import design_for_profile
from guidectl.errors import ConfigError
from guidectl.link import open_link
from guidectl.link.base import RigLink
from guidectl.protocol.codec import get_codec
from guidectl.rig.profile import RigProfile, load_profile
from guidectl.rig.virtual import VirtualRig
from hil.plans import THESIS_POINTS, Frequency, SweepSettings, closed_loop_plan, web_sweep_plan
from hil.runner import ProgressCallback, Runner
from hil.sweep_results import ResultWriter, SweepResult
from hil.theory import EXPERIMENTS

__all__ = ["DEFAULT_PROFILES", "TITLES", "sweep", "virtual_rig_info"]

log = logging.getLogger(__name__)

DEFAULT_PROFILES: dict[str, str] = {
    "fixed-roller": "shelton1968",
    "steering-guide": "shelton1968-oversteer",
    "closed-loop": "shelton1968",
}
"""The rig each experiment runs on when none is given (the §4.7 set-ups)."""

TITLES: dict[str, str] = {
    "fixed-roller": "Fixed roller, Y_L/Y_0 (cf. Fig. 4.7.4)",
    "steering-guide": "Steering guide, Y_L/Z (cf. Figs. 4.7.7, 4.7.8)",
    "closed-loop": "Guide loop: loop gain L, sensitivity S, compl. sensitivity T",
}

RX_BUFFER = 16384
"""Receive buffer of the sweep's link, messages (an 80 ms lockstep step is ~500)."""


MAX_POINTS = 100
"""Most frequencies in one sweep."""

MIN_FREQUENCY = 0.01
"""Lowest omega T1 and lowest frequency in Hz (one cycle at 0.01 Hz already lasts 100 s)."""


def _frequencies(points: Sequence[float] | None, freqs: Sequence[float] | None) -> list[Frequency]:
    if points is not None and freqs is not None:
        raise ConfigError("give --points (omega T1) or --freqs (Hz), not both")
    if freqs is not None:
        out = [Frequency(hz=float(f)) for f in freqs]
    else:
        out = [Frequency(wT1=float(w)) for w in (THESIS_POINTS if points is None else points)]
    if not out:
        raise ConfigError("the frequency list is empty")
    if len(out) > MAX_POINTS:
        raise ConfigError(
            f"{len(out)} frequencies: at most {MAX_POINTS} per sweep (each point settles and "
            "integrates for seconds; split a longer list into several sweeps)"
        )
    for f in out:
        low = f.hz if f.hz is not None else f.wT1
        if low is not None and math.isfinite(low) and 0 < low < MIN_FREQUENCY:
            key = "--freqs" if f.hz is not None else "--points"
            raise ConfigError(
                f"{key}: {low:g} is below {MIN_FREQUENCY:g}: one excitation cycle would last "
                "longer than the run time a point is allowed"
            )
    # the oscillator's range, as the protocol carries it (ExciterCommand in rig.dbc)
    exciter = get_codec().info("ExciterCommand")
    for f in out:
        key, value, sig = (
            ("--freqs", f.hz, "FrequencyHz") if f.hz is not None else ("--points", f.wT1, "OmegaT1")
        )
        top = exciter.signal(sig).maximum
        if value is not None and top is not None and not 0 < value <= top:
            unit = "Hz" if sig == "FrequencyHz" else "(omega T1)"
            raise ConfigError(f"{key}: {value:g} is beyond the exciter's range (0, {top:g}] {unit}")
    return out


def _version() -> str:
    try:
        return metadata.version("guidectl")
    except metadata.PackageNotFoundError:
        return "unknown"


@contextlib.contextmanager
def _connect(
    profile: RigProfile,
    rig_arg: str,
    link: Mapping[str, Any] | RigLink | None,
    rig_info: Mapping[str, Any] | None,
    clock: str,
    fidelity: str,
    noise: bool,
    disturbance: bool,
    seed: int,
    virtual_link: str,
) -> Iterator[tuple[RigLink, str, dict[str, Any]]]:
    """Open the link (starting the virtual rig if no real one is given)."""
    if link is not None:
        span = profile.entering_span()
        info: dict[str, Any] = {
            "virtual": False,
            "name": profile.rig_name,
            "KL": span.KeL,
            "T1_s": span.T1,
            "L_over_L1": profile.spans_entering / profile.guide().L1,
            "speed_m_s": profile.machine_speed,
            "tension_N": profile.machine_tension,
            "values": "nominal (rig profile)",
        }
        if isinstance(link, RigLink):  # the caller's open link: used, not closed
            info["link"] = link.kind
            info.update(rig_info or {})
            yield link, clock, info
            return
        cfg = dict(link)
        kind = cfg.pop("kind", None)
        if kind is None:
            raise ConfigError("a real rig's link configuration needs a 'kind' (can, serial)")
        cfg.setdefault("rx_buffer_size", RX_BUFFER)
        info["link"] = kind
        info.update(rig_info or {})
        lk = open_link(kind, **cfg)
        try:
            yield lk, "realtime", info
        finally:
            lk.shutdown()
        return
    virtual = {
        "virtual": True,
        "link": virtual_link,
        "clock": clock,
        "fidelity": fidelity,
        "noise": noise,
        "noise_sigma_m": profile.sensors_noise if noise else 0.0,
        "disturbance": disturbance,
        "seed": int(seed),
    }
    if virtual_link in ("inproc", "inproc-codec"):  # the virtual rig in this process
        with _inproc(profile, virtual) as lk:
            yield lk, clock, virtual
        return
    extra = ["--seed", str(int(seed))]
    if not noise:
        extra.append("--no-noise")
    if not disturbance:
        extra.append("--no-disturbance")
    vr = VirtualRig(virtual_link, rig=rig_arg, clock=clock, fidelity=fidelity, extra_args=extra)
    with vr:
        info = {
            "name": vr.info.get("rig", profile.rig_name),
            **virtual,
            **vr.info.get("truth", {}),
            "values": "true values the virtual rig ran with",
        }
        cfg = vr.link_config(rx_buffer_size=RX_BUFFER)
        lk = open_link(cfg.pop("kind"), **cfg)
        try:
            yield lk, clock, info
        finally:
            lk.shutdown()


@contextlib.contextmanager
def _inproc(profile: RigProfile, virtual: dict[str, Any]) -> Iterator[RigLink]:
    """The virtual rig in this process (``virtual``: the header's block, completed with
    the rig's name and true values)."""
    if virtual["clock"] != "lockstep":
        raise ConfigError(f"--virtual-link {virtual['link']} runs in lockstep only")
    from firmware_sim.inproc import open_inproc_rig

    with open_inproc_rig(
        profile,
        seed=virtual["seed"],
        fidelity=virtual["fidelity"],
        noise=virtual["noise"],
        disturbances=virtual["disturbance"],
        kind=virtual["link"],
    ) as ip:
        virtual.update(name=profile.rig_name, **ip.plant.truth())
        virtual["values"] = "true values the virtual rig ran with"
        yield ip.link


def virtual_rig_info(rig: VirtualRig, *, noise: bool, fidelity: str) -> dict[str, Any]:
    """The ``rig`` block of a sweep header for a :class:`VirtualRig` the caller started.

    Parameters
    ----------
    rig : VirtualRig
        A started virtual rig.
    noise : bool
        Whether it adds sensor noise.
    fidelity : str
        Its web model.

    Returns
    -------
    dict
        For ``sweep(..., link=open_link, rig_info=...)``.
    """
    return {
        "virtual": True,
        "name": rig.info.get("rig"),
        "clock": rig.info.get("clock"),
        "fidelity": fidelity,
        "noise": noise,
        **rig.info.get("truth", {}),
        "values": "true values the virtual rig ran with",
    }


def sweep(
    experiment: str,
    out: str | Path,
    *,
    rig: str | Path | None = None,
    points: Sequence[float] | None = None,
    freqs: Sequence[float] | None = None,
    settings: SweepSettings | None = None,
    link: Mapping[str, Any] | RigLink | None = None,
    rig_info: Mapping[str, Any] | None = None,
    clock: str = "lockstep",
    fidelity: str = "second",
    noise: bool = True,
    disturbance: bool = False,
    seed: int = 0,
    virtual_link: str | None = None,
    resume: bool = False,
    progress: ProgressCallback | None = None,
    plot: bool = True,
    opener: Opener = open,
) -> SweepResult:
    """Run one experiment and return its result.

    Parameters
    ----------
    experiment : {"fixed-roller", "steering-guide", "closed-loop"}
        The test (see :mod:`hil.plans`).
    out : str or Path
        Result directory (``sweep.json``, ``points.csv``, ``bode.png``).
    rig : str or Path, optional
        Rig profile (name or TOML); default :data:`DEFAULT_PROFILES` of the experiment.
    points : sequence of float, optional
        ``omega T1`` points (default the thesis' 0.25 ... 8, a factor of two apart).
    freqs : sequence of float, optional
        Frequencies in Hz instead.
    settings : SweepSettings, optional
        How each point is measured.
    link : mapping or RigLink, optional
        A real rig: :func:`guidectl.link.open_link` configuration with ``kind`` (opened
        and closed here, real time), or an open link the caller owns (used as ``clock``
        says, left open). Without it the virtual rig is started (and stopped) here.
    rig_info : mapping, optional
        With ``link``: the rig's values for the header (e.g. :func:`virtual_rig_info`);
        default the profile's nominal values.
    clock : {"lockstep", "realtime"}
        The virtual rig's (or the caller's link's) clock; a configured real rig is
        always real time.
    fidelity : {"first", "second", "numeric"}
        The virtual rig's web model.
    noise, disturbance : bool
        The virtual rig's sensor noise (default on) and disturbance program (default off).
    seed : int
        The virtual rig's noise seed.
    virtual_link : {"inproc", "inproc-codec", "socketcand", "slcan", "serial"}, optional
        Link to the virtual rig: in lockstep by default ``inproc`` (the rig in this
        process, codec-free; ``inproc-codec`` packs every frame), in real time
        ``socketcand`` (a firmware-sim subprocess).
    resume : bool
        Continue the sweep stored in ``out`` (its frequency list and settings), measuring
        only the points it lacks.
    progress : ProgressCallback, optional
        Progress bar.
    plot : bool
        Draw ``bode.png``.
    opener : callable
        Opens the temporary files behind every atomic result write (default
        :func:`open`; tests pass one that fails like a full disk).

    Returns
    -------
    SweepResult

    Raises
    ------
    ConfigError
        For bad arguments, or ``out`` holding another sweep.
    ExperimentError
        If the rig does not respond or a point cannot be measured.
    """
    if experiment not in EXPERIMENTS:
        raise ConfigError(
            f"experiment must be one of {', '.join(EXPERIMENTS)} (got {experiment!r})"
        )
    if clock not in ("lockstep", "realtime"):
        raise ConfigError(f"clock must be lockstep or realtime (got {clock!r})")
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**32:
        raise ConfigError(f"seed must be an integer in 0 .. 2**32-1 (got {seed!r})")
    if virtual_link is None:
        virtual_link = "inproc" if clock == "lockstep" else "socketcand"
    out = Path(out)
    stored = ResultWriter.load(out)
    if stored is not None and not resume and stored.get("points"):
        raise ConfigError(
            f"{out} already holds a sweep; resume it (--resume; resume=True in Python) "
            "or use another output directory"
        )
    done: list[dict[str, Any]] = []
    if resume and stored is not None:
        plan_stored = stored["header"].get("plan", {})
        if points is None and freqs is None:
            fl = [Frequency(**f) for f in plan_stored.get("frequencies", [])]
        else:
            fl = _frequencies(points, freqs)
        if settings is None and "settings" in plan_stored:
            settings = SweepSettings(**plan_stored["settings"])
        if rig is None:
            rig = plan_stored.get("rig_arg")
        done = list(stored.get("points", []))
    else:
        fl = _frequencies(points, freqs)
    settings = settings or SweepSettings()
    rig_arg = str(rig) if rig is not None else DEFAULT_PROFILES[experiment]
    profile = load_profile(rig_arg)
    plan_spec = {
        "experiment": experiment,
        "rig_arg": rig_arg,
        "frequencies": [f.to_dict() for f in fl],
        "settings": settings.to_dict(),
        "virtual": link is None,
        "fidelity": fidelity if link is None else None,
        "noise": noise if link is None else None,
    }
    writer = ResultWriter(out, resume=resume, opener=opener)
    with _connect(
        profile, rig_arg, link, rig_info, clock, fidelity, noise, disturbance, seed, virtual_link
    ) as (lk, run_clock, info):
        header: dict[str, Any] = {
            "experiment": experiment,
            "title": TITLES[experiment],
            "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
            "software": {"guidectl": _version()},
            "plan": plan_spec,
            "rig": info,
            "link": lk.describe(),
            "clock": run_clock,
            "profile": profile.header(),
            "web": {
                "material_modulus_Pa": profile.web_modulus,
                "thickness_m": profile.web_thickness,
                "width_m": profile.web_width,
                "span_m": profile.spans_entering,
                "I_m4": profile.web_thickness * profile.web_width**3 / 12.0,
            },
        }
        runner = Runner(lk, profile, clock=run_clock, subscribers=[writer], progress=progress)
        if experiment == "closed-loop":
            design = design_for_profile(profile, loop_rate=profile.loop_rate)
            # the rig latches a command at its next cycle, in lockstep as in real time
            delay = design.plant.delay_cycles
            header["design"] = design.design.to_dict()
            header["design"]["prediction_delay_cycles"] = delay
            plan = closed_loop_plan(
                profile,
                design.schedule,
                design.controller("design"),
                fl,
                settings,
                header,
                done,
                delay_cycles=delay,
            )
        else:
            plan = web_sweep_plan(experiment, profile, fl, settings, header, done)
        runner.run(plan)
    result = SweepResult(writer.header, writer.records, writer.status, out)
    if plot and result.points:
        result.plot(opener=opener)
    worst_db = max((abs(p.get("err_db") or 0.0) for p in result.points), default=math.nan)
    log.info("%s: %d points, worst |error| %.3f dB", experiment, len(result), worst_db)
    return result
