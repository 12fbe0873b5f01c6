"""The value types of a HiL test: the road (:class:`Road`) and a whole test (:class:`Scenario`),
with their defaults and their bounds. A value module (layer 0): it imports no model and no engine,
so the tuning file, the simulation engine, the rig and the front ends all share one definition.
``sim.simulate`` re-exports both for the callers that import them from there.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from .cem_profile import CemProfile
from .errors import UserError
from .inputs import bounded

if TYPE_CHECKING:
    from .params import Params

#: ISO 8608 geometric-mean displacement PSD G_d(n0) per class [m^3], n0 = 0.1 cycles/m.
ISO8608_GD_N0 = {c: 16e-6 * 4**i for i, c in enumerate("ABCDEFGH")}
#: the road's two amplitude conventions (models/road.py says what each one means)
CONVENTIONS = ("iso8608", "paper")


class Road(NamedTuple):
    """The road of a test: ISO 8608 class, vehicle speed [km/h] and amplitude convention.

    The defaults are the paper's operating point (class B at 70 km/h, eq (14) as printed); every
    default road in the library and the command line is this one. A tuple, so ``(class, speed,
    convention)`` works wherever a Road does.
    """

    road_class: str = "B"
    speed_kmh: float = 70.0
    road_convention: str = "paper"


#: the default road (the paper's operating point)
DEFAULT_ROAD = Road()

#: the default grid of a capability map (``capability.capability_map`` and `remsa-tune capability`):
#: ISO 8608 classes x vehicle speeds [km/h], the low speeds included (class A saturates above ~30 km/h)
MAP_CLASSES = ("A", "B", "C", "D")
MAP_SPEEDS_KMH = (10.0, 20.0, 30.0, 50.0, 70.0, 90.0, 130.0)


@dataclass(frozen=True)
class Scenario:
    """One HiL test: REmSA load, compensation, road and duration (SI units, speed in km/h)."""

    c_em_N_s_m: float = 0.0
    compensation: str = "mf"
    road_class: str = DEFAULT_ROAD.road_class
    speed_kmh: float = DEFAULT_ROAD.speed_kmh
    road_convention: str = DEFAULT_ROAD.road_convention
    duration_s: float = 20.0
    seed: int = 0
    #: seed of the sensor noise's own stream; None: the road seed's (``seed``). The CLI's simulate passes
    #: its --noise-seed (default 0, as run, sweep and twin), so there a new --seed changes only the road
    noise_seed: int | None = None
    #: std of the lever-angle [deg] and load-cell [N] readings the real-time side gets (white);
    #: None: the plant's [sensors] table, noise and quantisation (params.SensorParams)
    sensor_noise_deg: float | None = None
    sensor_noise_N: float | None = None
    #: c_em over the run (a square wave, a skyhook-like law, a file); None: c_em_N_s_m throughout
    cem_profile: CemProfile | None = None
    #: a road profile file (``road_file``: z_road over time or distance); None: the seeded ISO 8608 road
    road_file: str | None = None

    def cem_samples(self, n: int, Ts: float) -> np.ndarray:
        """The REmSA damping [N*s/m] of every tick."""
        return (self.cem_profile or CemProfile.constant(self.c_em_N_s_m)).samples(n, Ts)

    @property
    def road(self) -> Road:
        """This test's road."""
        return Road(self.road_class, self.speed_kmh, self.road_convention)

    def sensor_noise(self, plant: Params) -> tuple[float, float]:
        """(angle [deg], force [N]) noise std of this scenario on ``plant``."""
        sn = plant.sensors
        return (
            sn.angle_std_deg if self.sensor_noise_deg is None else self.sensor_noise_deg,
            sn.force_std_N if self.sensor_noise_N is None else self.sensor_noise_N,
        )

    def validate(self) -> Scenario:
        """This scenario if every field is usable; else one UserError naming the field."""
        if not isinstance(self.compensation, str) or not self.compensation:
            # which names are modes is the registry's (models.modes), checked where the model is built
            raise UserError(f"compensation {self.compensation!r}: must be the name of a compensation mode", "compensation")
        if not isinstance(self.road_class, str) or self.road_class.strip().upper() not in ISO8608_GD_N0:
            raise UserError(f"road_class {self.road_class!r}: unknown ISO 8608 class (use one of A-H)", "road_class")
        if self.road_convention not in CONVENTIONS:
            raise UserError(f"road_convention {self.road_convention!r}: unknown (use one of {', '.join(CONVENTIONS)})", "road_convention")
        _bounded("speed_kmh", self.speed_kmh, MIN_SPEED_KMH, MAX_SPEED_KMH, "km/h")
        _bounded("c_em_N_s_m", self.c_em_N_s_m, 0.0, MAX_CEM_N_S_M, "N*s/m")
        _bounded(
            "duration_s",
            self.duration_s,
            0.0,
            MAX_DURATION_S,
            "s",
            low_open=True,
            why=" (one run holds every sample in memory; split longer tests)",
        )
        if self.cem_profile is not None:
            self.cem_profile.validate()
        if self.sensor_noise_deg is not None:  # None: the plant's [sensors]
            _bounded("sensor_noise_deg", self.sensor_noise_deg, 0.0, 10.0, "deg")
        if self.sensor_noise_N is not None:
            _bounded("sensor_noise_N", self.sensor_noise_N, 0.0, 1e5, "N")
        for name in ("seed", "noise_seed"):
            v = getattr(self, name)
            if name == "noise_seed" and v is None:  # None: the road seed's stream
                continue
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 0 <= v < 2**63:
                raise UserError(f"{name} {v!r}: must be an integer from 0 to 2**63-1", name)
        return self


#: bounds of a scenario: a test longer than an hour at 4 kHz (14.4 M samples, ~2 GB of history)
#: does not fit one in-memory run; speeds and loads beyond these are no road and no damper.
MAX_DURATION_S = 3600.0
MAX_SPEED_KMH = 400.0
MIN_SPEED_KMH = 1.0  # below walking pace the road filter's pole and gain vanish: no road to follow
MAX_CEM_N_S_M = 1e6


def _bounded(name: str, v, lo: float, hi: float, unit: str, low_open: bool = False, why: str = "") -> None:
    rel = ">" if low_open else ">="
    say = f"{{label}} = {{value!r}}: must be a number {rel} {{lo:g}} and <= {{hi:g}} {{unit}}{why}"
    bounded(name, v, lo, hi, unit, low_open=low_open, say=say)
