"""A test campaign as one resumable command: sweep, identify, tune, deploy, verify, report.

``campaign.toml`` declares the bench (python-can interface, channel, arming, clock; for the
digital twin its truth file), the sweeps (amplitude, band, chirp, duration, repeats), the
identification, the tuning and the verification runs (loads, road, duration, seeds). ``run``
executes the stages in order into one campaign folder:

    sweep-<k>  ->  identify  ->  tune  ->  codegen  ->  verify-<c_em>-<seed>, verify-<profile>-<seed>  ->  report.html

The verification runs the ONE build (the codegen stage's) at every load of ``[verify] cems`` and
under each c_em profile of ``[verify] profiles`` (default: c_em switching between the lowest and the
highest load at 10 Hz, and a skyhook-like continuous c_em over the same range), each beside its
prediction on the identified model. On a twin it runs on ``[verify] truth`` (default
``truth_variant.toml``: the structural variants the model does not have), not on the truth the
sweeps were recorded on.

Every stage is keyed by a content hash of its inputs (its section of the file, the keys of the
stages it reads, the parameter and truth files' contents, the package version). A stage's
folder ``stages/<name>-<key>/`` gets its ``stage.json`` last, written to a temporary name and
renamed; a stage whose ``stage.json`` exists with that key is done and is not repeated. After a
stop, a fault or a kill, the next call resumes at the first stage that is not done.

``plan`` (``--dry-run``) computes what would run, with the predicted current and feasibility
of every run on the bench (from the one model: the sweep on the starting parameters, each
verification run with the tuning, or the starting parameters' PID and G_d with G_p scheduled while there is none yet), before anything
moves.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import tomllib
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .errors import InfeasibleError, UserError
from .inputs import parse_toml, regular_file
from .params import PAPER_LOADS_N_S_M, Params, load_params, nominal
from .resources import data_path
from .rig.safety import EXIT_CODES, StopRequest
from .rig.sweep import SweepSpec as RigSweepSpec
from .scenario import DEFAULT_ROAD, Road
from .verdict import Targets

if TYPE_CHECKING:
    from .sim.simulate import Scenario

log = logging.getLogger(__name__)

INTERFACES_OFFLINE = ("offline",)  # the twin simulated without a bus (quick studies)


@dataclass(frozen=True)
class BenchSpec:
    interface: str = "virtual"  # python-can interface; "virtual" answers with the in-process twin
    channel: str = ""
    bitrate: int = 0  # 0: the interface's default
    arm: bool = False  # required by any interface but virtual/offline
    clock: str = "auto"  # "auto": the wall clock on a real interface, lockstep on virtual; or "wall"/"lockstep"
    truth: str = ""  # the twin's truth file (virtual/offline); default: the built-in hot-oil twin
    params: str = ""  # the starting parameter file; default: the built-in nominal
    id: str = ""  # the bench's name or serial number, printed in the report (part of no stage key)


@dataclass(frozen=True)
class SweepSpec(RigSweepSpec):
    """One [[sweeps]] table: the rig's sweep (``rig.sweep.SweepSpec``), recorded ``repeats`` times."""

    repeats: int = 1

    def rig_spec(self) -> RigSweepSpec:
        """The sweep itself, without the campaign's repeats."""
        return RigSweepSpec(**{f.name: getattr(self, f.name) for f in fields(RigSweepSpec)})


@dataclass(frozen=True)
class IdentifySpec:
    free: tuple = ("k_h", "c_h", "c_p", "F_c")
    validate_last: bool = True  # hold the last recording out for validation when there are several


@dataclass(frozen=True)
class TuneSpec:
    cems: tuple = PAPER_LOADS_N_S_M
    seeds: int = 3
    delay_margin_ms: float = 1.0
    rms_max_A: float = 12.0
    bound: bool = True


@dataclass(frozen=True)
class VerifySpec:
    cems: tuple = PAPER_LOADS_N_S_M
    seeds: tuple = (0,)
    road_class: str = DEFAULT_ROAD.road_class
    speed_kmh: float = DEFAULT_ROAD.speed_kmh
    road_convention: str = DEFAULT_ROAD.road_convention
    duration_s: float = 20.0
    #: c_em profiles the one build is verified under beside the constant loads: "square" (the lowest
    #: <-> the highest of ``cems`` at 10 Hz), "skyhook" (skyhook-like over that range, period 0.5 s), or a
    #: full ``CemProfile`` spec ("square:0:1500:0.1"); a kind over a single load is left out
    profiles: tuple = ("square", "skyhook")
    #: the twin the verification (and the paper baseline) runs on, for a virtual or offline bench:
    #: a plant that is not the model; "" = the bench's truth (the sweeps')
    truth: str = "truth_variant.toml"

    def cem_profiles(self) -> dict:
        """stage label -> CemProfile spec string of each profile (resolved against ``cems``)."""
        lo, hi = min(self.cems), max(self.cems)
        out: dict[str, str] = {}
        for p in self.profiles:
            if p in PROFILE_KINDS:
                if hi <= lo:
                    continue
                spec = f"{p}:{lo:g}:{hi:g}:{PROFILE_KINDS[p]:g}"
                kind = p
            else:
                spec, kind = p, str(p).split(":")[0]
            label = kind if kind not in out else f"{kind}{len(out) + 1}"
            out[label] = spec
        return out


#: the kinds a [verify] profile may name alone, with their period [s]
PROFILE_KINDS = {"square": 0.1, "skyhook": 0.5}


@dataclass(frozen=True)
class CampaignSpec:
    bench: BenchSpec = field(default_factory=BenchSpec)
    sweeps: tuple = (SweepSpec(),)
    identify: IdentifySpec = field(default_factory=IdentifySpec)
    tune: TuneSpec = field(default_factory=TuneSpec)
    verify: VerifySpec = field(default_factory=VerifySpec)
    #: the report's verdict: [targets] (remsa_tune.verdict.Targets fields)
    targets: Targets = field(default_factory=Targets)
    source: str = "<defaults>"
    folder: Path = Path(".")  # relative file names in the campaign file are read from here

    # --- the plant files -------------------------------------------------------------------
    def start_params(self) -> Params:
        return load_params(self._path(self.bench.params)) if self.bench.params else nominal()

    def truth(self) -> Params | None:
        if self.bench.interface not in ("virtual", *INTERFACES_OFFLINE):
            return None
        return load_params(self._path(self.bench.truth) if self.bench.truth else data_path("truth_hot.toml"))

    def verify_truth(self) -> Params | None:
        """The twin the verification runs on (``[verify] truth``), or None on a real bench."""
        if self.bench.interface not in ("virtual", *INTERFACES_OFFLINE):
            return None
        return load_params(self._path(self.verify.truth)) if self.verify.truth else self.truth()

    def _path(self, name: str) -> Path:
        """A file named in the campaign: absolute, or beside the campaign file; a bare name found
        there is that file, and one that is not is a built-in data file (``truth_hot.toml``, ...),
        so that a copy of the built-in campaign runs as it stands."""
        p = Path(name)
        if p.is_absolute() or (self.folder / p).exists() or p.name != name:
            return p if p.is_absolute() else self.folder / p
        try:
            return data_path(name)
        except UserError:
            return self.folder / p


# ------------------------------------------------------------------------------ the file
def _coerce(cls, table: Any, where: str):
    """A dataclass from a TOML table: unknown keys and wrong types refused, naming the key."""
    if not isinstance(table, dict):
        raise UserError(f"{where}: must be a table")
    known = {f.name: f for f in fields(cls)}
    out = {}
    for k, v in table.items():
        if k not in known:
            raise UserError(f"{where}: unknown key '{k}' (known: {', '.join(known)})")
        default = getattr(cls(), k)
        if isinstance(default, bool):
            ok = isinstance(v, bool)
        elif isinstance(default, int):
            ok = isinstance(v, int) and not isinstance(v, bool)
        elif isinstance(default, float):
            ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(float(v))
            v = type(default)(v) if ok else v
        elif isinstance(default, tuple):
            kind = type(default[0]) if default else object
            ok = isinstance(v, list) and all(
                not isinstance(x, bool) and (isinstance(x, (int, float)) if kind is float else isinstance(x, kind)) for x in v
            )
            v = tuple(float(x) if default and isinstance(default[0], float) else x for x in v) if ok else v
        else:
            ok = isinstance(v, str)
        if not ok:
            raise UserError(f"{where}: '{k}' = {v!r} is not a valid {'list' if isinstance(default, tuple) else type(default).__name__}")
        out[k] = v
    return cls(**out)


#: at most this many sweeps, tuning seeds or verification runs in one campaign
MAX_RUNS = 100


def _check(spec: CampaignSpec) -> CampaignSpec:
    """Every value usable before anything moves: one UserError naming the file and the key."""
    import can

    from .identify.fit import FREEABLE_GROUPS
    from .params import param_info
    from .sim.simulate import MAX_CEM_N_S_M, MAX_DURATION_S, Scenario

    w, b = spec.source, spec.bench
    if b.clock not in ("auto", "lockstep", "wall"):
        raise UserError(f"{w}: bench.clock '{b.clock}' unknown (auto, lockstep or wall)")
    if b.interface not in (*INTERFACES_OFFLINE, *sorted(can.interfaces.VALID_INTERFACES)):
        raise UserError(f"{w}: bench.interface '{b.interface}' unknown (offline, or a python-can interface: virtual, socketcan, ...)")
    if b.bitrate < 0:
        raise UserError(f"{w}: bench.bitrate = {b.bitrate} must be >= 0 bit/s (0: the interface's default)")
    for k, s in enumerate(spec.sweeps):
        if not (0 < s.f0_hz < s.f1_hz and s.amplitude_deg > 0 and 0 < s.duration_s <= MAX_DURATION_S and 1 <= s.repeats <= MAX_RUNS):
            raise UserError(
                f"{w}: sweeps[{k}]: need 0 < f0_hz < f1_hz, amplitude_deg > 0, 0 < duration_s <= {MAX_DURATION_S:g} s "
                f"and 1 <= repeats <= {MAX_RUNS}"
            )
        if not 0 <= s.c_em_N_s_m <= MAX_CEM_N_S_M:
            raise UserError(f"{w}: sweeps[{k}].c_em_N_s_m = {s.c_em_N_s_m:g} must be 0 to {MAX_CEM_N_S_M:g} N*s/m")
        if s.chirp not in ("lin", "log"):
            raise UserError(f"{w}: sweeps[{k}].chirp '{s.chirp}' unknown (lin or log)")
    for name, cems in (("tune.cems", spec.tune.cems), ("verify.cems", spec.verify.cems)):
        if not cems or any(not 0 <= c <= MAX_CEM_N_S_M for c in cems):
            raise UserError(f"{w}: {name} must list loads >= 0 and <= {MAX_CEM_N_S_M:g} N*s/m")
    t = spec.tune
    if not (1 <= t.seeds <= MAX_RUNS and 0 <= t.delay_margin_ms <= 1e3 and 0 < t.rms_max_A <= 1e4):
        raise UserError(f"{w}: [tune] needs 1 <= seeds <= {MAX_RUNS}, 0 <= delay_margin_ms <= 1000 and 0 < rms_max_A <= 1e4")
    if not spec.verify.seeds or len(spec.verify.seeds) > MAX_RUNS or spec.verify.duration_s <= 0:
        raise UserError(f"{w}: verify.seeds must list 1 to {MAX_RUNS} seeds and verify.duration_s must be > 0")
    v = spec.verify
    try:
        for c in v.cems:
            for s in v.seeds:
                Scenario(
                    c_em_N_s_m=c,
                    road_class=v.road_class,
                    speed_kmh=v.speed_kmh,
                    road_convention=v.road_convention,
                    duration_s=v.duration_s,
                    seed=s,
                ).validate()
    except UserError as exc:
        raise UserError(f"{w}: verify.{exc}") from None
    from .cem_profile import CemProfile

    for p in v.profiles:
        ok = isinstance(p, str) and (p in PROFILE_KINDS or p.split(":")[0] in PROFILE_KINDS)
        try:
            ok = ok and (p in PROFILE_KINDS or CemProfile.parse(p).kind in PROFILE_KINDS)
        except UserError:
            ok = False
        if not ok:
            raise UserError(f"{w}: verify.profiles {p!r}: name one of {', '.join(PROFILE_KINDS)} or give KIND:LOW:HIGH:PERIOD_S")
    spec.verify_truth()  # a missing or bad truth file is refused before anything runs
    info = param_info()
    if not spec.identify.free:
        raise UserError(f"{w}: identify.free must name at least one parameter")
    for n in spec.identify.free:
        if n not in info or info[n]["group"] not in FREEABLE_GROUPS:
            raise UserError(f"{w}: identify.free '{n}': not a bench or REmSA parameter ({', '.join(FREEABLE_GROUPS)} can be identified)")
    return spec


def _targets(table: Any, where: str) -> Targets:
    if not isinstance(table, dict):
        raise UserError(f"{where}: must be a table")
    return Targets.from_table(table, where)


def load_campaign(path: str | Path) -> CampaignSpec:
    """Read campaign.toml; any defect is one UserError naming the file and the key."""
    path = Path(path)
    try:
        data = parse_toml(regular_file(path, "campaign file").read_text(encoding="utf-8"), str(path))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise UserError(f"{path}: not a readable TOML campaign file ({exc})") from None
    known = {"bench", "sweeps", "identify", "tune", "verify", "targets"}
    for k in data:
        if k not in known:
            raise UserError(f"{path}: unknown table '{k}' (known: {', '.join(sorted(known))})")
    sweeps = data.get("sweeps", [{}])
    if not isinstance(sweeps, list) or not sweeps:
        raise UserError(f"{path}: [[sweeps]] must be one or more tables")
    spec = CampaignSpec(
        bench=_coerce(BenchSpec, data.get("bench", {}), f"{path}: [bench]"),
        sweeps=tuple(_coerce(SweepSpec, s, f"{path}: sweeps[{k}]") for k, s in enumerate(sweeps)),
        identify=_coerce(IdentifySpec, data.get("identify", {}), f"{path}: [identify]"),
        tune=_coerce(TuneSpec, data.get("tune", {}), f"{path}: [tune]"),
        verify=_coerce(VerifySpec, data.get("verify", {}), f"{path}: [verify]"),
        targets=_targets(data.get("targets", {}), f"{path}: [targets]"),
        source=str(path),
        folder=path.resolve().parent,
    )
    return _check(spec)


# ------------------------------------------------------------------------------ stages
class CampaignStopped(InfeasibleError):
    """A signal (or another stop request) ended the campaign: no further stage starts; the exit code is the
    signal's (130, 143, 129); finished stages are kept, the next call resumes."""

    def __init__(self, stop: StopRequest, stage: str, what: str = ""):
        super().__init__(
            f"campaign stopped ({stop.reason}: {stop.detail}) at stage {stage}"
            + (f": {what}" if what else "")
            + "; finished stages are kept, run the campaign again to resume"
        )
        self.exit_code = EXIT_CODES.get(stop.reason or "", EXIT_CODES["error"])


def _digest(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:12]


def _file_digest(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


@dataclass
class Stage:
    name: str
    inputs: dict  # what the key is made of (besides the upstream stages' keys)
    after: tuple  # upstream stage names
    action: Callable  # (folder, upstream stage records) -> outputs dict
    key: str = ""


class Campaign:
    """The stages of a campaign in order, their keys, and where they live in ``folder``."""

    def __init__(self, spec: CampaignSpec, folder: str | Path, scheduler: str | None = None, stop: StopRequest | None = None):
        from . import __version__

        #: a stop request shared with the caller's signal handlers: the bench runs end on it, and no stage starts after it
        self.stop = stop
        # absolute: the stage records name their files, and a resume may run from another directory
        from .optimise.scenarios import check_scheduler

        check_scheduler(scheduler)  # before any stage, and in a dry run that never uses it
        self.spec, self.folder, self.scheduler = spec, Path(folder).absolute(), scheduler
        self.stages: list[Stage] = []
        base = {
            "version": __version__,
            "start": self._params_digest(spec.start_params()),
            "truth": self._params_digest(spec.truth()),
            "bench": {k: v for k, v in asdict(spec.bench).items() if k != "id"},  # naming the bench redoes nothing
        }
        sweeps: list[str] = []
        for k, s in enumerate(spec.sweeps):
            for r in range(s.repeats):
                name = f"sweep-{len(sweeps) + 1}"
                sweeps.append(name)
                self._add(Stage(name, {**base, "sweep": asdict(s), "seed": 1000 * k + r}, (), self._sweep))
        self._add(Stage("identify", {**base, "identify": asdict(spec.identify)}, tuple(sweeps), self._identify))
        self._add(Stage("tune", {**base, "tune": asdict(spec.tune)}, ("identify",), self._tune))
        self._add(Stage("codegen", {**base, "verify_cems": spec.verify.cems}, ("identify", "tune"), self._codegen))
        vbase = {**base, "verify": asdict(spec.verify), "verify_truth": self._params_digest(spec.verify_truth())}
        verifies = []
        for c in spec.verify.cems:
            for s in spec.verify.seeds:
                name = f"verify-{c:g}-{s}"
                verifies.append(name)
                self._add(Stage(name, {**vbase, "c_em": c, "seed": s}, ("identify", "tune", "codegen"), self._verify))
        for label, prof in spec.verify.cem_profiles().items():  # the one build under a c_em that changes every tick
            for s in spec.verify.seeds:
                name = f"verify-{label}-{s}"
                verifies.append(name)
                self._add(Stage(name, {**vbase, "cem_profile": prof, "seed": s}, ("identify", "tune", "codegen"), self._verify))
        for c in spec.verify.cems:  # the paper's tuning on the same bench and roads: the report's baseline
            for s in spec.verify.seeds:
                inputs = {**vbase, "c_em": c, "seed": s, "tuning": "paper"}
                self._add(Stage(f"baseline-{c:g}-{s}", inputs, ("identify",), self._baseline))
        report_inputs = {**base, "targets": spec.targets.as_dict(), "bench_id": spec.bench.id}
        self._add(Stage("report", report_inputs, tuple(st.name for st in self.stages), self._report))

    @staticmethod
    def _params_digest(p: Params | None):
        return None if p is None else _digest(p.as_dict() | {"sensors": asdict(p.sensors), "twin": str(p.twin)})

    def _add(self, st: Stage) -> None:
        up = {n: self.stage(n).key for n in st.after}
        st.key = _digest({"name": st.name, "inputs": st.inputs, "after": up})
        self.stages.append(st)

    def stage(self, name: str) -> Stage:
        return next(s for s in self.stages if s.name == name)

    def stage_dir(self, st: Stage) -> Path:
        return self.folder / "stages" / f"{st.name}-{st.key}"

    def record(self, st: Stage) -> dict | None:
        """The finished stage's record, or None if it has not finished with this key."""
        f = self.stage_dir(st) / "stage.json"
        if not f.exists():
            return None
        try:
            rec = json.loads(f.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            return None
        if not isinstance(rec, dict) or rec.get("key") != st.key or not isinstance(rec.get("outputs"), dict):
            return None  # not a finished record of this stage: it runs again
        if st.name == "report" and not Path(str(rec["outputs"].get("report", ""))).exists():
            return None  # a deleted report is made again (it holds nothing that is not in the stages)
        damage = self._damage(rec["outputs"], rec.get("sha256_files"))
        if damage:
            raise UserError(
                f"{self.stage_dir(st)}: stage {st.name} finished, but {damage}; delete that stage folder to redo it (and what follows)"
            )
        return rec

    #: the output keys of a stage record that name a file or folder inside the campaign folder
    PATH_KEYS = ("sweep", "identified", "tuning", "build", "manifest")

    def _files(self, outputs) -> dict[str, str]:
        """relative path -> SHA-256 of every file a stage's outputs name under ``stages/`` (a folder: each
        file in it): what a later call reuses, checked before it is reused."""
        root = self.folder / "stages"
        found: dict[str, str] = {}

        def walk(v) -> None:
            if isinstance(v, dict):
                for x in v.values():
                    walk(x)
            elif isinstance(v, list):
                for x in v:
                    walk(x)
            elif isinstance(v, str) and v.startswith(str(root) + os.sep):
                p = Path(v)
                for f in sorted(p.rglob("*")) if p.is_dir() else [p]:
                    if f.is_file() and not f.is_symlink():
                        found[str(f.relative_to(self.folder))] = hashlib.sha256(f.read_bytes()).hexdigest()

        walk(outputs)
        return found

    def _upstream(self, st: Stage, done: dict) -> dict:
        """A digest of each upstream record's outputs and files: a stage whose inputs changed is redone."""
        rel = {n: json.dumps({"outputs": done[n]["outputs"], "files": done[n].get("sha256_files")}, sort_keys=True) for n in st.after}
        return {n: _digest(t.replace(str(self.folder), "<campaign>")) for n, t in rel.items()}

    def _set_aside(self, d: Path) -> Path | None:
        """Move a stage folder that is to be redone (an interrupted attempt, a damaged record, changed inputs)
        to ``superseded/<name>-<key>.<n>``, a new name: its recordings are kept, never overwritten."""
        if not d.exists() or not any(d.iterdir()):
            return None
        aside = self.folder / "superseded"
        aside.mkdir(exist_ok=True)
        n = 1
        while True:
            dest = aside / f"{d.name}.{n}"
            try:
                dest.mkdir()  # exclusive: this name is ours
                break
            except FileExistsError:
                n += 1
        os.rename(d, dest)  # onto the empty folder just made (POSIX rename replaces an empty folder)
        return dest

    def _damage(self, outputs: dict, files: dict | None = None) -> str | None:
        """What is wrong with a finished stage's files (missing, outside the folder, edited), or None."""
        for k in self.PATH_KEYS:
            if k not in outputs:
                continue
            p = Path(str(outputs[k])).absolute()  # (records of a relative folder: relative to where it ran)
            if not p.is_relative_to(self.folder):
                return f"its {k} {p} is outside {self.folder} (was the folder moved or copied?)"
            if not p.exists():
                return f"its {k} {p} is missing"
        sha = outputs.get("sha256")
        if "sweep" in outputs and sha and _file_digest(Path(outputs["sweep"])) != sha:
            return f"its recording {outputs['sweep']} was changed after it was recorded (sha256 differs)"
        for rel, digest in (files or {}).items():
            f = self.folder / rel
            if not f.is_file() or f.is_symlink():
                return f"its file {f} is missing"
            if hashlib.sha256(f.read_bytes()).hexdigest() != digest:
                return f"its file {f} was changed after it was recorded (sha256 differs)"
        return None

    # --- running --------------------------------------------------------------------------
    def run(self, progress: Callable[[str], None] = print) -> dict:
        """Run every stage not done yet, in order. Returns {stage: record}.

        SIGINT, SIGTERM and SIGHUP (main thread) are stop requests: a bench run ends in its safe stop,
        a computing stage ends at once, and no stage starts after it (:class:`CampaignStopped`, the
        signal's exit code)."""
        import signal
        import threading

        from . import _early
        from .rig.safety import SIGNAL_REASONS

        if self.stop is None:
            self.stop = StopRequest()
        if threading.current_thread() is not threading.main_thread():
            return self._finished(self._run(progress))
        stop = self.stop

        def handler(signum, _frame):
            stop.request(SIGNAL_REASONS[signum], signal.Signals(signum).name)
            if not self._moving:  # a computing stage stops at once; a bench run stops through its safe stop
                raise CampaignStopped(stop, self._current)

        previous = {s: signal.signal(s, handler) for s in SIGNAL_REASONS}
        try:
            if _early.seen():  # a Ctrl-C this program survived (swallowed by a library before now): a stop
                stop.request(SIGNAL_REASONS[signal.SIGINT], "SIGINT")
            return self._finished(self._run(progress))
        finally:
            for s, h in previous.items():
                signal.signal(s, h)

    def _finished(self, done: dict) -> dict:
        """Every stage is done; a stop requested meanwhile (in the last stage, or raised by the handler where
        a library caught it) is never lost: the campaign ends with the signal's exit code."""
        if self.stop is not None and self.stop.reason is not None:
            raise CampaignStopped(self.stop, self._current, "after its last stage finished")
        return done

    _moving = False  # a stage that moves the bench is running
    _current = "start"

    def _run(self, progress: Callable[[str], None]) -> dict:
        from .reports.output import to_json

        self.folder.mkdir(parents=True, exist_ok=True)
        done: dict = {}
        for st in self.stages:
            if self.stop is not None and self.stop.reason is not None:  # no further stage (no bench motion) after a stop
                raise CampaignStopped(self.stop, st.name)
            rec = self.record(st)
            upstream = self._upstream(st, done)
            if rec is not None and rec.get("upstream", {}) != upstream:
                progress(f"  {st.name:<16} its inputs changed since it finished: redone")
                rec = None
            if rec is not None:
                progress(f"  {st.name:<16} done before, reused ({self.stage_dir(st).name})")
                done[st.name] = rec
                continue
            d = self.stage_dir(st)
            aside = self._set_aside(d)
            if aside is not None:
                progress(f"  {st.name:<16} the earlier attempt is kept in {aside}")
            d.mkdir(parents=True, exist_ok=True)
            progress(f"  {st.name:<16} running ...")
            self._current, self._moving = st.name, st.name.startswith(("sweep-", "verify-", "baseline-"))
            try:
                try:
                    outputs = st.action(d, {n: done[n] for n in st.after})
                finally:
                    self._moving = False
                rec = {"name": st.name, "key": st.key, "inputs": st.inputs, "after": list(st.after), "outputs": outputs}
                rec["upstream"], rec["sha256_files"] = upstream, self._files(outputs)
                tmp = d / "stage.json.tmp"
                tmp.write_text(to_json(rec) + "\n", encoding="utf-8")
                os.replace(tmp, d / "stage.json")  # the stage is done only once this rename happened
            except OSError as exc:  # a full disk, a read-only folder: the stage is not done; the next call redoes it
                from .reports.output import os_error

                raise os_error(d, exc, f"campaign stage {st.name} cannot write") from None
            done[st.name] = json.loads((d / "stage.json").read_text(encoding="utf-8"))
            progress(f"  {st.name:<16} done")
        return done

    def _bench_run_failed(self, d: Path, what: str, reason: str, code: int) -> InfeasibleError:
        """A sweep or run that did not complete: the campaign stops (a stop by signal keeps its exit code)."""
        if self.stop is not None and self.stop.reason is not None:
            return CampaignStopped(self.stop, d.name, f"the {what} ended with '{reason}'; logs in {d}")
        return InfeasibleError(f"campaign stage {d.name}: the {what} ended with '{reason}' (exit {code}); logs in {d}")

    # --- the stages ------------------------------------------------------------------------
    def _sweep(self, d: Path, up: dict) -> dict:
        spec = self.spec
        st = next(s for s in self.stages if s.name == d.name.rsplit("-", 1)[0])
        sw, seed = SweepSpec(**{k: v for k, v in st.inputs["sweep"].items()}), st.inputs["seed"]
        path = d / "sweep.csv"
        truth = spec.truth()
        from .rig.sweep import record_on_twin, run_sweep

        rig_spec = sw.rig_spec()
        if spec.bench.interface in INTERFACES_OFFLINE:
            assert truth is not None  # an offline bench is always a twin with a truth model
            record_on_twin(truth, rig_spec, path, seed=seed, force=True)
            return {"sweep": str(path), "sha256": _file_digest(path), "seed": seed, "c_em_N_s_m": sw.c_em_N_s_m}
        b = spec.bench
        res = run_sweep(
            spec.start_params(),
            rig_spec,
            out_path=path,
            interface=b.interface,
            channel=b.channel or None,
            bitrate=b.bitrate or None,
            clock=None if b.clock == "auto" else b.clock,
            arm=b.arm,
            twin_truth=truth,
            seed=seed,
            stop_request=self.stop,
        )
        if res.exit_code != 0:
            raise self._bench_run_failed(d, "sweep", res.reason, res.exit_code)
        return {
            "sweep": str(res.files.get("sweep", path)),
            "sha256": _file_digest(Path(res.files.get("sweep", path))),
            "seed": seed,
            "c_em_N_s_m": sw.c_em_N_s_m,
            "files": {k: str(v) for k, v in res.files.items()},
        }

    def _identify(self, d: Path, up: dict) -> dict:
        from .identify.fit import FitOptions
        from .identify.workflow import run_identify

        sweeps = [up[n]["outputs"]["sweep"] for n in self.stage("identify").after]
        held = sweeps[-1:] if self.spec.identify.validate_last and len(sweeps) > 1 else []
        est = sweeps[:-1] if held else sweeps
        c_em = up[self.stage("identify").after[0]]["outputs"].get("c_em_N_s_m", 0.0)
        truth = self.spec.truth()
        opts = FitOptions(free=tuple(self.spec.identify.free), c_em=c_em, progress=False)
        rep = run_identify(
            self.spec.start_params(), est, d, validation_paths=held, opts=opts, truth=truth, force=True, accept_implausible=True
        )
        return {
            "identified": str(rep["files"]["identified"]),
            "frf_png": str(rep["files"]["frf_png"]),
            "report": {k: v for k, v in rep.items() if k != "files"},
        }

    def _tune(self, d: Path, up: dict) -> dict:
        from .optimise.robust import RobustOptions
        from .optimise.workflow import run_robust
        from .twin import effective_params

        ident = load_params(up["identify"]["outputs"]["identified"])
        t = self.spec.tune
        truth = self.spec.truth()
        opts = RobustOptions(cems=tuple(t.cems), delay_margin_min_s=t.delay_margin_ms * 1e-3, rms_max_A=t.rms_max_A, progress=False)
        rob = run_robust(
            ident,
            d / "tuning.json",
            opts,
            seeds=t.seeds,
            scheduler=self.scheduler,
            bound=t.bound,
            truth=effective_params(truth) if truth is not None else None,
            force=True,
        )
        return {
            "tuning": str(rob["tuning"]),
            "report_md": str(rob["report"]["report_md"]),
            "tables": {lab: {f"{c:g}": v for c, v in tab.items()} for lab, tab in rob["tables"].items()},
            "achieved": rob["achieved"],
        }

    def _codegen(self, d: Path, up: dict) -> dict:
        from . import gate
        from .codegen.build import generate
        from .rig.workflow import load_verified_tuning

        tuning = load_verified_tuning(up["tune"]["outputs"]["tuning"])  # the digest is the gate, as for run --tuning
        ident = load_params(up["identify"]["outputs"]["identified"])
        v = self.spec.verify
        rep = gate.check(tuning, ident, list(v.cems), road=Road(v.road_class, v.speed_kmh, v.road_convention))
        gate.require(rep)  # a campaign deploys only what the gate accepts
        b = generate(tuning, ident, d / "build", force=True, deployment={**rep.as_dict(), "overridden": False, "overridden_by": None})
        return {
            "build": str(b.folder),
            "manifest": str(Path(b.folder) / "manifest.json"),
            "tuning_digest": b.manifest.get("tuning_digest"),
            "gate": rep.as_dict(),
        }

    def _verify(self, d: Path, up: dict) -> dict:
        from .rig.workflow import load_verified_tuning
        from .sim.simulate import simulate

        st = next(s for s in self.stages if s.name == d.name.rsplit("-", 1)[0])
        tuning = load_verified_tuning(up["tune"]["outputs"]["tuning"])  # the digest is the gate, as for run --tuning
        ident = load_params(up["identify"]["outputs"]["identified"])
        sc = self._verify_scenario(st, tuning.compensation)
        predicted = simulate(ident, sc, tuning=tuning).metrics
        measured, reason, files, code = self._bench_run(d, tuning, ident, sc, up["codegen"]["outputs"]["build"])
        if code != 0:
            raise self._bench_run_failed(d, "run", reason, code)
        return {
            "c_em_N_s_m": None if sc.cem_profile else sc.c_em_N_s_m,
            "cem_profile": sc.cem_profile.label() if sc.cem_profile else None,
            "seed": sc.seed,
            "reason": reason,
            "files": files,
            "predicted": {k: predicted.get(k) for k in self.KEEP},
            "measured": {k: measured.get(k) for k in self.KEEP},
        }

    #: the figures a verify or baseline stage keeps of its run (a key the run lacks is kept as None)
    KEEP = ("fit_ratio_pct", "rms_current_A", "peak_current_A", "peak_command_A", "peak_current_demand_A", "saturated_pct")

    def _bench_run(self, d: Path, tuning, ident: Params, sc: Scenario, build: str | None):
        """One run of ``tuning`` on the campaign's bench (over CAN, or simulated on an offline twin):
        (figures, end reason, files, exit code)."""
        from .rig.workflow import run_rig
        from .sim.simulate import simulate

        b = self.spec.bench
        if b.interface in INTERFACES_OFFLINE:
            from .twin import effective_params, variants
            from .verify import drive_build

            truth = self.spec.verify_truth()
            assert truth is not None  # an offline bench is always a twin with a truth model
            if build is not None:  # the one build as deployed, tick by tick, on the twin's plant (its structural variants in)
                return drive_build(build, truth, sc), "completed (offline twin, the build as deployed)", {}, 0
            if variants(truth):  # a tuning without a build of its own: build it as deployed
                from .codegen.build import generate

                folder = generate(tuning, ident, d / "build", force=True).folder
                return drive_build(folder, truth, sc), "completed (offline twin, the build as deployed)", {}, 0
            return simulate(effective_params(truth), sc, tuning=tuning).metrics, "completed (offline twin)", {}, 0
        res = run_rig(
            tuning,
            ident,
            sc,
            interface=b.interface,
            channel=b.channel or None,
            bitrate=b.bitrate or None,
            clock=None if b.clock == "auto" else b.clock,
            log_path=d / "run.blf",
            arm=b.arm,
            twin_truth=self.spec.verify_truth(),
            build_dir=build,
            stop_request=self.stop,
        )
        return res.summary, res.reason, {k: str(p) for k, p in res.files.items()}, res.exit_code

    def _baseline(self, d: Path, up: dict) -> dict:
        """The paper's tuning (the identified model's own PID and G_d, G_p built at c_em = 0:
        ``Tuning.from_params``) on the bench, on a verification run's scenario: the baseline the
        report sets the optimised tuning beside. On a real bench it runs only where the deployment
        gate accepts it (else the record says why); on a twin it runs either way and the record says
        the gate refused it (its friction feed-forward commands more than 60 % of i_sat on a 40 N
        plant); a run that ends in a fault is recorded with its reason and
        exit code, not a campaign failure (the baseline is evidence, not a deliverable)."""
        from . import gate
        from .sim.simulate import simulate
        from .tuning import Tuning

        st = next(s for s in self.stages if s.name == d.name.rsplit("-", 1)[0])
        ident = load_params(up["identify"]["outputs"]["identified"])
        paper = Tuning.from_params(ident, "mf", scheduled=False)
        sc = self._verify_scenario(st, paper.compensation)
        v = self.spec.verify
        rep = gate.check(paper, ident, [sc.c_em_N_s_m], road=Road(v.road_class, v.speed_kmh, v.road_convention))
        out = {"c_em_N_s_m": sc.c_em_N_s_m, "seed": sc.seed, "tuned_by": "paper", "gate": rep.as_dict()}
        out["predicted"] = {k: simulate(ident, sc, tuning=paper).metrics.get(k) for k in self.KEEP}
        refused = "" if rep.ok else f"the deployment gate refused it ({rep.failures[0].line()})"
        if refused and self.spec.verify_truth() is None:  # a real bench: nothing the gate refuses moves it
            return {**out, "reason": f"not run: {refused}", "exit_code": None, "files": {}}
        measured, reason, files, code = self._bench_run(d, paper, ident, sc, None)
        if code != 0 and self.stop is not None and self.stop.reason is not None:
            raise self._bench_run_failed(d, "baseline run", reason, code)  # stopped: not evidence, redone on resume
        if refused:  # on a twin nothing moves: the paper tuning is measured anyway, as evidence, and the refusal said
            reason = f"{reason}; run on the twin although {refused}"
        return {**out, "reason": reason, "exit_code": code, "files": files, "measured": {k: measured.get(k) for k in self.KEEP}}

    def _verify_scenario(self, st: Stage, compensation: str = "mf") -> Scenario:
        """The scenario of a verify stage, which its run and the plan's prediction share."""
        from .cem_profile import CemProfile
        from .sim.simulate import Scenario

        v = self.spec.verify
        prof = st.inputs.get("cem_profile")
        return Scenario(
            c_em_N_s_m=st.inputs.get("c_em", 0.0),
            cem_profile=CemProfile.parse(prof) if prof else None,
            compensation=compensation,
            road_class=v.road_class,
            speed_kmh=v.speed_kmh,
            road_convention=v.road_convention,
            duration_s=v.duration_s,
            seed=st.inputs["seed"],
        )

    def _report(self, d: Path, up: dict) -> dict:
        path = d / "report.html"
        tmp = d / "report.html.tmp"
        tmp.write_text(render_report(self, up), encoding="utf-8")
        os.replace(tmp, path)
        final = self.folder / "report.html"
        tmp2 = self.folder / "report.html.tmp"
        tmp2.write_bytes(path.read_bytes())
        os.replace(tmp2, final)
        return {"report": str(final)}

    # --- the plan ------------------------------------------------------------------------
    #: a verification run is predicted from its scenario's first PLAN_PREDICT_S (its own seed):
    #: a dry run estimates in seconds, it does not simulate the hours the runs take
    PLAN_PREDICT_S = 2.0

    def _plan_prediction(self, plant: Params, st: Stage, tuning) -> dict:
        """The metrics a verify stage's run is predicted to reach (see PLAN_PREDICT_S)."""
        from dataclasses import replace

        from .sim.simulate import simulate

        sc = self._verify_scenario(st)
        return simulate(plant, replace(sc, duration_s=min(sc.duration_s, self.PLAN_PREDICT_S)), tuning=tuning).metrics

    def plan(self) -> list[dict]:
        """Every stage with its state and, for what moves the bench, the predicted current and feasibility."""
        from .tuning import Tuning, load_tuning
        from .twin import record_sweep

        start = self.spec.start_params()
        i_sat = start.bench.i_sat
        tune_rec = self.record(self.stage("tune"))
        ident_rec = self.record(self.stage("identify"))
        plant = load_params(ident_rec["outputs"]["identified"]) if ident_rec else start
        tuning = load_tuning(tune_rec["outputs"]["tuning"]) if tune_rec else Tuning.from_params(start, "mf", scheduled=True)
        rows = []
        for st in self.stages:
            row = {"stage": st.name, "done": self.record(st) is not None, "key": st.key}
            if st.name.startswith("sweep-"):
                sw = SweepSpec(**st.inputs["sweep"])
                quiet = start.replace()  # the sweep on the starting model (noise as its [sensors])
                df = record_sweep(
                    quiet,
                    seed=st.inputs["seed"],
                    duration_s=min(sw.duration_s, 10.0),
                    chirp=sw.chirp,
                    amplitude_deg=sw.amplitude_deg,
                    f0_hz=sw.f0_hz,
                    f1_hz=sw.f1_hz,
                    c_em=sw.c_em_N_s_m,
                )
                peak = float(df["i_in_A"].abs().max())
                row.update(
                    predicted_rms_current_A=float((df["i_in_A"] ** 2).mean() ** 0.5),
                    predicted_peak_current_A=peak,
                    feasible=peak < 0.9 * i_sat,
                    note="sweep on the starting parameters",
                )
            elif st.name.startswith(("verify-", "baseline-")):
                paper = st.name.startswith("baseline-")
                tun = Tuning.from_params(plant, "mf", scheduled=False) if paper else tuning
                m = self._plan_prediction(plant, st, tun)
                row.update(
                    predicted_rms_current_A=m["rms_current_A"],
                    predicted_peak_current_A=m["peak_current_A"],
                    predicted_peak_command_A=m["peak_command_A"],
                    predicted_fit_ratio_pct=m["fit_ratio_pct"],
                    feasible=bool(m["stable"] and m["saturated_pct"] <= 0.1),
                    note=(
                        "the paper's tuning (baseline; run only if the gate accepts it)"
                        if self.spec.verify_truth() is None
                        else "the paper's tuning (baseline; on the twin, run even where the gate refuses it, and said so)"
                    )
                    if paper
                    else "with the campaign's tuning"
                    if tune_rec
                    else "with the starting parameters' PID and G_d, G_p scheduled (no tuning yet)",
                )
            rows.append(row)
        return rows


# ------------------------------------------------------------------------------ the report
def render_report(c: Campaign, recs: dict) -> str:
    """One self-contained HTML page: figures embedded, no network (``campaign_report``)."""
    from .campaign_report import render

    return render(c, recs)
