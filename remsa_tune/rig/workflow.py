"""`remsa-tune run` and `remsa-tune twin` as library functions."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import tempfile
from pathlib import Path

from ..codegen.binding import RtStep, build_defect
from ..codegen.build import generate
from ..errors import InfeasibleError, UserError
from ..inputs import bounded
from ..models import road
from ..params import Params
from ..reports.output import foreign_files
from ..sim.simulate import Scenario
from ..tuning import Tuning, load_tuning
from .can_io import check_loop_on_bus
from .loop import RigLoop, RunResult, bus_config, open_bus, shutdown_quietly
from .recorder import check_log_path
from .rt import RtOptions
from .safety import Limits, Watchdog
from .twin_node import TwinFaults, TwinNode

DEFAULT_CHANNEL = "remsa-rig"


def known_mode(tuning: Tuning, path) -> Tuning:
    """``tuning`` if its compensation is a mode of the registry, else one UserError naming the file."""
    from ..models.modes import modes

    if tuning.compensation not in modes():
        raise UserError(f"{path}: compensation '{tuning.compensation}' unknown (known: {', '.join(modes())})")
    return tuning


def load_verified_tuning(path: str | Path) -> Tuning:
    """A tuning file whose recorded digest matches its contents (a missing or wrong digest: UserError).

    The digest is recomputed from the file's own tables as written (``Tuning.digest`` over them),
    so a file written by an older version, before a parameter with a default was added, still
    verifies."""
    tuning = known_mode(load_tuning(path), path)
    try:
        raw = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError):  # load_tuning has read it already
        raw = {}
    recorded = raw.get("digest")
    if not isinstance(recorded, str) or not recorded:
        raise UserError(f"{path}: no digest; a tuning must be written by remsa-tune optimise (or trimmed by remsa-tune tuning set)")
    as_written = {k: raw.get(k) for k in tuning.as_dict(with_figures=False)}
    own = hashlib.sha256(json.dumps(as_written, sort_keys=True).encode()).hexdigest()[:16]
    if recorded not in (own, tuning.digest()):
        raise UserError(
            f"{path}: digest {recorded} does not match the contents ({own}): the file was "
            "changed after it was written; re-run remsa-tune optimise"
        )
    return tuning


def build_problem(folder: Path, tuning: Tuning) -> str | None:
    """Why ``folder`` is not an intact codegen build of ``tuning`` (None: it is)."""
    man, problem = build_defect(folder)
    if problem:
        return problem
    assert man is not None  # build_defect gives a manifest or a problem
    if man.get("tuning_digest") != tuning.digest() or man.get("compensation") != tuning.compensation:
        return (
            f"a build of tuning {man.get('tuning_digest')} ({man.get('compensation')}), not of this tuning "
            f"{tuning.digest()} ({tuning.compensation})"
        )
    return None


def prepare_step(
    tuning: Tuning,
    params: Params,
    scenario: Scenario,
    build_dir: str | Path | None = None,
    limits: Limits | None = None,
    force: bool = False,
) -> RtStep:
    """The compiled real-time step for this tuning, exactly as built (the step schedules G_p on
    the c_em it receives each tick; nothing is redesigned for the scenario), with the checked limits. ``build_dir``: an intact build of this
    tuning is used as it is; an empty or missing folder gets a new build; anything else is refused
    unless ``force`` (then it is rebuilt). Without ``build_dir``: a temporary build."""
    lim = (limits or Limits()).checked(params)
    b, om, _ = road.coefficients(params, scenario.road_class, scenario.speed_kmh, scenario.road_convention)
    folder = Path(build_dir) if build_dir else Path(tempfile.mkdtemp(prefix="remsa-rt-"))  # removed by run_rig
    if folder.exists() and not folder.is_dir():
        raise UserError(f"build_dir {folder}: exists and is not a folder", "build_dir")
    if folder.exists() and any(folder.iterdir()):
        problem = build_problem(folder, tuning)
        if problem is not None and not force:
            raise UserError(
                f"build_dir {folder}: {problem}; pass force = True to rebuild it, or choose another folder", "build_dir", "force"
            )
        foreign = foreign_files(folder) if problem is not None else None
        if foreign is not None:  # force rebuilds only a build this tool made
            raise UserError(f"build_dir {folder}: {problem}, and {foreign}; not rebuilt, even with force", "build_dir")
        rebuild = problem is not None
    else:
        rebuild = True
    if rebuild:
        generate(tuning, params, folder, c_em=scenario.c_em_N_s_m, limits=lim.vector(), force=True, road_gain=b, omega0=om)
    rt = RtStep.from_build(folder)  # the build as deployed: its own theta and coefficients, one for every load
    rt.load(None, None, lim.vector())
    return rt


def run_rig(
    tuning: Tuning,
    params: Params,
    scenario: Scenario,
    *,
    interface: str | None = "virtual",
    channel: str | None = None,
    bitrate: int | None = None,
    clock: str | None = None,
    log_path: str | Path = "run.blf",
    table_path: str | Path | None = None,
    arm: bool = False,
    twin_truth: Params | None = None,
    with_twin: bool = True,
    twin_faults: TwinFaults | None = None,
    watchdog: Watchdog | None = None,
    limits: Limits | None = None,
    build_dir=None,
    force: bool = False,
    force_build: bool = False,
    interrupt_after_ticks: int | None = None,
    twin_seed: int = 0,
    rt_options: RtOptions | None = None,
    telemetry=None,
    stop_event=None,
    stop_request=None,
    events_extra: dict | None = None,
    transport: str = "native",
    eds: str | Path | None = None,
) -> RunResult:
    """Run the rig loop; on the virtual interface an in-process twin answers (unless with_twin=False).

    ``clock`` None: wall on a real interface, lockstep on ``virtual``. ``telemetry``,
    ``stop_event`` and ``stop_request``: see :class:`RigLoop`. ``transport``: ``native`` (the DBC's
    DRIVE_CMD) or ``canopen`` (a CiA 402 drive described by ``eds``; rig.drive_link)."""
    scenario = scenario.validate()
    drive = drive_link_factory(transport, eds, params.controller.Ts)  # a bad EDS is refused before compiling anything
    cfg = bus_config(interface, channel, bitrate, arm)  # refuse (no --arm) before compiling anything
    check_loop_on_bus(params.controller.Ts, scenario.c_em_N_s_m, cfg)
    check_log_path(log_path)
    interface = cfg["interface"]
    channel = channel or cfg.get("channel")
    clock = clock or ("lockstep" if interface == "virtual" else "wall")
    if interface == "virtual" and with_twin:  # the run's record says which noise the in-process twin drew
        scenario = dataclasses.replace(scenario, noise_seed=twin_seed)
    (watchdog or Watchdog()).checked(params.controller.Ts)
    (rt_options or RtOptions()).checked()
    rt = prepare_step(tuning, params, scenario, build_dir, limits, force=force_build)
    if build_dir is None:  # the library is loaded; its temporary folder can go
        import shutil

        shutil.rmtree(Path(rt.nf.library_path).parent, ignore_errors=True)

    def make_loop(bus, peer):
        return RigLoop(
            bus,
            rt,
            tuning.plant(params),
            scenario,
            clock=clock,
            log_path=log_path,
            table_path=table_path,
            watchdog=watchdog,
            force=force,
            interrupt_after_ticks=interrupt_after_ticks,
            peer=peer,
            gd_model=tuning.model_params(params),
            rt_options=rt_options,
            telemetry=telemetry,
            stop_event=stop_event,
            stop_request=stop_request,
            events_extra=events_extra,
            drive=drive,
        )

    session = BusSession(
        make_loop, interface, channel, bitrate, arm, twin_truth or params, with_twin, twin_seed, twin_faults, transport=transport, eds=eds
    )
    context = monitor_context(tuning, params, scenario, session.loop, interface, limits)
    session.loop.events_extra.setdefault("run_context", context)  # the replay shows what the live monitor showed
    if callable(getattr(telemetry, "describe", None)):  # the live monitor shows what runs, and its limits
        telemetry.describe(context)
    return session.run()


def monitor_context(
    tuning: Tuning, params: Params, scenario: Scenario, loop: RigLoop, interface: str | None, limits: Limits | None
) -> dict:
    """What the live monitor's context strip and limit lines need, as JSON-able values."""
    from ..gate import GateLimits, peak_limits

    lim = (limits or Limits()).checked(params)
    rms_budget = float((tuning.objective or {}).get("rms_budget_A") or GateLimits().rms_budget_A)
    return {
        "scenario": dataclasses.asdict(scenario),
        "tuning_digest": tuning.digest(),
        "compensation": tuning.compensation,
        "clock": loop.clock,
        "interface": interface,
        "log": str(loop.log_path),
        "ticks_total": loop.n,
        "Ts_s": loop.Ts,
        "ramp_ticks": max(1, int(round(loop.wd.ramp_s / loop.Ts))),
        "i_sat_A": params.bench.i_sat,
        "rms_budget_A": rms_budget,
        "peak_budget_A": peak_limits(tuning, params)[0],  # the commanded peak the tuning was made under (the gate's)
        "angle_limit_deg": lim.angle_max_deg,
        "pressure_min_bar": lim.pressure_min_bar,
        "pressure_max_bar": lim.pressure_max_bar,
        "rt_priority": loop.rt_options.priority,
    }


TRANSPORTS = ("native", "canopen")
#: the longest ``max_seconds`` a twin process takes [s]: a week. A larger figure is a typo or a
#: stand-in for "forever", which is what leaving it out means.
MAX_TWIN_SECONDS = 7 * 24 * 3600.0


def drive_link_factory(transport: str, eds: str | Path | None, cycle_s: float | None = None):
    """None (the loop's native DRIVE_CMD), or ``make(put)`` of a CANopen drive link on ``eds`` (checked now)."""
    if transport not in TRANSPORTS:
        raise UserError(f"transport {transport}: must be one of {', '.join(TRANSPORTS)}", "transport")
    if transport == "native":
        if eds is not None:
            raise UserError("eds: only transport canopen reads an EDS file", "eds", "transport")
        return None
    if eds is None:
        raise UserError("transport canopen: needs eds, the drive's EDS file", "transport", "eds")
    from .drive_link import CanopenDrive

    CanopenDrive(lambda msg, log: None, eds, cycle_s=cycle_s)  # parse and check it once, before anything is compiled
    return lambda put: CanopenDrive(put, eds, cycle_s=cycle_s)


def sensor_noise_report(params: Params, twin_truth: Params | None, interface: str, with_twin: bool) -> dict:
    """The sensor noise of a run over CAN: who adds it to the readings (the in-process twin, from
    its truth's ``[sensors]``, or the bench's own sensors, which the loop cannot know), and the
    parameter file's ``[sensors]`` that the predictions (deployment gate, tuning) assumed."""
    twin = interface == "virtual" and with_twin
    return {
        "applied_by": "the in-process twin" if twin else "the bench's own sensors (or a separate twin's): not known to the loop",
        "twin": dataclasses.asdict((twin_truth or params).sensors) if twin else None,
        "assumed": dataclasses.asdict(params.sensors),
    }


def _twin_idle(node: TwinNode):
    """One step of the in-process twin on its last command, and its SENSOR frame: the loop records
    the plant coming to rest after the safe stop, when it sends no more commands."""

    def step() -> None:
        node._step(node.current)
        node._send_sensor()

    return step


class BusSession:
    """The bus of one loop (on ``virtual`` with an in-process twin of ``twin_truth`` unless not
    ``with_twin``) and the loop built on it by ``make_loop(bus, peer)`` (``.loop``); ``run()`` runs
    it and closes the bus and the twin whatever happens."""

    def __init__(
        self, make_loop, interface, channel, bitrate, arm, twin_truth, with_twin, twin_seed, twin_faults, transport="native", eds=None
    ):
        if interface == "virtual" and not channel:
            channel = DEFAULT_CHANNEL
        self.bus = open_bus(interface, channel, bitrate, arm)
        self.node = None
        try:
            if interface == "virtual" and with_twin:
                twin_bus = open_bus("virtual", channel, bitrate, True)
                # the in-process twin answers each frame in the loop's own thread (TwinNode.service): a
                # Python thread cannot free-run a plant at 4 kHz beside the loop, so with --clock wall
                # the loop's 4 kHz schedule sets the pace and the twin steps once per drive command
                if transport == "canopen":  # the twin's drive as a CiA 402 node on the same EDS
                    from .canopen_node import CanopenTwinNode

                    self.node = CanopenTwinNode(twin_bus, twin_truth, eds, seed=twin_seed, faults=twin_faults)
                else:
                    self.node = TwinNode(twin_bus, twin_truth, seed=twin_seed, clock="lockstep", faults=twin_faults)
            self.loop = make_loop(self.bus, self.node.service if self.node is not None else None)
            if self.node is not None and getattr(self.loop, "peer_idle", 0) is None:
                self.loop.peer_idle = _twin_idle(self.node)  # it settles after the safe stop without commands
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        if self.node is not None:
            self.node.stop()
            shutdown_quietly(self.node.bus)
        shutdown_quietly(self.bus)

    def run(self) -> RunResult:
        try:
            return self.loop.run()
        finally:
            self.close()


class TwinBusLost(InfeasibleError):
    """The twin's bus went away while it served: one line, the rig loop's bus_lost exit code."""

    exit_code = 6


def serve_twin(
    truth: Params,
    interface: str,
    channel: str | None,
    bitrate: int | None = None,
    clock: str = "lockstep",
    seed: int = 0,
    max_seconds: float | None = None,
    transport: str = "native",
    eds: str | Path | None = None,
) -> int:
    """Run the twin as its own process on a bus (e.g. python-can-remote on 127.0.0.1); ``transport`` canopen:
    its drive is a CiA 402 node of ``eds`` (rig.canopen_node; lockstep on SYNC)."""
    import logging
    import time

    if max_seconds is not None:
        why = "{label} {value}: must be a time in (0, 604800] s, a week at most (without it the twin serves until stopped)"
        bounded("max_seconds", max_seconds, 0.0, MAX_TWIN_SECONDS, low_open=True, say=why)
    channel = channel or (DEFAULT_CHANNEL if interface == "virtual" else None)
    drive_link_factory(transport, eds)  # the same checks as the loop's
    if transport == "canopen" and clock != "lockstep":
        raise UserError("transport canopen: the twin's CiA 402 drive steps on SYNC (clock lockstep only)", "clock", "transport")
    bus = open_bus(interface, channel, bitrate, True)
    if transport == "canopen":
        from .canopen_node import CanopenTwinNode

        assert eds is not None  # drive_link_factory refused a canopen transport without one
        node: TwinNode = CanopenTwinNode(bus, truth, eds, seed=seed)
    else:
        node = TwinNode(bus, truth, seed=seed, clock=clock)
        node.on_timeout = lambda r: logging.getLogger(__name__).warning(
            "twin: no DRIVE_CMD for %.1f ms: current %.2f A set to 0 A by the node, STATUS fault sent", r["silent_ms"], r["current_A"]
        )
    node.start()
    logging.getLogger(__name__).info(
        "twin serving on %s %s (%s clock, truth %s); Ctrl-C stops it", interface, channel or "", clock, truth.source
    )
    thread = node.thread
    assert thread is not None  # start() made and started it
    t0 = time.time()
    try:
        while thread.is_alive() and (max_seconds is None or time.time() - t0 < max_seconds):
            thread.join(timeout=0.2)
    except KeyboardInterrupt:
        pass
    finally:
        node.stop()
        shutdown_quietly(bus)
    if node.error is not None and node.bus_lost:
        raise TwinBusLost(f"twin: the bus was lost after {node.k} steps ({node.error})")
    if node.error is not None:
        raise InfeasibleError(f"twin: stopped after {node.k} steps by an internal error ({node.error})")
    return node.k
