"""Library field names said as this command line's options (errors.UserError.fields -> --flags)."""

from __future__ import annotations

import re

from ..errors import InfeasibleError, UserError

#: library field names (errors.UserError.fields) -> this command line's options
FLAGS = {
    "force": "--force",
    "override_gate": "--override-gate",
    "fmu": "--fmu",
    "accept_implausible": "--accept-implausible",
    "duration_s": "--duration",
    "seed": "--seed",
    "c_em_N_s_m": "--cem",
    "cem_profile": "--cem-profile",
    "road_file": "--road",
    "plant_differs": "--plant-differs",
    "params": "--params",
    "speed_kmh": "--speed-kmh",
    "road_class": "--road-class",
    "road_convention": "--road-convention",
    "compensation": "--compensation",
    "sensor_noise_deg": "--sensor-noise",
    "sensor_noise_N": "--sensor-noise",
    "scheduler": "--scheduler",
    "column_map": "--map",
    "resample": "--resample",
    "free": "--free",
    "bounds": "--bound",
    "sets": "--set",
    "reference": "--reference",
    "speed": "--speed",
    "bitrate": "--bitrate",
    "data_bitrate": "--data-bitrate",
    "clock": "--clock",
    "interface": "--interface",
    "channel": "--channel",
    "arm": "--arm",
    "log_path": "--log",
    "out_path": "--out",
    "build_dir": "--build",
    "priority": "--rt-priority",
    "cpu": "--cpu",
    "require": "--require-rt",
    "seconds": "--seconds",
    "angle_max_deg": "--angle-limit-deg",
    "pressure_max_bar": "--pressure-max-bar",
    "pressure_min_bar": "--pressure-min-bar",
    "amplitude_deg": "--amplitude-deg",
    "chirp": "--chirp",
    "f0_hz": "--f0-hz",
    "f1_hz": "--f1-hz",
    "monitor_port": "--monitor",
    "max_seconds": "--max-seconds",
    "transport": "--transport",
    "eds": "--eds",
    "work_budget_us": "--work-us",
    "target_fit_ratio_min_pct": "--target-g",
    "target_rms_current_max_A": "--target-rms",
    "target_peak_command_max_A": "--target-peak",
    "peak_command_max_fraction": "--peak-max-pct",
    "target_saturated_max_pct": "--target-saturated-pct",
    "target_delay_margin_min_ms": "--target-delay-ms",
    "validation": "--validate",
}


#: where a command spells a field differently from FLAGS
COMMAND_FLAGS = {"monitor": {"monitor_port": "--port"}}


def cli_message(exc: UserError | InfeasibleError, command: str | None = None) -> str:
    """The library's message with the fields it names said as this CLI's options (of ``command``):
    ``field = True`` is the bare flag, ``field = value`` and ``field value`` the flag and the value."""
    flags = {**FLAGS, **COMMAND_FLAGS.get(command or "", {})}
    msg = str(exc)
    for f in getattr(exc, "fields", ()):
        if f in flags:

            def as_option(m: re.Match[str], f: str = f) -> str:
                return flags[f] + ("" if m.group(1) in (None, " = True") else " ")

            msg = re.sub(rf"(?<![\w-]){re.escape(f)}(?!\w)( = True(?!\w)| = )?", as_option, msg)
    return msg
