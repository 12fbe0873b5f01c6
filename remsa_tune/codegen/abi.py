"""The generated step's ABI constants, shared by the generator (``build``), its ctypes binding and the
FMU wrapper: the measurements the step samples and the compiler flags of its library."""

from __future__ import annotations

from ..models.hil import MEASUREMENTS
from ..names import index_map

CFLAGS = ["-O2", "-fPIC"]
#: the compiled step's meas input: what the real-time side samples, then the two line pressures
RT_MEASUREMENTS = (*MEASUREMENTS, "p_a_Pa", "p_b_Pa")
M = index_map("Measurement", RT_MEASUREMENTS)
