"""Figures fit for a paper: 300 dpi PNG with an SVG beside it, limit lines where the legend names
them, fixed number formats, honest pole notes, a capability map whose infeasible cells are visible."""

from __future__ import annotations

import re

import numpy as np
import pytest
from PIL import Image

from remsa_tune import params as P
from remsa_tune.analysis import Pole
from remsa_tune.reports import plots
from remsa_tune.sim.simulate import Scenario, simulate


@pytest.fixture(scope="module")
def short_run():
    return simulate(P.nominal(), Scenario(road_convention="paper", duration_s=1.0, seed=0))


def _svg_text(path) -> str:
    return plots.svg_path(path).read_text(encoding="utf-8")


def test_a_figure_is_a_300_dpi_png_with_an_svg_beside_it(short_run, tmp_path):
    p = plots.tracking(short_run, tmp_path / "t.png", i_sat_A=70.0)
    with Image.open(p) as im:
        assert im.format == "PNG" and round(im.info["dpi"][0]) == 300
    svg = _svg_text(p)
    assert svg.lstrip().startswith("<?xml") and "<svg" in svg


def test_tracking_draws_the_limit_lines_its_legend_names(short_run, tmp_path):
    """With i_sat and a peak target the legend names '±i_sat = 70 A' and '±peak target 42 A'; without
    them it names neither (a legend entry never promises lines that are not drawn)."""
    with_lines = _svg_text(plots.tracking(short_run, tmp_path / "a.png", i_sat_A=70.0, peak_target_A=42.0))
    assert "±i_sat = 70 A" in with_lines and "±peak target 42 A" in with_lines
    bare = _svg_text(plots.tracking(short_run, tmp_path / "b.png"))
    assert "i_sat" not in bare and "peak target" not in bare
    # two extra horizontal lines per limit: the SVG holds more line paths with the limits than without
    assert with_lines.count("<path") > bare.count("<path")


def test_sensor_noise_is_printed_at_a_fixed_precision(short_run, tmp_path):
    sc = Scenario(road_convention="paper", sensor_noise_deg=0.00201019, sensor_noise_N=2.0137)
    assert plots.noise_text(sc.sensor_noise_deg, sc.sensor_noise_N) == "0.0020 deg / 2.01 N"
    assert "0.00201019" not in plots.scenario_caption(sc)


def test_the_pole_note_counts_pairs_once_and_says_whether_the_hidden_poles_are_stable():
    shown = [Pole(complex(-3.0, 2 * np.pi * 12.0))]
    hidden = [Pole(complex(-3.0, -2 * np.pi * 12.0)), Pole(complex(-17798.0, 0.0)), Pole(complex(-0.004, 2 * np.pi * 50))]
    note = plots._outside_note(hidden, shown, width=500)
    assert note.startswith("2 more pole(s) outside these axes") and "all stable" in note
    assert "-0 " not in note and "real part -17798 to -0.00 1/s" not in note
    assert "UNSTABLE" in plots._outside_note([Pole(complex(3.0, 2 * np.pi * 20))], shown)
    assert plots._outside_note(hidden[:1], shown).startswith("every pole is inside")


def test_capability_map_hatches_infeasible_cells_and_labels_both_axes(tmp_path):
    from remsa_tune.capability import plot_map

    rows = [
        {"road_class": "A", "speed_kmh": 30.0, "c_em_N_s_m": 0.0, "feasible": True, "fit_ratio_pct": 97.1, "rms_current_A": 3.0},
        {"road_class": "A", "speed_kmh": 70.0, "c_em_N_s_m": 0.0, "feasible": True, "fit_ratio_pct": 96.9, "rms_current_A": 5.0},
        {"road_class": "B", "speed_kmh": 30.0, "c_em_N_s_m": 0.0, "feasible": True, "fit_ratio_pct": 97.0, "rms_current_A": 6.0},
        {
            "road_class": "B",
            "speed_kmh": 70.0,
            "c_em_N_s_m": 0.0,
            "feasible": False,
            "fit_ratio_pct": None,
            "rms_current_A": 30.0,
            "peak_command_A": 115.0,
        },
    ]
    svg = _svg_text(plot_map(rows, tmp_path / "m.png", 0.0, "test map"))
    assert "<pattern" in svg  # the hatch of the infeasible cell
    assert "road class (ISO 8608)" in svg and "vehicle speed [km/h]" in svg and "A RMS" in svg
    assert "SATURATES" in svg and "115 A peak" in svg
    # the colour scale spans the cells' own range (96.9 to 97.1 %), not 80-100 %
    ticks = [float(t) for t in re.findall(r">(9[67]\.\d+)<", svg)]
    assert ticks and min(ticks) >= 96.85 and max(ticks) <= 97.15


def test_the_layout_is_done_once_and_the_png_is_what_savefig_writes(tmp_path):
    """plots._save lays a figure out once, at the PNG's 300 dpi, and draws the PNG and the SVG from
    that one layout: the PNG is byte for byte the file savefig's own constrained layout writes, and
    the SVG is drawn at the positions of that layout."""

    def figure():
        fig = plots._figure(figsize=(6, 4))
        axes = fig.subplots(2, 1, sharex=True)
        f = np.logspace(0, np.log10(30), 60)
        axes[0].semilogx(f, -20 * np.log10(f), label="a long legend label, measured")
        axes[1].semilogx(f, -90 * np.ones_like(f))
        axes[0].set_ylabel("magnitude [dB]")
        axes[1].set_xlabel("frequency [Hz]")
        axes[0].legend()
        fig.suptitle("a title\non two lines")
        return fig

    ours, theirs = figure(), figure()
    plots._save(ours, tmp_path / "ours.png")
    theirs.savefig(tmp_path / "theirs.png", dpi=plots.PNG_DPI, format="png")
    assert (tmp_path / "ours.png").read_bytes() == (tmp_path / "theirs.png").read_bytes()
    assert [ax.get_position().bounds for ax in ours.axes] == [ax.get_position().bounds for ax in theirs.axes]
    assert "a long legend label, measured" in _svg_text(tmp_path / "ours.png")
