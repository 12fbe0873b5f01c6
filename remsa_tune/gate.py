"""The deployment gate: what a tuning must show before its code goes on a bench.

``check`` evaluates a tuning on a plant (a parameter file: nominal, identified, or the bench's
own) at each load and returns every figure with its limit; ``require`` raises
:class:`GateRefused` (exit code 1, one line naming the load and the figure) when one fails.
``codegen`` and ``run`` call ``require`` unless the gate is overridden (``override_gate``), and record the
override. The figures:

* the linearised HiL loop is stable at the load (poles of the one model, ``analysis``);
* the delay margin at the drive input >= ``delay_margin_min_s`` (``margins``, python-control);
* the RMS current predicted WITH the parameter file's sensor noise ([sensors]: noise and
  quantisation) on the scenario's road <= the budget (the tuning's own, stored by optimise,
  else ``rms_budget_A``; plus 5 % for the run's road seed): a 20 s run of the one nonlinear model (``simulate``: seal friction
  and its feed-forward, drive lag, saturation), beside the linear covariance's figure; the
  same run's share of time at the drive limit <= the tuning's ``limits.saturated_max_pct`` (0.01 %
  without one), and its commanded peak current <= the tuning's ``limits.peak_command_max_fraction``
  of the plant's i_sat (the constraint ``optimise --robust`` tuned it under), or 60 % of i_sat for a
  tuning that records none (the drive's limit is a protection, never part of the design);
* the controller is sane in discrete time: the forward-Euler derivative filter has N*Ts <= 0.5,
  and every G_d pole lies below ``max_gd_pole_nyquist`` x the Nyquist frequency pi/Ts.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

from .errors import InfeasibleError
from .params import Params
from .scenario import DEFAULT_ROAD, Road
from .verdict import PEAK_SHARE_OF_ISAT


class GateRefused(InfeasibleError):
    """A tuning that must not be deployed; the message names the load and the figure. Exit 1."""


@dataclass(frozen=True)
class GateLimits:
    delay_margin_min_s: float = 1e-3
    rms_budget_A: float = 12.0  # used when the tuning carries no budget of its own
    max_n_ts: float = 0.5
    max_gd_pole_nyquist: float = 0.8
    max_saturated_pct: float = 0.01  # share of the predicted run with the command beyond +-i_sat
    #: the commanded current's peak stays within this fraction of i_sat for a tuning that records no
    #: constraint of its own (``Tuning.limits``): a design that needs the drive's own limit to work is
    #: a bug. The verdict's target (remsa_tune.verdict.PEAK_SHARE_OF_ISAT), and optimise's default
    peak_command_fraction: float = PEAK_SHARE_OF_ISAT
    #: allowance on the RMS budget for the predicting run's road seed (one 20 s run varies by a few %)
    rms_tolerance: float = 0.05


@dataclass(frozen=True)
class Check:
    name: str  # what is checked, with its unit in the name
    c_em_N_s_m: float | None
    value: float
    limit: float
    ok: bool

    def line(self) -> str:
        where = f" at c_em = {self.c_em_N_s_m:g} N*s/m" if self.c_em_N_s_m is not None else ""
        return f"{self.name}{where} is {self.value:.4g}, limit {self.limit:.4g}"


@dataclass
class GateReport:
    checks: list = field(default_factory=list)
    sensor_noise: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return all(c.ok for c in self.checks)

    @property
    def failures(self) -> list:
        return [c for c in self.checks if not c.ok]

    def as_dict(self) -> dict:
        def clean(v):
            return None if isinstance(v, float) and not math.isfinite(v) else v

        return {
            "ok": self.ok,
            "sensor_noise": self.sensor_noise,
            "checks": [{k: clean(v) for k, v in asdict(c).items()} for c in self.checks],
        }


def gd_poles_rad_s(gd: dict) -> list[float]:
    """|poles| of G_d (eq 16): p3, p4 and the pair's natural frequency sqrt(a4) [rad/s]."""
    return [abs(gd["p3"]), abs(gd["p4"]), math.sqrt(abs(gd["a4"]))]


def peak_limits(tuning, plant: Params, limits: GateLimits | None = None) -> tuple[float, float]:
    """(commanded peak [A], time at the limit [%]) the gate holds ``tuning``'s build to on ``plant``:
    the constraint the tuning was made under (its ``limits``), else the defaults of ``limits``."""
    lim = limits or GateLimits()
    own = getattr(tuning, "limits", None) or {}
    frac = float(own.get("peak_command_max_fraction", lim.peak_command_fraction))
    return frac * plant.bench.i_sat, float(own.get("saturated_max_pct", lim.max_saturated_pct))


def check(tuning, plant: Params, c_ems, *, road: Road = DEFAULT_ROAD, limits: GateLimits | None = None) -> GateReport:
    """Every gate figure of ``tuning`` on ``plant`` at the loads ``c_ems``. Never raises on a figure."""
    from . import analysis
    from .covariance import expected_performance
    from .margins import margins
    from .models import road as road_model
    from .sim.simulate import Scenario, simulate
    from .tuning import controller_setup

    lim = limits or GateLimits()
    Ts = plant.controller.Ts
    rep = GateReport(sensor_noise={"angle_std_deg": plant.sensors.angle_std_deg, "force_std_N": plant.sensors.force_std_N})
    n_ts = tuning.pid["N"] * Ts
    rep.checks.append(Check("derivative filter N*Ts", None, n_ts, lim.max_n_ts, n_ts <= lim.max_n_ts))
    top = max(gd_poles_rad_s(tuning.gd)) / (math.pi / Ts)
    rep.checks.append(Check("fastest G_d pole / Nyquist", None, top, lim.max_gd_pole_nyquist, top <= lim.max_gd_pole_nyquist))
    budget = float((tuning.objective or {}).get("rms_budget_A") or lim.rms_budget_A) * (1 + lim.rms_tolerance)
    b, om, scale = road_model.coefficients(plant, *road)
    noise = (math.radians(plant.sensors.angle_std_deg), plant.sensors.force_std_N)
    peak_max, sat_max = peak_limits(tuning, plant, lim)
    for c in c_ems:
        pl, md = controller_setup(plant, tuning.compensation, c, tuning)
        unstable = analysis.unstable_poles(analysis.hil_poles(pl, tuning.compensation, c, road[1], model=md))
        worst = max((p.s.real for p in unstable), default=0.0)
        rep.checks.append(Check("unstable poles' largest real part [1/s]", c, worst, 0.0, not unstable))
        if unstable:
            continue
        m = margins(pl, md, tuning.compensation, c, b, om)
        rep.checks.append(
            Check("delay margin [s]", c, m.delay_margin_s, lim.delay_margin_min_s, m.delay_margin_s >= lim.delay_margin_min_s)
        )
        lin = expected_performance(pl, md, tuning.compensation, c, b, om, scale, noise)["rms_current_A"]
        run = simulate(
            plant,
            Scenario(c_em_N_s_m=c, road_class=road[0], speed_kmh=road[1], road_convention=road[2], duration_s=20.0, seed=0),
            tuning=tuning,
        ).metrics
        rms = max(lin, run["rms_current_A"]) if math.isfinite(run["rms_current_A"]) else math.inf
        rep.checks.append(Check("predicted RMS current with sensor noise [A]", c, rms, budget, rms <= budget))
        sat = run["saturated_pct"] if math.isfinite(run["saturated_pct"]) else 100.0
        rep.checks.append(Check("predicted time at the drive limit [%]", c, sat, sat_max, sat <= sat_max))
        peak = run.get("peak_command_A", run.get("peak_current_demand_A", math.inf))
        peak = peak if math.isfinite(peak) else math.inf
        rep.checks.append(Check("predicted commanded peak current [A]", c, peak, peak_max, peak <= peak_max))
    return rep


def require(report: GateReport) -> None:
    """Raise GateRefused with the first failing figure (the others follow on the same line)."""
    if report.ok:
        return
    fails = report.failures
    more = f" (and {len(fails) - 1} more)" if len(fails) > 1 else ""
    raise GateRefused(
        f"deployment refused: {fails[0].line()}{more}; override_gate = True deploys it anyway and records that", "override_gate"
    )
