"""`remsa-tune run` and `remsa-tune twin` as library functions."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

from ..codegen.binding import RtStep
from ..errors import UserError
from ..codegen.build import default_limits, generate
from ..models import road
from ..models.hil import design_coeffs
from ..params import Params
from ..sim.simulate import Scenario
from ..tuning import Tuning
from .loop import RigLoop, RunResult, Watchdog, bus_config, open_bus
from .twin_node import TwinFaults, TwinNode

DEFAULT_CHANNEL = "remsa-rig"


def prepare_step(tuning: Tuning, params: Params, scenario: Scenario, build_dir: str | Path | None = None,
                 limits=None) -> RtStep:
    """The compiled real-time step for this tuning and scenario (codegen into build_dir, or a
    temporary folder), with theta, coeffs (G_p at the scenario's c_em when scheduled) and limits."""
    Ts = params.controller.Ts
    b, om, _ = road.road_coefficients(scenario.road_class, scenario.speed_kmh, scenario.road_convention,
                                      params.road.n0, params.road.n_min, Ts)
    folder = Path(build_dir) if build_dir else Path(tempfile.mkdtemp(prefix="remsa-rt-"))  # removed by run_rig
    if not (folder / "manifest.json").exists():
        generate(tuning, params, folder, c_em=scenario.c_em_N_s_m, limits=limits, force=True, road_gain=b, omega0=om)
    man = json.loads((folder / "manifest.json").read_text())
    if man.get("compensation") != tuning.compensation:
        raise UserError(f"{folder}: a build for compensation {man.get('compensation')}, the tuning is "
                        f"{tuning.compensation}; regenerate it (remsa-tune codegen) or use another --build")
    plant, model = tuning.plant(params), tuning.model_params(params, scenario.c_em_N_s_m)
    coeffs = design_coeffs(model, tuning.compensation)
    rt = RtStep.from_build(folder, theta=plant.vector(), coeffs=coeffs)
    rt.load(None, None, default_limits(params) if limits is None else limits)
    return rt


def run_rig(tuning: Tuning, params: Params, scenario: Scenario, *, interface: str | None = "virtual",
            channel: str | None = None, bitrate: int | None = None, clock: str = "lockstep",
            log_path: str | Path = "run.blf", table_path: str | Path | None = None, arm: bool = False,
            twin_truth: Params | None = None, with_twin: bool = True, twin_faults: TwinFaults | None = None,
            watchdog: Watchdog | None = None, limits=None, build_dir=None, force: bool = False,
            interrupt_after_ticks: int | None = None, twin_seed: int = 0, telemetry=None,
            stop_event=None) -> RunResult:
    """Run the rig loop; on the virtual interface an in-process twin answers (unless with_twin=False).
    ``telemetry``/``stop_event``: the live monitor's link (remsa_tune.monitor), passed to RigLoop."""
    scenario = scenario.validate()
    cfg = bus_config(interface, channel, bitrate, arm)  # refuse (no --arm) before compiling anything
    interface = cfg["interface"]
    channel = channel or cfg.get("channel")
    rt = prepare_step(tuning, params, scenario, build_dir, limits)
    if build_dir is None:  # the library is loaded; its temporary folder can go
        import shutil

        shutil.rmtree(Path(rt.nf.library_path).parent, ignore_errors=True)
    if interface == "virtual" and not channel:
        channel = DEFAULT_CHANNEL
    bus = open_bus(interface, channel, bitrate, arm)
    node = None
    try:
        if interface == "virtual" and with_twin:
            twin_bus = open_bus("virtual", channel, bitrate, True)
            # the in-process twin answers each frame in the loop's own thread (TwinNode.service): a
            # Python thread cannot free-run a plant at 4 kHz beside the loop, so with --clock wall
            # the loop's 4 kHz schedule sets the pace and the twin steps once per drive command
            node = TwinNode(twin_bus, twin_truth or params, seed=twin_seed, clock="lockstep", faults=twin_faults)
        loop = RigLoop(bus, rt, tuning.plant(params), scenario, clock=clock, log_path=log_path, table_path=table_path,
                       watchdog=watchdog, force=force, interrupt_after_ticks=interrupt_after_ticks,
                       peer=node.service if node is not None else None,
                       gd_model=tuning.model_params(params, scenario.c_em_N_s_m), telemetry=telemetry,
                       stop_event=stop_event)
        return loop.run()
    finally:
        if node is not None:
            node.bus.shutdown()
        bus.shutdown()


def serve_twin(truth: Params, interface: str, channel: str | None, bitrate: int | None = None, clock: str = "lockstep",
               seed: int = 0, max_seconds: float | None = None) -> int:
    """Run the twin as its own process on a bus (e.g. python-can-remote on 127.0.0.1)."""
    import time

    bus = open_bus(interface, channel or (DEFAULT_CHANNEL if interface == "virtual" else None), bitrate, True)
    node = TwinNode(bus, truth, seed=seed, clock=clock)
    node.start()
    t0 = time.time()
    try:
        while node.thread.is_alive() and (max_seconds is None or time.time() - t0 < max_seconds):
            node.thread.join(timeout=0.2)
    except KeyboardInterrupt:
        pass
    finally:
        node.stop()
        bus.shutdown()
    return node.k
