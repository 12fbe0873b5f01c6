"""One value type per concept: the default road is written once, and JSON is written strictly."""

from __future__ import annotations

import inspect
import json
import math

import numpy as np
import pytest

from remsa_tune import capability, gate
from remsa_tune.cli import build_parser
from remsa_tune.optimise.robust import RobustOptions
from remsa_tune.params import PAPER_LOADS_N_S_M
from remsa_tune.reports.output import to_json
from remsa_tune.scenario import DEFAULT_ROAD, Road, Scenario


def _refuse_constant(token):
    raise ValueError(f"not JSON: {token}")


def test_the_default_road_is_the_papers_operating_point():
    assert Road() == DEFAULT_ROAD == ("B", 70.0, "paper")
    assert Scenario().road == DEFAULT_ROAD
    assert Scenario(road_class="C", speed_kmh=90.0).road == Road("C", 90.0, "paper")


def test_every_default_road_is_the_one_road():
    """The library's defaults (Scenario, RobustOptions, capability_map, gate.check) and the CLI's agree."""
    opts = RobustOptions()
    assert (opts.road_class, opts.speed_kmh, opts.road_convention) == DEFAULT_ROAD
    assert inspect.signature(capability.capability_map).parameters["convention"].default == DEFAULT_ROAD.road_convention
    assert inspect.signature(gate.check).parameters["road"].default == DEFAULT_ROAD
    parser = build_parser()
    sc = Scenario()
    for argv in (["simulate"], ["run", "--tuning", "t.json"], ["optimise"]):
        a = parser.parse_args(argv)
        assert (a.road_class, a.speed_kmh, a.road_convention) == DEFAULT_ROAD, argv
    a = parser.parse_args(["simulate"])
    assert (a.cem, a.compensation, a.duration, a.seed) == (sc.c_em_N_s_m, sc.compensation, sc.duration_s, sc.seed)
    assert parser.parse_args(["capability"]).road_convention == DEFAULT_ROAD.road_convention
    # one grid: the library's capability_map and `remsa-tune capability` map the same classes and speeds
    sig, a = inspect.signature(capability.capability_map).parameters, parser.parse_args(["capability"])
    assert tuple(a.classes) == tuple(sig["classes"].default) == ("A", "B", "C", "D")
    assert tuple(a.speeds) == tuple(sig["speeds_kmh"].default) == (10.0, 20.0, 30.0, 50.0, 70.0, 90.0, 130.0)
    # one declaration of the load list: analyse and optimise default to the paper's four loads
    assert parser.parse_args(["analyse"]).cem == parser.parse_args(["optimise"]).cem == list(PAPER_LOADS_N_S_M)


def test_json_has_no_nan_or_infinity_tokens():
    """Non-finite numbers become explicit nulls; numpy scalars and arrays plain numbers and lists."""
    obj = {
        "nan": float("nan"),
        "inf": -math.inf,
        "np": np.float32(np.inf),
        "i": np.int64(3),
        "b": np.bool_(True),
        "a": np.array([1.0, np.nan]),
        "nested": [{"x": (np.nan, 2)}],
    }
    text = to_json(obj)
    back = json.loads(text, parse_constant=_refuse_constant)
    assert back == {"nan": None, "inf": None, "np": None, "i": 3, "b": True, "a": [1.0, None], "nested": [{"x": [None, 2]}]}


def test_a_value_json_cannot_write_is_refused():
    with pytest.raises(TypeError):
        to_json({"x": object()})
