"""`codegen --fmu`: the FMI 2.0 co-simulation FMU of the real-time step, checked by fmpy (a third-party FMI
library): validate_fmu finds no problems, and simulate_fmu driven by the sensor values of a `simulate` run
gives that run's drive current to 1e-9 over the whole run (the FMU runs the same generated C)."""

import json
import zipfile

import fmpy
import numpy as np
import pytest
from fmpy.validation import validate_fmu

from remsa_tune import params as P
from remsa_tune.codegen.binding import RtStep
from remsa_tune.models import road
from remsa_tune.sim.simulate import Scenario, simulate
from remsa_tune.tuning import Tuning

from conftest import assert_one_line_error, run_cli

PRECHARGE_PA = (P.nominal().twin or P.TwinParams()).precharge_bar * 1e5  # the lines' static pressure


@pytest.fixture(scope="module")
def fmu_build(tmp_path_factory):
    """`codegen tuning.json --out b --cem 500 --fmu --json` on the paper tuning (G_p scheduled, so its
    constants are designed at the build's c_em): (folder, JSON, tuning)."""
    d = tmp_path_factory.mktemp("fmu")
    tf = Tuning.from_params(P.nominal(), "mf", scheduled=True).write(d / "tuning.json")
    import contextlib
    import io

    from remsa_tune.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(["codegen", str(tf), "--out", str(d / "b"), "--cem", "500", "--fmu", "--json"])
    assert code == 0, err.getvalue()
    return d / "b", json.loads(out.getvalue()), tf


def _fmu(folder, rep):
    return folder / rep["manifest"]["fmu"]["file"]


def test_fmu_is_valid_fmi2_cosimulation_carrying_its_sources(fmu_build):
    folder, rep, _ = fmu_build
    fmu = _fmu(folder, rep)
    assert validate_fmu(str(fmu)) == []
    md = fmpy.read_model_description(str(fmu))
    assert md.fmiVersion == "2.0" and md.coSimulation is not None and md.modelExchange is None
    assert float(md.defaultExperiment.stepSize) == P.nominal().controller.Ts
    v = {x.name: x for x in md.modelVariables}
    for n in ("theta_l_rad", "F_p_N", "p_a_Pa", "p_b_Pa", "c_em_N_s_m", "w"):
        assert v[n].causality == "input", n
    assert v["theta_l_rad"].unit == "rad" and v["F_p_N"].unit == "N" and float(v["p_a_Pa"].start) == PRECHARGE_PA
    for n in ("i_in_A", "y.theta_ref_rad", "flag.angle_limit", "flag.current_limit", "any_flag"):
        assert v[n].causality == "output", n
    assert v["limit.current_fault_A"].causality == "parameter" and v["limit.current_fault_A"].variability == "tunable"
    dig = v["tuning_digest"]
    assert dig.type == "String" and dig.causality == "parameter" and dig.start == rep["manifest"]["tuning_digest"]
    names = zipfile.ZipFile(fmu).namelist()
    assert f"binaries/linux64/{md.coSimulation.modelIdentifier}.so" in names
    fn = rep["manifest"]["function"]
    for f in ("remsa_fmu.c", f"{fn}.c", "remsa_rt_data.c", "remsa_rt_data.h", "fmi2Functions.h"):
        assert f"sources/{f}" in names, f
    # the step inside is the build's own generated C, byte for byte
    z = zipfile.ZipFile(fmu)
    assert z.read(f"sources/{fn}.c") == (folder / f"{fn}.c").read_bytes()
    assert rep["manifest"]["files"][fmu.name]  # hashed in the manifest like every other file


def test_fmu_simulated_by_fmpy_gives_the_step_current_of_a_simulate_run(fmu_build):
    """A 1 s `simulate` run at c_em = 500 (ideal sensors, so its recorded angle and force are what the step
    read): fmpy drives the FMU with those readings and the road samples, one doStep per tick; its current
    equals the run's to 1e-9, and the build's own library (codegen.binding) agrees too."""
    folder, rep, tf = fmu_build
    from remsa_tune.tuning import load_tuning

    tuning, plant = load_tuning(tf), P.nominal()
    Ts = plant.controller.Ts
    sc = Scenario(c_em_N_s_m=500.0, duration_s=1.0, seed=7, sensor_noise_deg=0.0, sensor_noise_N=0.0)
    run = simulate(plant, sc, tuning=tuning)
    s, n = run.signals, run.n_steps
    _, _, scale = road.coefficients(plant, sc.road_class, sc.speed_kmh, sc.road_convention)
    w = road.white_noise(n, sc.seed) * scale
    assert np.max(np.abs(s["i_in_A"])) > 5.0  # a run that exercises the loop

    # sample k is held from tick k on: stamped half a tick early, so fmpy's hold picks it at t = k Ts
    t = np.maximum((np.arange(n) - 0.5) * Ts, 0.0)
    cols = {"theta_l_rad": s["theta_l_rad"], "F_p_N": s["F_p_N"], "p_a_Pa": np.full(n, PRECHARGE_PA)}
    cols |= {"p_b_Pa": np.full(n, PRECHARGE_PA), "w": w, "c_em_N_s_m": np.full(n, sc.c_em_N_s_m)}
    signals = np.zeros(n, dtype=[("time", float), *((k, float) for k in cols)])
    signals["time"] = t
    for k, v in cols.items():
        signals[k] = v
    res = fmpy.simulate_fmu(
        str(_fmu(folder, rep)),
        start_time=0.0,
        stop_time=n * Ts,
        step_size=Ts,
        output_interval=Ts,
        input=signals,
        output=["i_in_A", "y.i_in_A", "any_flag"],
        fmi_type="CoSimulation",
    )
    assert len(res) == n + 1  # the start, then one row after each tick
    i_fmu = res["i_in_A"][1:]  # the current of tick k is the output after doStep k
    assert np.max(np.abs(i_fmu - s["i_in_A"])) <= 1e-9
    assert np.array_equal(res["y.i_in_A"][1:], i_fmu) and not res["any_flag"].any()

    rt = RtStep.from_build(folder)
    i_lib = np.array([rt.step(s["theta_l_rad"][k], s["F_p_N"][k], PRECHARGE_PA, PRECHARGE_PA, w[k]) for k in range(n)])
    assert np.max(np.abs(i_fmu - i_lib)) <= 1e-9


def test_fmu_flags_follow_the_watchdog_limits(fmu_build):
    """An angle beyond the limit parameter raises flag.angle_limit and any_flag; raising the (tunable) limit
    clears that flag (the current the big angle error asks for may still trip current_limit: any_flag is
    the OR of the four)."""
    folder, rep, _ = fmu_build
    fmu = str(_fmu(folder, rep))
    md = fmpy.read_model_description(fmu)
    lim = float(next(v.start for v in md.modelVariables if v.name == "limit.angle_max_rad"))
    Ts = float(md.defaultExperiment.stepSize)
    sig = np.array([(0.0, 2 * lim), (4 * Ts, 2 * lim)], dtype=[("time", float), ("theta_l_rad", float)])
    flags = ["flag.angle_limit", "flag.pressure_high", "flag.pressure_low", "flag.current_limit"]
    kw = dict(stop_time=4 * Ts, step_size=Ts, output_interval=Ts, input=sig, output=[*flags, "any_flag"])
    r = fmpy.simulate_fmu(fmu, **kw)
    assert r["flag.angle_limit"][1:].all() and r["any_flag"][1:].all()
    r = fmpy.simulate_fmu(fmu, start_values={"limit.angle_max_rad": 3 * lim}, **kw)
    assert not r["flag.angle_limit"].any()
    assert np.array_equal(r["any_flag"], np.any([r[f] for f in flags], axis=0))


def test_fmu_into_a_folder_that_is_not_empty_is_refused_without_force(fmu_build, capsys):
    folder, _, tf = fmu_build
    before = sorted(p.name for p in folder.iterdir())
    code, _, err = run_cli(capsys, "codegen", tf, "--out", folder, "--fmu")
    assert_one_line_error(code, err, "--force")
    assert sorted(p.name for p in folder.iterdir()) == before


@pytest.fixture(scope="module")
def preview_fmu(tmp_path_factory):
    """`codegen tuning.json --cem 500 --fmu` on a preview tuning (lead 2 ms): the step takes H samples
    ahead and a valid flag."""
    from remsa_tune.cli import main
    from remsa_tune.tuning import load_tuning

    d = tmp_path_factory.mktemp("fmu_preview")
    params = P.nominal().replace("preview fmu test", preview_lead_s=0.002)
    tf = Tuning.from_params(params, "preview", scheduled=True).write(d / "tuning.json")
    assert main(["codegen", str(tf), "--out", str(d / "b"), "--cem", "500", "--fmu"]) == 0
    return d / "b", json.loads((d / "b" / "manifest.json").read_text()), load_tuning(tf), params


def test_preview_fmu_takes_the_samples_ahead_and_gives_the_step_current(preview_fmu):
    """A preview mode's FMU has one input per road sample of the step's road input (w, w_ahead[1..H],
    preview_valid, in the step's order), passes fmpy's validation, and driven with a `simulate` run's
    readings and that run's road window it gives the run's drive current to 1e-9 at every tick."""
    from remsa_tune.road_file import road_sequence

    folder, man, tuning, params = preview_fmu
    H = man["n_preview"]
    assert H > 0
    fmu = str(folder / man["fmu"]["file"])
    assert validate_fmu(fmu) == []
    md = fmpy.read_model_description(fmu)
    road_in = ["w", *(f"w_ahead[{j}]" for j in range(1, H + 1)), "preview_valid"]
    inputs = [v.name for v in md.modelVariables if v.causality == "input"]
    assert inputs == ["theta_l_rad", "F_p_N", "p_a_Pa", "p_b_Pa", *road_in, "c_em_N_s_m"]

    Ts = params.controller.Ts
    sc = Scenario(c_em_N_s_m=500.0, duration_s=1.0, seed=7, sensor_noise_deg=0.0, sensor_noise_N=0.0)
    run = simulate(params, sc, tuning=tuning)
    s, n = run.signals, run.n_steps
    W, _, _, _ = road_sequence(sc, tuning.plant(params), n, H)
    assert W[:, -1].all() and np.max(np.abs(s["i_in_A"])) > 5.0  # the preview is valid throughout; the loop works
    t = np.maximum((np.arange(n) - 0.5) * Ts, 0.0)
    cols = {"theta_l_rad": s["theta_l_rad"], "F_p_N": s["F_p_N"], "p_a_Pa": np.full(n, PRECHARGE_PA)}
    cols |= {"p_b_Pa": np.full(n, PRECHARGE_PA), "c_em_N_s_m": np.full(n, sc.c_em_N_s_m)}
    cols |= {name: W[:, j] for j, name in enumerate(road_in)}
    signals = np.zeros(n, dtype=[("time", float), *((k, float) for k in cols)])
    signals["time"] = t
    for k, v in cols.items():
        signals[k] = v
    kw = dict(start_time=0.0, stop_time=n * Ts, step_size=Ts, output_interval=Ts, output=["i_in_A"], fmi_type="CoSimulation")
    i_fmu = fmpy.simulate_fmu(fmu, input=signals, **kw)["i_in_A"][1:]
    assert np.max(np.abs(i_fmu - s["i_in_A"])) <= 1e-9
    # the samples ahead matter: the same run with the preview withheld (valid 0) commands another current
    signals["preview_valid"] = 0.0
    assert np.max(np.abs(fmpy.simulate_fmu(fmu, input=signals, **kw)["i_in_A"][1:] - i_fmu)) > 1e-3


@pytest.mark.slow  # a CMake build of the FMU (~15 s)
def test_the_fmu_is_rebuilt_from_its_own_sources_by_fmpy(fmu_build, tmp_path):
    """What a target does with the sources: the FMU without its binary, rebuilt by fmpy's own build
    (fmpy.build, CMake, the FMU's SourceFiles list), passes validation and commands the current of the
    shipped binary to 1e-9 on the same inputs."""
    import shutil

    if shutil.which("cmake") is None:
        pytest.skip("fmpy's source build needs cmake, which is not on PATH")
    from fmpy.build import build_platform_binary

    folder, rep, _ = fmu_build
    fmu = _fmu(folder, rep)
    src = tmp_path / "unzipped"
    zipfile.ZipFile(fmu).extractall(src)
    shutil.rmtree(src / "binaries")
    (tmp_path / "cmake").mkdir()
    build_platform_binary(src, build_dir=tmp_path / "cmake")
    md = fmpy.read_model_description(str(src))
    assert (src / "binaries" / "linux64" / f"{md.coSimulation.modelIdentifier}.so").is_file()
    rebuilt = tmp_path / "rebuilt.fmu"
    shutil.make_archive(str(rebuilt.with_suffix("")), "zip", src)
    rebuilt.with_suffix(".zip").rename(rebuilt)
    assert validate_fmu(str(rebuilt)) == []
    Ts, n = float(md.defaultExperiment.stepSize), 400
    k = np.arange(n)
    sig = np.zeros(n, dtype=[("time", float), ("theta_l_rad", float), ("F_p_N", float), ("w", float)])
    sig["time"], sig["theta_l_rad"] = np.maximum((k - 0.5) * Ts, 0.0), 2e-3 * np.sin(2 * np.pi * k / 80)
    sig["F_p_N"], sig["w"] = 300.0 * np.cos(2 * np.pi * k / 50), np.random.default_rng(1).standard_normal(n) * 0.1
    kw = dict(stop_time=n * Ts, step_size=Ts, output_interval=Ts, input=sig, output=["i_in_A"])
    a, b = fmpy.simulate_fmu(str(fmu), **kw)["i_in_A"], fmpy.simulate_fmu(str(rebuilt), **kw)["i_in_A"]
    assert np.max(np.abs(a)) > 1.0 and np.max(np.abs(a - b)) <= 1e-9
