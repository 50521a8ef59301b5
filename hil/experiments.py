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
from typing import TYPE_CHECKING, Any

from guidectl.atomicio import Opener
from guidectl.design import design_for_profile
from guidectl.errors import ConfigError
from guidectl.link import open_link
from guidectl.link.base import RigLink
from guidectl.loop.clock import Stepper
from guidectl.protocol.codec import get_codec
from guidectl.rig.profile import RigProfile, load_profile
from guidectl.rig.virtual import VirtualRig
from hil.kinds import Experiment
from hil.plans import (
    THESIS_POINTS,
    Frequency,
    Plan,
    SweepSettings,
    closed_loop_plan,
    web_sweep_plan,
)
from hil.runner import ProgressCallback, Runner
from hil.sweep_results import ResultWriter, SweepResult

if TYPE_CHECKING:
    from firmware_sim.inproc import InprocRig

__all__ = ["DEFAULT_PROFILES", "TITLES", "sweep", "virtual_rig_info"]

log = logging.getLogger(__name__)

DEFAULT_PROFILES: dict[Experiment, str] = {
    Experiment.FIXED_ROLLER: "shelton1968",
    Experiment.STEERING_GUIDE: "shelton1968-oversteer",
    Experiment.CLOSED_LOOP: "shelton1968",
}
"""The rig each experiment runs on when none is given (the §4.7 set-ups)."""

TITLES: dict[Experiment, str] = {
    Experiment.FIXED_ROLLER: "Fixed roller, Y_L/Y_0 (cf. Fig. 4.7.4)",
    Experiment.STEERING_GUIDE: "Steering guide, Y_L/Z (cf. Figs. 4.7.7, 4.7.8)",
    Experiment.CLOSED_LOOP: "Guide loop: loop gain L, sensitivity S, compl. sensitivity T",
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
    virtual_link: str | None,
) -> Iterator[tuple[RigLink, str, dict[str, Any], Stepper | None]]:
    """Open the link (starting the virtual rig if no real one is given); with it the
    in-process rig's own lockstep stepper (``None`` for any other rig). The virtual rig's
    link is ``inproc`` in lockstep and ``socketcand`` in real time unless given."""
    virtual_link = virtual_link or ("inproc" if clock == "lockstep" else "socketcand")
    if link is not None:
        span = profile.entering_span()
        info: dict[str, Any] = {
            "virtual": False,
            "name": profile.rig_name,
            "KL": span.KeL,
            "T1_s": span.T1,
            "L_over_L1": profile.L_over_L1,
            "speed_m_s": profile.machine_speed,
            "tension_N": profile.machine_tension,
            "values": "nominal (rig profile)",
        }
        if isinstance(link, RigLink):  # the caller's open link: used, not closed
            info["link"] = link.kind
            info.update(rig_info or {})
            yield link, clock, info, None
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
            yield lk, "realtime", info, None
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
        with _inproc(profile, virtual) as ip:
            yield ip.link, clock, virtual, ip.clock.stepper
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
            yield lk, clock, info, None
        finally:
            lk.shutdown()


@contextlib.contextmanager
def _inproc(profile: RigProfile, virtual: dict[str, Any]) -> Iterator[InprocRig]:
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
        yield ip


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
    experiment: Experiment | str,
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
    experiment : Experiment
        The test (see :mod:`hil.plans`); its string (``"fixed-roller"``, ...) will do.
    out : str or Path
        Result directory (``sweep.json``, ``points.csv``, ``bode.png``).
    rig : str or Path, optional
        Rig profile (name or TOML); default :data:`DEFAULT_PROFILES` of the experiment.
    points, freqs : sequence of float, optional
        ``omega T1`` points (default the thesis' 0.25 ... 8, factors of 2), or Hz instead.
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
        The virtual rig's (or the caller's link's) clock; a configured real rig: realtime.
    fidelity, noise, disturbance, seed
        The virtual rig's plant (``machine``: a truth drawn off the profile with ``seed``;
        ``first``, ``second``, ``numeric``: the thesis' ideal models), sensor noise (on),
        disturbance program (off), seed of its noise and draw.
    virtual_link : {"inproc", "inproc-codec", "socketcand", "slcan", "serial"}, optional
        Default ``inproc`` in lockstep (this process, codec-free, stepped directly),
        ``socketcand`` (a firmware-sim subprocess) in real time; ``inproc-codec`` packs frames.
    resume, progress, plot, opener
        Continue the sweep in ``out`` (only the points it lacks); a progress bar; draw
        ``bode.png``; what opens each atomic write's temporary file (tests: a full disk).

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
    exp = _check_arguments(experiment, clock, seed)
    fl, settings, rig_arg, done = _plan_inputs(out, resume, exp, points, freqs, settings, rig)
    profile = load_profile(rig_arg)
    plan_spec = _plan_spec(exp, rig_arg, fl, settings, fidelity if link is None else None, noise)
    writer = ResultWriter(out, resume=resume, opener=opener)
    virtual = (fidelity, noise, disturbance, seed, virtual_link)
    with _connect(profile, rig_arg, link, rig_info, clock, *virtual) as connection:
        lk, run_clock, info, stepper = connection  # stepper: the in-process rig's own step
        header = _header(exp, profile, plan_spec, info, lk, run_clock)
        runner = Runner(
            lk, profile, clock=run_clock, subscribers=[writer], progress=progress, stepper=stepper
        )
        runner.run(_plan(exp, profile, fl, settings, header, done))
    return _result(writer, plot, opener)


def _result(writer: ResultWriter, plot: bool, opener: Opener) -> SweepResult:
    """What the writer kept, as a result (``bode.png`` drawn)."""
    result = SweepResult(writer.header, writer.records, writer.status, writer.out)
    if plot and result.points:
        result.plot(opener=opener)
    worst_db = max((abs(p.get("err_db") or 0.0) for p in result.points), default=math.nan)
    log.info("%s: %d points, worst |error| %.3f dB", result.experiment, len(result), worst_db)
    return result


def _check_arguments(experiment: Experiment | str, clock: str, seed: int) -> Experiment:
    """The experiment; refuses a bad clock or seed."""
    exp = Experiment.parse(experiment)
    if clock not in ("lockstep", "realtime"):
        raise ConfigError(f"clock must be lockstep or realtime (got {clock!r})")
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**32:
        raise ConfigError(f"seed must be an integer in 0 .. 2**32-1 (got {seed!r})")
    return exp


def _plan_inputs(
    out: str | Path,
    resume: bool,
    experiment: Experiment,
    points: Sequence[float] | None,
    freqs: Sequence[float] | None,
    settings: SweepSettings | None,
    rig: str | Path | None,
) -> tuple[list[Frequency], SweepSettings, str, list[dict[str, Any]]]:
    """Frequencies, settings, rig and the points already measured (from ``out`` on resume).

    A resumed sweep takes what the caller leaves out from the stored plan; the rig
    defaults to :data:`DEFAULT_PROFILES` of the experiment.
    """
    stored = ResultWriter.load(out)
    if stored is not None and not resume and stored.get("points"):
        raise ConfigError(
            f"{out} already holds a sweep; resume it (--resume; resume=True in Python) "
            "or use another output directory"
        )
    default_rig = DEFAULT_PROFILES[experiment]
    if not (resume and stored is not None):
        return _frequencies(points, freqs), settings or SweepSettings(), str(rig or default_rig), []
    plan_stored = stored["header"].get("plan", {})
    if points is None and freqs is None:
        fl = [Frequency(**f) for f in plan_stored.get("frequencies", [])]
    else:
        fl = _frequencies(points, freqs)
    if settings is None and "settings" in plan_stored:
        settings = SweepSettings(**plan_stored["settings"])
    rig_arg = str(rig or plan_stored.get("rig_arg") or default_rig)
    return fl, settings or SweepSettings(), rig_arg, list(stored.get("points", []))


def _plan_spec(
    experiment: Experiment,
    rig_arg: str,
    fl: Sequence[Frequency],
    settings: SweepSettings,
    fidelity: str | None,
    noise: bool,
) -> dict[str, Any]:
    """What a resumed sweep must repeat (``fidelity`` is ``None`` for a real rig)."""
    virtual = fidelity is not None
    return {
        "experiment": experiment,
        "rig_arg": rig_arg,
        "frequencies": [f.to_dict() for f in fl],
        "settings": settings.to_dict(),
        "virtual": virtual,
        "fidelity": fidelity,
        "noise": noise if virtual else None,
    }


def _header(
    experiment: Experiment,
    profile: RigProfile,
    plan_spec: Mapping[str, Any],
    info: Mapping[str, Any],
    lk: RigLink,
    run_clock: str,
) -> dict[str, Any]:
    """The self-describing header of the result files."""
    return {
        "experiment": experiment,
        "title": TITLES[experiment],
        "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "software": {"guidectl": _version()},
        "plan": dict(plan_spec),
        "rig": dict(info),
        "link": lk.describe(),
        "clock": run_clock,
        "profile": profile.header(),
        "web": {
            "material_modulus_Pa": profile.web_modulus,
            "thickness_m": profile.web_thickness,
            "width_m": profile.web_width,
            "span_m": profile.spans_entering,
            "I_m4": profile.entering_span().inertia,
        },
    }


def _plan(
    experiment: Experiment,
    profile: RigProfile,
    fl: Sequence[Frequency],
    settings: SweepSettings,
    header: dict[str, Any],
    done: Sequence[Mapping[str, Any]],
) -> Plan:
    """The experiment's plan; the closed loop adds its design to ``header``."""
    if experiment.is_web:
        return web_sweep_plan(experiment, profile, fl, settings, header, done)
    design = design_for_profile(profile, loop_rate=profile.loop_rate)
    # the rig latches a command at its next cycle, in lockstep as in real time
    delay = design.plant.delay_cycles
    header["design"] = design.design.to_dict()
    header["design"]["prediction_delay_cycles"] = delay
    return closed_loop_plan(
        profile,
        design.schedule,
        design.controller("design"),
        fl,
        settings,
        header,
        done,
        delay_cycles=delay,
    )
