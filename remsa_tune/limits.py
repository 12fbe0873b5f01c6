"""The watchdog's limit schema, written once: the limits the compiled real-time step compares the
readings and the current command with (``LIMITS``, its ``limits`` input, SI), the flags it returns
(``FLAGS``), which limit each flag checks (``FLAG_LIMIT``), and the operator's :class:`Limits`
(user units) with their hard bounds. A value module (layer 0): ``codegen`` emits the checks from it
and ``rig`` acts on the flags with it, so neither imports the other for the schema.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .errors import UserError
from .inputs import bounded
from .names import index_map
from .params import Params, TwinParams

#: the bench's lever-angle travel [deg]: the rig loop's watchdog stops the test beyond it (its default limit)
LEVER_ANGLE_LIMIT_DEG = 8.0

#: the compiled step's ``limits`` input, in order (SI)
LIMITS = ("angle_max_rad", "pressure_max_Pa", "pressure_min_Pa", "current_fault_A")
#: the compiled step's ``flags`` output, in order
FLAGS = ("angle_limit", "pressure_high", "pressure_low", "current_limit")
#: the limit each flag compares with (codegen's ``limit_flags`` is this table as expressions)
FLAG_LIMIT = {
    "angle_limit": "angle_max_rad",  # |lever angle| > limit
    "pressure_high": "pressure_max_Pa",  # max(p_a, p_b) > limit
    "pressure_low": "pressure_min_Pa",  # min(p_a, p_b) < limit
    "current_limit": "current_fault_A",  # |current command| > limit
}
LIMIT = index_map("Limit", LIMITS)
FLAG = index_map("Flag", FLAGS)


def _number(
    where: str, value, lo: float, hi: float, unit: str, why: str, integer: bool = False, open_lo: bool = True, open_hi: bool = False
) -> None:
    bounded(where.rsplit(" ", 1)[-1], value, lo, hi, unit, low_open=open_lo, high_open=open_hi, integer=integer, why=why, label=where)


def _signal_max(name: str) -> float:
    from .can_frames import database  # imported when limits are checked: cantools stays off the import path

    msg = database().get_message_by_name("SENSOR")
    maximum = msg.get_signal_by_name(name).maximum
    assert maximum is not None, f"the DBC gives SENSOR.{name} no maximum"
    return float(maximum)


@dataclass(frozen=True)
class Limits:
    """The watchdog's limits on the readings and the current command (the compiled step flags them)."""

    angle_max_deg: float = LEVER_ANGLE_LIMIT_DEG  # |lever angle|
    pressure_max_bar: float = 60.0  # over-pressure, either line
    pressure_min_bar: float = 2.0  # cavitation, either line
    current_fault_A: float | None = None  # |current command| for current_ticks; None: the drive's rating

    def hard_bounds(self, params: Params) -> dict:
        """name -> (low, high, unit, why): what the parameter file and the DBC allow."""
        p0 = (params.twin or TwinParams()).precharge_bar
        return {
            "angle_max_deg": (0.0, _signal_max("SNS_LeverAngle"), "deg", "the SENSOR frame's lever-angle range"),
            "pressure_max_bar": (
                p0,
                _signal_max("SNS_PressureA"),
                "bar",
                f"above the {p0:g} bar pre-charge, below the SENSOR frame's range",
            ),
            "pressure_min_bar": (0.0, p0, "bar", f"above 0, below the {p0:g} bar pre-charge"),
            "current_fault_A": (0.0, params.drive.i_rated, "A", "at most the drive's rating, drive.i_rated"),
        }

    def checked(self, params: Params) -> Limits:
        """These limits if finite and within the hard bounds, else a UserError naming the field; and
        the parameter file's drive limit i_sat within the drive's rating (what goes on the bus)."""
        from .params import drive_cmd_range_A

        rated = params.drive.i_rated
        frame = "drive.i_rated = {value!r} A is above what the DRIVE_CMD frame carries (±{hi:g} A, data/remsa_rig.dbc)"
        bounded("i_rated", rated, hi=drive_cmd_range_A(), say=frame, fields=())
        if params.bench.i_sat > rated:
            raise UserError(
                f"bench.i_sat = {params.bench.i_sat:g} A is above the drive's rating drive.i_rated = {rated:g} A: "
                "the bench cannot be commanded beyond it",
            )
        lim = self if self.current_fault_A is not None else Limits(self.angle_max_deg, self.pressure_max_bar, self.pressure_min_bar, rated)
        for name, (lo, hi, unit, why) in lim.hard_bounds(params).items():
            _number(name, getattr(lim, name), lo, hi, unit, why, open_hi=name != "current_fault_A")
        if not lim.pressure_min_bar < lim.pressure_max_bar:
            raise UserError(
                f"pressure_min_bar {lim.pressure_min_bar:g}: must be below pressure_max_bar {lim.pressure_max_bar:g}",
                "pressure_min_bar",
                "pressure_max_bar",
            )
        return lim

    def vector(self) -> list[float]:
        """The compiled step's ``limits`` input, in LIMITS order (SI)."""
        assert self.current_fault_A is not None, "vector() of checked() limits (current_fault_A resolved)"
        si = {
            "angle_max_rad": math.radians(self.angle_max_deg),
            "pressure_max_Pa": self.pressure_max_bar * 1e5,
            "pressure_min_Pa": self.pressure_min_bar * 1e5,
            "current_fault_A": self.current_fault_A,
        }
        return [si[n] for n in LIMITS]
