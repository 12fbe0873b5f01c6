"""`remsa-tune sweep` over CAN: the closed-loop sine sweep of section III-A through the rig loop.

The sweep is a run of the ONE rig loop (rig.loop.RigLoop: watchdog, safe stop, signals, BLF,
signal table and events), with the sweep tick in place of the HiL step: the PID of
``control.controller_step`` in mode "none" (no compensation, ``codegen.build.sweep_tick``,
generated and compiled like ``rt_tick``), whose scalar input is the reference theta_ref of the
chirp (``twin.chirp_reference_deg``). What the loop recorded becomes a sweep file in the schema
of ``identify.data`` (``twin.sweep_frame``):

* ``theta_deg``, ``force_N``, ``p_a_bar``, ``p_b_bar``: the SENSOR frames as the loop decoded them
  (a line pressure is held between the frames that carry it; the first tick's missing line is
  taken from the next frame);
* ``i_in_A``: the current as the DRIVE_CMD frame carries it to the drive (0.04 A resolution).

On the twin the offline recorder (``twin.record_sweep``) is the same model with the frames'
encoding and the same noise stream, so a lockstep sweep here equals it sample for sample.

A sweep that does not complete keeps what it recorded under ``<name>.incomplete.csv`` (flagged
in its first comment line and in the events file), never under the name of a complete sweep.
"""

from __future__ import annotations

import math
import shutil
import tempfile
from dataclasses import asdict, dataclass, field
from datetime import datetime
from pathlib import Path

import pandas as pd

from .. import twin
from ..can_frames import check_loop_on_bus, codecs
from ..can_log import run_files
from ..codegen.binding import RtStep
from ..codegen.build import generate_sweep
from ..errors import UserError
from ..params import Params
from ..reports.output import claim, to_json
from ..sim.simulate import Scenario
from .loop import COL, RigLoop, bus_config
from .recorder import check_log_path, write_atomically
from .rt import RtOptions
from .safety import EXIT_CODES, Limits, StopRequest, Watchdog
from .twin_node import TwinFaults
from .workflow import BusSession


@dataclass(frozen=True)
class SweepSpec:
    """The closed-loop sine sweep of section III-A: reference amplitude, band, frequency law,
    length and the REmSA damping during the sweep."""

    amplitude_deg: float = 0.5
    f0_hz: float = 1.0
    f1_hz: float = 30.0
    chirp: str = "log"
    duration_s: float = 30.0
    c_em_N_s_m: float = 0.0

    def checked(self, Ts: float, limits: Limits | None = None) -> SweepSpec:
        """This sweep if usable (and inside the lever-angle limit), else a UserError naming the setting."""
        twin.check_sweep(Ts, self.amplitude_deg, self.f0_hz, self.f1_hz, self.chirp, self.duration_s, self.c_em_N_s_m)
        if limits is not None and not self.amplitude_deg < limits.angle_max_deg:
            raise UserError(
                f"amplitude_deg {self.amplitude_deg:g}: must be below the watchdog's lever-angle limit "
                f"{limits.angle_max_deg:g} deg (angle_max_deg)",
                "amplitude_deg",
                "angle_max_deg",
            )
        return self

    def reference_rad(self, Ts: float):
        """theta_ref [rad] of every tick (twin.sweep_reference_rad: the one chirp)."""
        return twin.sweep_reference_rad(Ts, self.amplitude_deg, self.f0_hz, self.f1_hz, self.chirp, self.duration_s)

    def line(self) -> str:
        return (
            f"{self.amplitude_deg:g} deg {self.chirp} chirp {self.f0_hz:g}-{self.f1_hz:g} Hz, {self.duration_s:g} s, "
            f"c_em = {self.c_em_N_s_m:g} N*s/m"
        )

    def meta_line(self) -> str:
        """The recording's condition as ``key = value`` header metadata (identify.data reads it)."""
        return f"c_em_N_s_m = {self.c_em_N_s_m:.17g}"


@dataclass
class SweepResult:
    reason: str
    exit_code: int
    frame: pd.DataFrame | None  # the sweep-file schema (identify.data): what was recorded, complete or not
    files: dict = field(default_factory=dict)  # sweep (None: nothing recorded), blf, events, table
    summary: dict = field(default_factory=dict)  # the loop's summary (the events file)

    @property
    def complete(self) -> bool:
        return self.reason == "completed" and self.exit_code == 0


def sweep_paths(out_path: str | Path, log_path: str | Path | None = None) -> dict:
    """The files of a sweep: sweep (.csv or .csv.gz), its incomplete name, the CAN log (BLF by
    default, beside the sweep), the loop's signal table and the events file."""
    out = Path(out_path)
    name = out.name
    ext = next((e for e in (".csv.gz", ".csv") if name.endswith(e)), None)
    if ext is None:
        raise UserError(f"out_path {out}: a sweep file is .csv or .csv.gz", "out_path")
    stem = name[: -len(ext)]
    log = Path(log_path) if log_path else out.with_name(stem + ".blf")
    return {
        "sweep": out,
        "incomplete": out.with_name(f"{stem}.incomplete{ext}"),
        "blf": log,
        "table": log.with_name(log.stem + ".signals.csv"),  # (<stem>.csv is the sweep itself)
        "events": run_files(log).events,
    }


def prepare_sweep_step(params: Params, spec: SweepSpec, limits: Limits) -> RtStep:
    """The compiled sweep tick of ``params``' PID (a temporary build, removed once loaded)."""
    folder = Path(tempfile.mkdtemp(prefix="remsa-sweep-"))
    try:
        generate_sweep(params, folder, c_em=spec.c_em_N_s_m, limits=limits.vector(), force=True)
        return RtStep.from_build(folder)
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def run_sweep(
    params: Params,
    spec: SweepSpec,
    *,
    out_path: str | Path,
    interface: str | None = "virtual",
    channel: str | None = None,
    bitrate: int | None = None,
    clock: str | None = "lockstep",
    arm: bool = False,
    twin_truth: Params | None = None,
    with_twin: bool = True,
    seed: int = 0,
    force: bool = False,
    log_path: str | Path | None = None,
    watchdog: Watchdog | None = None,
    limits: Limits | None = None,
    rt_options: RtOptions | None = None,
    interrupt_after_ticks: int | None = None,
    twin_faults: TwinFaults | None = None,
    stop_event=None,
    stop_request: StopRequest | None = None,
) -> SweepResult:
    """Record the closed-loop sweep over CAN with the rig loop; write the sweep file, the BLF and
    the events.

    ``params``: the rig's controller (its PID, Ts, i_sat) and, on ``virtual``, the twin's plant
    unless ``twin_truth`` (a truth file as read, with its [twin] and [sensors] tables; the twin
    applies the oil temperature). ``seed``: the twin's sensor noise. ``clock`` None: wall on a
    real interface, lockstep on virtual. ``watchdog``, ``limits``, ``rt_options``,
    ``stop_event``, ``stop_request``: as for :func:`remsa_tune.rig.workflow.run_rig`. Every file
    is refused before the bus is touched if it exists, unless ``force``."""
    Ts = params.controller.Ts
    lim = (limits or Limits()).checked(params)
    spec = spec.checked(Ts, lim)
    cfg = bus_config(interface, channel, bitrate, arm)  # refuse (no arm) before compiling anything
    check_loop_on_bus(Ts, spec.c_em_N_s_m, cfg)
    interface = cfg["interface"]
    channel = channel or cfg.get("channel")
    clock = clock or ("lockstep" if interface == "virtual" else "wall")
    (watchdog or Watchdog()).checked(Ts)
    (rt_options or RtOptions()).checked()
    paths = sweep_paths(out_path, log_path)
    check_log_path(paths["blf"])
    if len({p.resolve() for p in paths.values()}) < len(paths):
        raise UserError(f"log_path {log_path}: the CAN log must not be the sweep file or one of its companions", "log_path")
    for key in ("sweep", "incomplete", "blf", "table", "events"):  # refused before anything is compiled or sent
        claim(paths[key], force)
    rt = prepare_sweep_step(params, spec, lim)
    sc = Scenario(c_em_N_s_m=spec.c_em_N_s_m, compensation="none", duration_s=spec.duration_s, seed=seed).validate()
    ref = spec.reference_rad(Ts)

    def make_loop(bus, peer):
        loop = RigLoop(
            bus,
            rt,
            params,
            sc,
            clock=clock,
            log_path=paths["blf"],
            table_path=paths["table"],
            watchdog=watchdog,
            force=force,
            interrupt_after_ticks=interrupt_after_ticks,
            peer=peer,
            rt_options=rt_options,
            stop_event=stop_event,
            stop_request=stop_request,
            external=ref,
        )
        # a line pressure not received yet is NaN, not a made-up pre-charge (the sweep file takes it
        # from the first frame that carries it; the limit check skips it: codegen.build.limit_flags)
        loop.reading.p_a_bar = loop.reading.p_b_bar = math.nan
        return loop

    session = BusSession(make_loop, interface, channel, bitrate, arm, twin_truth or params, with_twin, seed, twin_faults)
    loop = session.loop
    res = session.run()
    summary = res.summary
    rec = loop.rec[: loop.row]
    frame = None
    files = {"sweep": None, "blf": str(paths["blf"]), "events": str(paths["events"]), "table": str(paths["table"])}
    code = res.exit_code
    if len(rec):
        frame = twin.sweep_frame(
            rec[:, COL.time_s],
            rec[:, COL.theta_ref_deg],
            rec[:, COL.theta_meas_deg],
            drive_frame_current(rec[:, COL.i_in_A]),
            rec[:, COL.force_N],
            rec[:, COL.p_a_bar],
            rec[:, COL.p_b_bar],
        )
    complete = res.reason == "completed" and code == 0 and len(rec) == loop.n
    sweep = {"spec": asdict(spec), "seed": seed, "complete": complete, "file": None, "error": None}
    if frame is not None:
        path = paths["sweep"] if complete else paths["incomplete"]
        plant = (twin_truth or params).source if interface == "virtual" and with_twin else "none (the rig)"
        if interface == "virtual" and with_twin:
            plant += f" (structural variants: {', '.join(twin.variants(twin_truth or params)) or 'none'})"
        head = (
            []
            if complete
            else [(f"INCOMPLETE sweep: stopped by {res.reason} after {len(rec)} of {loop.n} ticks ({summary.get('detail') or res.reason})")]
        )
        comments = head + [
            f"remsa-tune sweep over CAN ({interface}, {clock} clock), {datetime.now().isoformat(timespec='seconds')}",
            f"controller: PID of {params.source}, no compensation; twin: {plant}",
            f"reference: {spec.line()}, Ts = {Ts:g} s, seed {seed}",
            spec.meta_line(),
            f"CAN log: {paths['blf'].name}; events: {paths['events'].name}",
        ]
        try:
            from ..identify.data import write_sweep

            files["sweep"] = str(write_sweep(frame, path, comments, force=True))
            sweep["file"] = files["sweep"]
        except UserError as exc:  # write_sweep's one line: a full disk, a read-only folder
            sweep["error"] = str(exc)
            summary.setdefault("write_errors", []).append(str(exc))
            code = code or EXIT_CODES["disk_full"]
    summary["sweep"] = sweep
    try:  # the events file says what became of the sweep (atomically: it never holds half a file)
        write_atomically(paths["events"], lambda p: p.write_text(to_json(summary) + "\n"))
    except OSError as exc:
        summary.setdefault("write_errors", []).append(f"{paths['events']}: {exc}")
        code = code or EXIT_CODES["disk_full"]
    return SweepResult(res.reason, code, frame, files, summary)


def record_on_twin(truth: Params, spec: SweepSpec, out_path: str | Path, seed: int = 0, force: bool = False) -> Path:
    """The offline form: the sweep on the twin without a bus (twin.record_sweep), into a sweep file."""
    from ..identify.data import write_sweep

    out = claim(sweep_paths(out_path)["sweep"], force)  # refuse before spending time on the run
    eff = twin.effective_params(truth)
    assert eff.twin is not None  # effective_params sets the twin settings it used
    spec = spec.checked(eff.controller.Ts)
    df = twin.record_sweep(
        truth,
        seed=seed,
        duration_s=spec.duration_s,
        chirp=spec.chirp,
        amplitude_deg=spec.amplitude_deg,
        f0_hz=spec.f0_hz,
        f1_hz=spec.f1_hz,
        c_em=spec.c_em_N_s_m,
    )
    comments = [
        f"remsa-tune sweep recorded on the digital twin, {datetime.now().isoformat(timespec='seconds')}",
        (
            f"truth: {truth.source}; oil {eff.twin.oil_temp_C:g} degC -> k_h = {eff.bench.k_h:.6g} N/m^5, "
            f"c_h = {eff.bench.c_h:.6g} N*s/m^5, c_p = {eff.bench.c_p:.6g} N*s/m, F_c = {eff.bench.F_c:.6g} N"
        ),
        f"twin structural variants (docs/twin-variants.md): {', '.join(twin.variants(eff)) or 'none'}",
        f"reference: {spec.line()}, Ts = {eff.controller.Ts:g} s, seed {seed}",
        spec.meta_line(),
    ]
    return write_sweep(df, out, comments, force=True)


def drive_frame_current(i_A):
    """The current as the DRIVE_CMD frame carries it (the codec's rounding and range), per sample."""
    c = codecs()["DRIVE_CMD"]
    return [c.decode(c.encode({"DRV_Current": float(v), "DRV_Counter": 0}))["DRV_Current"] for v in i_A]
