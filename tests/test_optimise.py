"""optimise --robust, tuning.json, capability and the Dask scenario map (covariance, gradients, CLI).

One robust optimisation (the CLI, --seeds 3) runs once per module and most tests read its JSON,
its tuning.json and its report folder. Tests marked ``xfail(strict=True)`` pin library defects
found while writing this file: each says what should happen; they turn into failures (XPASS)
once the defect is fixed, so the marker can then be removed.
"""

from __future__ import annotations

import contextlib
import copy
import io
import json
import re
import socket
import subprocess
import sys
import warnings

import numpy as np
import pytest
import scipy.linalg

from remsa_tune import params as P
from remsa_tune.cli import main
from remsa_tune.errors import UserError
from remsa_tune.models.road import road_coefficients
from remsa_tune.optimise.covariance import expected_performance, lyap_doubling, stats_from_matrices
from remsa_tune.optimise.robust import RobustOptions, _Problem
from remsa_tune.optimise.scenarios import Case, run_cases
from remsa_tune.sim.simulate import Scenario, simulate
from remsa_tune.tuning import Tuning, load_tuning

from conftest import assert_one_line_error, run_cli

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
TUNED_LOADS = (0.0, 500.0, 1000.0, 1500.0)
HELD_OUT_LOADS = (250.0, 750.0, 1250.0)


def _is_png(path) -> bool:
    with open(path, "rb") as fh:
        return fh.read(8) == PNG_MAGIC


def _main_captured(argv) -> tuple[int, str, str]:
    """The real CLI in-process with stdout/stderr captured (for module-scoped fixtures, no capsys)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def _cli_subprocess(argv, cwd, timeout_s: float = 90.0) -> subprocess.CompletedProcess:
    """The real CLI in a child process, so a hang (or a blocking Dask client at exit) stays bounded."""
    try:
        return subprocess.run(
            [sys.executable, "-m", "remsa_tune.cli", *map(str, argv)], cwd=cwd, capture_output=True, text=True, timeout=timeout_s
        )
    except subprocess.TimeoutExpired:
        pytest.fail(f"remsa-tune {' '.join(map(str, argv))} did not finish within {timeout_s:g} s")


def _assert_one_line_stderr(err: str, prefix: str = "remsa-tune:") -> str:
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(prefix) and "Traceback" not in err, err
    return lines[0]


@pytest.fixture(scope="module")
def robust_run(tmp_path_factory):
    """One `optimise --robust --seeds 3 --json --quiet` into a fresh folder: (code, summary, folder, stderr)."""
    folder = tmp_path_factory.mktemp("robust")
    code, out, err = _main_captured(["optimise", "--robust", "--out", folder / "tuning.json", "--json", "--quiet", "--seeds", "3"])
    assert code == 0, err
    return code, json.loads(out), folder, err


@pytest.fixture(scope="module")
def tuning_path(robust_run):
    return robust_run[2] / "tuning.json"


@pytest.fixture(scope="module")
def tuning_dict(tuning_path):
    """tuning.json as written (fresh copy per use is the caller's job: deep-copy before mutating)."""
    return json.loads(tuning_path.read_text(encoding="utf-8"))


# ---------------------------------------------------------------- 1. linear covariance vs time domain


@pytest.mark.parametrize("c_em", [0.0, 1500.0])
def test_expected_performance_matches_the_seed_mean_of_simulations(nominal, c_em):
    """The covariance's expected g and RMS current equal the mean of 8 seeded 60 s runs (paper road, nominal)."""
    b, omega0, scale = road_coefficients("B", 70, "paper", nominal.road.n0, nominal.road.n_min, nominal.controller.Ts)
    exp = expected_performance(nominal, nominal, "mf", c_em, b, omega0, scale)
    assert exp["stable"] is True
    runs = [simulate(nominal, Scenario(c_em_N_s_m=c_em, road_convention="paper", duration_s=60.0, seed=s)).metrics for s in range(8)]
    assert all(r["stable"] and r["saturated_pct"] == 0.0 for r in runs)  # the linear regime the covariance describes
    g = np.mean([r["fit_ratio_pct"] for r in runs])
    i_rms = np.mean([r["rms_current_A"] for r in runs])
    assert abs(g - exp["fit_ratio_pct"]) <= 0.5, (g, exp)
    assert i_rms == pytest.approx(exp["rms_current_A"], rel=0.05)


def test_lyap_doubling_equals_scipy_on_a_well_conditioned_system():
    """lyap_doubling solves X = A X A' + Q like scipy.linalg.solve_discrete_lyapunov."""
    rng = np.random.default_rng(11)
    A = rng.standard_normal((6, 6))
    A *= 0.7 / np.max(np.abs(np.linalg.eigvals(A)))
    G = rng.standard_normal((6, 2))
    Q = G @ G.T
    X = lyap_doubling(A, Q)
    np.testing.assert_allclose(X, scipy.linalg.solve_discrete_lyapunov(A, Q), rtol=1e-10, atol=1e-12 * np.abs(X).max())
    np.testing.assert_allclose(X, A @ X @ A.T + Q, rtol=1e-10, atol=1e-12 * np.abs(X).max())


def test_lyap_doubling_refuses_an_unstable_system():
    """An unstable A has no stationary covariance: ArithmeticError, not a wrong number."""
    with pytest.raises(ArithmeticError), np.errstate(over="ignore", invalid="ignore"):
        lyap_doubling(np.diag([0.5, 1.01]), np.eye(2))


# ---------------------------------------------------------------- 2. gradients


def _random_loop(rng, n=6):
    """A small stable (A, B, C, D) whose outputs look like (theta_ref, theta_l ~ theta_ref, current)."""
    A = rng.standard_normal((n, n))
    A *= 0.8 / np.max(np.abs(np.linalg.eigvals(A)))
    B = rng.standard_normal((n, 1))
    c0 = rng.standard_normal(n)
    C = np.vstack([c0, c0 + 0.1 * rng.standard_normal(n), rng.standard_normal(n), rng.standard_normal(n)])
    D = np.array([[0.0], [0.02], [0.3], [0.1]])
    return A, B, C, D


def test_stats_gradients_match_central_differences():
    """stats_from_matrices' dg and drms_i equal central differences along 3 random (dA, dB, dC, dD) directions."""
    rng = np.random.default_rng(5)
    A, B, C, D = _random_loop(rng)
    dirs = [np.stack([rng.standard_normal(M.shape) for _ in range(3)]) for M in (A, B, C, D)]
    nv = 0.7
    s = stats_from_matrices(A, B, C, D, nv, *dirs)
    assert 50 < s["g"] < 100  # a meaningful fit ratio, not a degenerate one
    h = 1e-6
    for j in range(3):
        plus = stats_from_matrices(*(M + h * d[j] for M, d in zip((A, B, C, D), dirs)), nv)
        minus = stats_from_matrices(*(M - h * d[j] for M, d in zip((A, B, C, D), dirs)), nv)
        fd_g = (plus["g"] - minus["g"]) / (2 * h)
        fd_i = (plus["rms_i"] - minus["rms_i"]) / (2 * h)
        assert abs(s["dg"][j] - fd_g) <= 1e-4 * abs(fd_g), (j, s["dg"][j], fd_g)
        assert abs(s["drms_i"][j] - fd_i) <= 1e-4 * abs(fd_i), (j, s["drms_i"][j], fd_i)


@pytest.fixture(scope="module")
def problem(nominal):
    """The robust problem on the nominal model with the default options (scheduled G_p)."""
    return _Problem(nominal, RobustOptions(progress=False))


def _fd_gradient(prob, v, c_em, key, variant=(1.0, 1.0), h=3e-3):
    """Central differences of prob.evaluate(...)[key] along every decision variable (log-scaled, so h is relative).

    h = 3e-3: g carries ~1e-7 points of rounding noise, so smaller steps measure the noise.
    """
    out = []
    for e in np.eye(len(v)):
        plus = prob.evaluate(v + h * e, c_em, grad=False, variant=variant)[key]
        minus = prob.evaluate(v - h * e, c_em, grad=False, variant=variant)[key]
        out.append((plus - minus) / (2 * h))
    return np.array(out)


@pytest.mark.parametrize("c_em", [0.0, 1500.0])
def test_robust_problem_gradients_match_finite_differences_at_v0(problem, c_em):
    """At the paper tuning (v0) the robust problem's dg and drms_i equal central differences of evaluate()."""
    v0 = problem.v0()
    st = problem.evaluate(v0, c_em)
    assert st is not None
    for key, dkey in (("g", "dg"), ("rms_i", "drms_i")):
        fd = _fd_gradient(problem, v0, c_em, key)
        assert np.linalg.norm(st[dkey] - fd) <= 1e-3 * np.linalg.norm(fd), (key, st[dkey], fd)


@pytest.mark.xfail(
    strict=True,
    reason="BUG covariance.stats_from_matrices: the float64 gradient dg loses ~3 digits "
    "on the HiL loop (|A| ~ 1e10); errors of 0.2-0.7 % at the G_d bandwidth x2 start of optimise, "
    "up to 14 % in the G_d-scale components",
)
def test_robust_problem_gradient_of_g_is_accurate_at_the_wide_gd_start(problem):
    """At the optimiser's third start (G_d bandwidth x2, hot-oil plant variant) dg equals finite differences to 1e-3."""
    v = problem.v0(2.0)
    variant = (1.1, 0.7)
    st = problem.evaluate(v, 0.0, variant=variant)
    fd = _fd_gradient(problem, v, 0.0, "g", variant=variant)
    # the finite difference is the right reference: h = 1e-2 and 3e-3 agree to 1e-5 and match an 80-bit evaluation
    np.testing.assert_allclose(_fd_gradient(problem, v, 0.0, "g", variant=variant, h=1e-2), fd, rtol=1e-3, atol=1e-5)
    assert np.linalg.norm(st["dg"] - fd) <= 1e-3 * np.linalg.norm(fd), (st["dg"], fd)


# ---------------------------------------------------------------- 3. the tuning file


def test_optimise_json_quiet_prints_only_the_summary(robust_run):
    """optimise --json --quiet: exit 0, nothing on stderr, the summary names the tuning file it wrote."""
    code, rep, folder, err = robust_run
    assert code == 0 and err == ""
    assert rep["tuning"] == str(folder / "tuning.json") and rep["scheduled"] is True and rep["gp_cem"] == 0.0
    assert {"achieved", "tables", "optimiser", "pid", "gd", "report"} <= set(rep)


def test_written_tuning_loads_and_round_trips(robust_run, tuning_path, tuning_dict, tmp_path):
    """tuning.json loads; as_dict() is the file minus its digest; write then load gives the same as_dict()."""
    _, rep, _, _ = robust_run
    t = load_tuning(tuning_path)
    assert t.compensation == "mf" and t.scheduled is True
    assert t.pid == rep["pid"] and t.gd == rep["gd"]
    on_disk = dict(tuning_dict)
    assert on_disk.pop("digest") == t.digest()
    assert t.as_dict() == on_disk
    again = load_tuning(t.write(tmp_path / "again.json"))
    assert again.as_dict() == t.as_dict()
    assert again.digest() == t.digest()


def test_tuning_write_refuses_an_existing_file(tuning_path, tmp_path):
    """Tuning.write will not overwrite a file without force, and replaces it with force."""
    t = load_tuning(tuning_path)
    target = tmp_path / "t.json"
    target.write_text("sentinel\n", encoding="utf-8")
    with pytest.raises(UserError, match="force") as exc:
        t.write(target)
    assert exc.value.fields == ("force",)
    assert target.read_text(encoding="utf-8") == "sentinel\n"
    t.write(target, force=True)
    assert load_tuning(target).as_dict() == t.as_dict()


BAD_TUNINGS = {
    "missing table": (lambda d: d.pop("gd"), "'gd'"),
    "missing gp.params": (lambda d: d["gp"].pop("params"), "gp.params"),
    "wrong format": (lambda d: d.__setitem__("format", "remsa-tune tuning 3"), "format"),
    "missing model.params": (lambda d: d["model"].pop("params"), "model.params"),
    "model edited": (lambda d: d["model"]["params"]["bench"].__setitem__("k_h", 2e13), "gp.params.k_h"),
    "bad model value": (lambda d: d["model"]["params"]["bench"].__setitem__("k_h", -1.0), "bench.k_h"),
    "non-number": (lambda d: d["pid"].__setitem__("P", "3"), "'P'"),
    "null": (lambda d: d["gd"].__setitem__("k2", None), "'k2'"),
    "negative N": (lambda d: d["pid"].__setitem__("N", -5), "controller.N"),
    "missing model key": (lambda d: d["gp"]["params"].pop("k_h"), "'k_h'"),
}


def _bad_file(tuning_dict, tmp_path, mutate, name="bad.json"):
    d = copy.deepcopy(tuning_dict)
    mutate(d)
    path = tmp_path / name
    path.write_text(json.dumps(d), encoding="utf-8")
    return path


@pytest.mark.parametrize("case", list(BAD_TUNINGS))
def test_bad_tuning_file_is_a_user_error_naming_key_and_file(tuning_dict, tmp_path, case):
    """Each defect of a tuning file is one UserError naming the offending key and the file."""
    mutate, key = BAD_TUNINGS[case]
    path = _bad_file(tuning_dict, tmp_path, mutate)
    with pytest.raises(UserError) as exc:
        load_tuning(path)
    assert str(path) in str(exc.value) and key in str(exc.value), str(exc.value)


@pytest.mark.parametrize("case", ["missing table", "wrong format", "non-number", "negative N"])
def test_simulate_with_bad_tuning_is_one_line_exit_2(capsys, tuning_dict, tmp_path, case):
    """simulate --tuning bad.json exits 2 with one stderr line naming the file; nothing is written."""
    mutate, key = BAD_TUNINGS[case]
    path = _bad_file(tuning_dict, tmp_path, mutate)
    out = tmp_path / "never"
    code, stdout, err = run_cli(
        capsys, "simulate", "--tuning", path, "--road-convention", "paper", "--duration", "1", "--json", "--out", out
    )
    assert_one_line_error(code, err, str(path), key)
    assert stdout == "" and not out.exists()


def test_missing_tuning_file_is_one_line_exit_2(capsys, tmp_path):
    """simulate --tuning on a file that is not there exits 2 naming it."""
    path = tmp_path / "nope.json"
    code, _, err = run_cli(capsys, "simulate", "--tuning", path, "--duration", "1", "--out", tmp_path / "never")
    assert_one_line_error(code, err, str(path), "not found")


def test_non_numeric_friction_damping_load_is_a_user_error(tuning_dict, tmp_path):
    """A friction_damping_N_s_m key that is not a load in N*s/m is a UserError naming the table and the file."""
    path = _bad_file(tuning_dict, tmp_path, lambda d: d["gp"].__setitem__("friction_damping_N_s_m", {"hot": 50.0}))
    with pytest.raises(UserError) as exc:
        load_tuning(path)
    assert str(path) in str(exc.value) and "friction_damping_N_s_m" in str(exc.value)


@pytest.mark.parametrize(
    "mutate, key",
    [
        (lambda d: d["pid"].__setitem__("P", -3.0), "P"),
        (lambda d: d["pid"].__setitem__("K_aw", -1.0), "K_aw"),
        (lambda d: d["gp"]["params"].__setitem__("J_theta", 0.0), "J_theta"),
        (lambda d: d["gp"].__setitem__("c_em_N_s_m", -500.0), "c_em_N_s_m"),
    ],
    ids=["P<0", "K_aw<0", "J_theta=0", "gp c_em<0"],
)
def test_unphysical_tuning_values_are_refused_at_load(tuning_dict, tmp_path, mutate, key):
    """A tuning value the parameter checks would refuse is a UserError of load_tuning naming key and file."""
    path = _bad_file(tuning_dict, tmp_path, mutate)
    with pytest.raises(UserError) as exc:
        load_tuning(path)
    assert str(path) in str(exc.value) and key in str(exc.value)


# ---------------------------------------------------------------- 4. must-show figures


def test_optimised_tuning_meets_fit_and_current_targets_at_every_tuned_load(robust_run):
    """At each tuned c_em the seed-mean g >= 97 % and mean RMS current <= 1.3 x the paper tuning's at c_em = 0."""
    _, rep, _, _ = robust_run
    a, opt = rep["achieved"], rep["tables"]["optimised"]
    base = a["baseline_rms_current_A_cem0"]
    assert base == pytest.approx(rep["tables"]["paper"]["0.0"]["rms_current_A_mean"])
    assert sorted(float(c) for c in opt) == list(TUNED_LOADS)
    for c, row in opt.items():
        assert row["seeds"] == [0, 1, 2]
        assert row["fit_ratio_pct_mean"] >= 97.0, (c, row)
        assert row["rms_current_A_mean"] <= 1.3 * base, (c, row, base)
        assert row["saturated_pct_max"] == 0.0
    assert a["max_rms_ratio_to_baseline_cem0"] <= 1.3
    # the paper tuning degrades with load (Fig 8b): the optimisation has something to fix
    assert rep["tables"]["paper"]["1500.0"]["fit_ratio_pct_mean"] < 90.0


def test_optimised_tuning_holds_on_held_out_loads_and_seeds(robust_run):
    """On loads and seeds it was not tuned on, the worst g is >= 96.5 %."""
    _, rep, _, _ = robust_run
    held = rep["tables"]["optimised held-out"]
    assert sorted(float(c) for c in held) == list(HELD_OUT_LOADS)
    assert all(r["seeds"] == [100, 101, 102] for r in held.values())
    assert rep["achieved"]["worst_fit_ratio_pct_held_out"] == min(r["fit_ratio_pct_worst"] for r in held.values())
    assert rep["achieved"]["worst_fit_ratio_pct_held_out"] >= 96.5


def test_simulate_with_the_tuning_on_an_untuned_load_and_seed(capsys, tuning_path, tmp_path):
    """simulate --tuning tuning.json --cem 750 --seed 7 (paper road) tracks with g >= 96.5 %."""
    code, out, err = run_cli(
        capsys,
        "simulate",
        "--tuning",
        tuning_path,
        "--cem",
        "750",
        "--road-convention",
        "paper",
        "--seed",
        "7",
        "--json",
        "--out",
        tmp_path,
    )
    assert code == 0, err
    res = json.loads(out)
    assert res["tuning"] == str(tuning_path) and res["settings"]["seed"] == 7
    assert res["stable"] is True
    assert res["fit_ratio_pct"] >= 96.5


def test_report_folder_has_table_1_and_figures(robust_run):
    """The report folder holds report.md with a Table 1-style row per tuned load, and tracking and Bode PNGs."""
    _, rep, folder, _ = robust_run
    files = rep["report"]
    assert set(files) == {"tracking_cem0", "tracking_cem1500", "bode", "report_md"}
    report_dir = folder / "tuning_report"
    for key in ("tracking_cem0", "tracking_cem1500", "bode"):
        assert _is_png(files[key]) and str(report_dir) in files[key]
    md = (report_dir / "report.md").read_text(encoding="utf-8")
    assert (
        "| c_em [kN·s/m] | paper: RMS current [A] | paper: g [%] | paper: peak applied / commanded [A] "
        "| optimised: RMS current [A] | optimised: g [%] | optimised: peak applied / commanded [A] |"
    ) in md
    num = r"[0-9.]+"
    peaks = rf"{num} / {num}"
    row_re = rf"\| {num} \| {num} \| {num} \({num}\) \| {peaks} \| {num} \| {num} \({num}\) \| {peaks} \|"
    rows = [ln for ln in md.splitlines() if re.match(row_re, ln)]
    assert [float(r.split("|")[1]) for r in rows] == [c / 1000 for c in TUNED_LOADS]
    opt0 = rep["tables"]["optimised"]["0.0"]
    assert rows[0].split("|")[5].strip() == f"{opt0['rms_current_A_mean']:.2f}"
    assert rows[0].split("|")[7].strip() == f"{opt0['peak_current_A_max']:.1f} / {opt0['peak_command_A_max']:.1f}"
    assert "made under a commanded peak of at most 60 % of i_sat (42.0 A)" in md


# ---------------------------------------------------------------- 5. analyse --tuning


def test_analyse_with_the_tuning_is_stable_at_every_load(capsys, tuning_path, tmp_path):
    """analyse --tuning tuning.json: the MF loop has no unstable pole at any tuned or held-out c_em."""
    loads = sorted(TUNED_LOADS + HELD_OUT_LOADS)
    code, out, err = run_cli(capsys, "analyse", "--tuning", tuning_path, "--json", "--out", tmp_path, "--cem", *[f"{c:g}" for c in loads])
    assert code == 0, err
    mf = {r["cem"]: r for r in json.loads(out)["hil"] if r["compensation"] == "mf"}
    assert sorted(mf) == loads
    for c, r in mf.items():
        assert r["unstable_poles"] == [] and r["stability_margin_per_s"] < 0, (c, r)


# ---------------------------------------------------------------- 6. an infeasible request


@pytest.fixture(scope="module")
def infeasible_run(tmp_path_factory):
    """optimise --robust --min-damping 0.5 --seeds 1 on loads 0 and 1500, nominal plant only (cheaper than all
    four loads x three plants; the same code path) into a folder that does not exist yet."""
    root = tmp_path_factory.mktemp("infeasible")
    out = root / "sub" / "tuning.json"
    code, stdout, err = _main_captured(
        ["optimise", "--robust", "--min-damping", "0.5", "--seeds", "1", "--cem", "0", "1500", "--no-variants", "--out", out, "--quiet"]
    )
    return code, stdout, err, out


@pytest.mark.slow  # the solver needs its 80 iterations to prove infeasibility: ~100 s on 2 cores
def test_infeasible_damping_exits_1_and_writes_no_tuning(infeasible_run):
    """No HiL pole can reach damping 0.5: exit 1, one stderr line, no traceback, and no tuning file."""
    code, stdout, err, out = infeasible_run
    assert code == 1, err
    _assert_one_line_stderr(err)
    assert stdout == ""
    assert not out.exists()


@pytest.mark.slow  # the solver needs its 80 iterations to prove infeasibility: ~100 s on 2 cores
def test_infeasible_damping_message_names_the_loads(infeasible_run):
    """The infeasibility message names the loads that cannot be damped, in N*s/m."""
    _, _, err, _ = infeasible_run
    assert re.search(r"c_em = 0, 1500 N\*s/m", err), err


@pytest.mark.slow  # the solver needs its 80 iterations to prove infeasibility: ~100 s on 2 cores
def test_infeasible_run_leaves_no_report_folder(infeasible_run):
    """A failed optimisation leaves no report folder behind."""
    _, _, _, out = infeasible_run
    assert not out.with_name("tuning_report").exists()


# ---------------------------------------------------------------- tuned loads without c_em = 0


@pytest.fixture(scope="module")
def no_zero_load_run(tmp_path_factory):
    """optimise --robust --cem 500 (one load, nominal plant, 1 seed) into a --report folder holding a report.md."""
    root = tmp_path_factory.mktemp("cem500")
    report = root / "report"
    report.mkdir()
    (report / "report.md").write_text("sentinel\n", encoding="utf-8")
    code, stdout, err = _main_captured(
        [
            "optimise",
            "--robust",
            "--cem",
            "500",
            "--no-variants",
            "--seeds",
            "1",
            "--out",
            root / "t.json",
            "--report",
            report,
            "--json",
            "--quiet",
        ]
    )
    return code, stdout, err, report


@pytest.mark.slow  # a whole optimise --robust of its own (~25 s); the baseline keys of a run at 0 are checked by the module's robust run
def test_baseline_at_cem0_is_reported_when_0_is_not_a_tuned_load(tmp_path):
    """The current budget's reference (paper tuning at c_em = 0) is reported whatever loads are tuned."""
    code, stdout, err = _main_captured(
        ["optimise", "--robust", "--cem", "500", "--no-variants", "--seeds", "1", "--out", tmp_path / "t.json", "--json", "--quiet"]
    )
    a = json.loads(stdout)["achieved"] if code == 0 else {}
    assert isinstance(a.get("baseline_rms_current_A_cem0"), float), err
    assert isinstance(a.get("max_rms_ratio_to_baseline_cem0"), float)


def test_existing_report_is_not_overwritten_without_force(no_zero_load_run):
    """optimise into a --report folder that holds a report.md refuses (exit 2) or keeps it."""
    code, _, _, report = no_zero_load_run
    assert code == 2 or (report / "report.md").read_text(encoding="utf-8") == "sentinel\n"


# ---------------------------------------------------------------- 7. capability


def _capability(capsys, out, *extra):
    code, stdout, err = run_cli(
        capsys, "capability", "--classes", "A", "B", "--speeds", "10", "70", "--json", "--out", out, "--quiet", *extra
    )
    assert code == 0, err
    res = json.loads(stdout)
    sn = P.nominal().sensors  # the noise both the linear view and the runs assume, stated in the JSON
    assert res["sensor_noise"] == {"angle_std_deg": sn.angle_std_deg, "force_std_N": sn.force_std_N}
    return {(r["road_class"], r["speed_kmh"]): r for r in res["scenarios"]}, res["files"]


def test_capability_iso_b_70_is_infeasible_at_the_70_A_limit(capsys, tmp_path):
    """ISO-B 70 km/h (iso8608 road) saturates the 70 A drive: infeasible, reason names 70 A, g null, a warning
    in the row; PNG written."""
    rows, files = _capability(capsys, tmp_path, "--road-convention", "iso8608")
    assert sorted(rows) == [("A", 10.0), ("A", 70.0), ("B", 10.0), ("B", 70.0)]
    b70 = rows[("B", 70.0)]
    assert b70["feasible"] is False and b70["fit_ratio_pct"] is None
    assert "70 A" in b70["reason"]
    assert b70["peak_command_A"] > 70.0 and b70["saturated_pct"] > 0.1
    assert b70["expected_rms_current_A"] > 20.0  # the linear view agrees that it is far beyond the drive
    assert any("saturates" in w for w in b70["warnings"])
    a10 = rows[("A", 10.0)]
    assert a10["feasible"] is True and 90.0 < a10["fit_ratio_pct"] <= 100.0 and "reason" not in a10
    assert set(files) == {"map_cem0"} and _is_png(files["map_cem0"])
    assert files["map_cem0"] == str(tmp_path / "capability_cem0.png")


def test_capability_paper_road_b_70_is_feasible(capsys, tmp_path):
    """By default (the paper road convention), ISO-B 70 km/h is feasible with a numeric g (the paper's operating
    point) and no warning."""
    rows, files = _capability(capsys, tmp_path)
    b70 = rows[("B", 70.0)]
    assert b70["feasible"] is True and b70["saturated_pct"] == 0.0
    assert 90.0 < b70["fit_ratio_pct"] <= 100.0
    assert b70["peak_command_A"] < 70.0
    assert all(r["feasible"] for r in rows.values()) and b70["warnings"] == []
    assert _is_png(files["map_cem0"])


# ---------------------------------------------------------------- 8. the Dask map


def _few_cases(nominal):
    sched = Tuning.from_params(nominal, "mf", scheduled=True)
    return [
        Case(nominal, None, Scenario(c_em_N_s_m=0.0, road_convention="paper", duration_s=2.0, seed=3), "a"),
        Case(nominal, sched, Scenario(c_em_N_s_m=1500.0, road_convention="paper", duration_s=2.0, seed=4), "b"),
        Case(nominal, None, Scenario(c_em_N_s_m=500.0, road_class="A", speed_kmh=30.0, duration_s=2.0, seed=5), "c"),
    ]


def test_local_cluster_gives_the_synchronous_figures_in_order(nominal):
    """run_cases on the default local Dask cluster returns exactly the in-process figures, in case order."""
    cases = _few_cases(nominal)
    local = run_cases(cases, scheduler="local", progress=False)  # (the suite sets $REMSA_TUNE_SCHEDULER)
    sync = run_cases(cases, scheduler="synchronous", progress=False)
    assert [r["label"] for r in local] == ["a", "b", "c"]
    assert local == sync  # identical floats, not approximately equal ones


def test_the_scheduler_default_comes_from_the_environment(nominal, monkeypatch):
    """$REMSA_TUNE_SCHEDULER is the scheduler when none is given; a bad value is one error naming the variable."""
    from remsa_tune.errors import UserError
    from remsa_tune.optimise.scenarios import default_scheduler

    monkeypatch.setenv("REMSA_TUNE_SCHEDULER", "synchronous")
    assert default_scheduler() == "synchronous"
    monkeypatch.setenv("REMSA_TUNE_SCHEDULER", "")
    assert default_scheduler() is None  # unset or empty: a local cluster
    monkeypatch.setenv("REMSA_TUNE_SCHEDULER", "bogus")
    with pytest.raises(UserError, match=r"^\$REMSA_TUNE_SCHEDULER: scheduler 'bogus': not 'local'") as exc:
        run_cases(_few_cases(nominal)[:1], progress=False)
    assert exc.value.fields == ()  # not --scheduler's error: the user gave no --scheduler


def test_local_cluster_is_silent_when_port_8787_is_taken(nominal):
    """A busy port 8787 (another Dask, a notebook) adds no warning to a run: the map has no dashboard."""
    with socket.socket() as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        with contextlib.suppress(OSError):  # already taken by someone else: the same situation
            sock.bind(("127.0.0.1", 8787))
            sock.listen(1)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            run_cases(_few_cases(nominal)[:1], scheduler="local", progress=False)
    assert not [w for w in caught if "8787" in str(w.message)]


# ---------------------------------------------------------------- 9. bad inputs


@pytest.mark.parametrize("option, value", [("--cem", "-5"), ("--seeds", "0"), ("--rms-ratio", "0")])
def test_optimise_bad_option_is_one_line_exit_2(capsys, tmp_path, option, value):
    """optimise --robust with a bad --cem, --seeds or --rms-ratio exits 2 naming it and writes nothing."""
    out = tmp_path / "never" / "tuning.json"
    code, stdout, err = run_cli(capsys, "optimise", "--robust", option, value, "--out", out, "--quiet")
    assert_one_line_error(code, err, option)
    assert stdout == "" and not out.parent.exists()


def test_optimise_refuses_an_existing_tuning_file(capsys, tmp_path):
    """optimise --out onto an existing file exits 2 naming --force before optimising, and keeps the file."""
    out = tmp_path / "tuning.json"
    out.write_text("sentinel\n", encoding="utf-8")
    code, _, err = run_cli(capsys, "optimise", "--robust", "--out", out, "--quiet")
    assert_one_line_error(code, err, "--force", str(out))
    assert out.read_text(encoding="utf-8") == "sentinel\n"


def test_optimise_unreachable_scheduler_is_one_line_exit_2(tmp_path):
    """--scheduler tcp://127.0.0.1:1 (nothing listens) exits 2 with one line naming --scheduler; no tuning file.

    One load and the nominal plant only, so the optimisation before the map is short; in a child
    process with a time bound, so a hanging connection fails the test instead of the suite.
    """
    out = tmp_path / "tuning.json"
    r = _cli_subprocess(
        [
            "optimise",
            "--robust",
            "--cem",
            "0",
            "--no-variants",
            "--seeds",
            "1",
            "--scheduler",
            "tcp://127.0.0.1:1",
            "--out",
            out,
            "--quiet",
        ],
        cwd=tmp_path,
        timeout_s=60,
    )
    assert r.returncode == 2, r.stderr
    line = _assert_one_line_stderr(r.stderr, "remsa-tune: error:")
    assert "--scheduler tcp://127.0.0.1:1" in line
    assert r.stdout == "" and not out.exists()


def test_malformed_scheduler_address_is_one_line_exit_2(tmp_path):
    """--scheduler with a malformed address (a typo of 'synchronous') exits 2 with one line naming --scheduler."""
    r = _cli_subprocess(
        ["capability", "--classes", "A", "--speeds", "10", "--scheduler", "synchronus", "--out", tmp_path / "cap", "--quiet", "--json"],
        cwd=tmp_path,
        timeout_s=60,
    )
    assert r.returncode == 2, r.stderr
    assert "--scheduler" in _assert_one_line_stderr(r.stderr, "remsa-tune: error:")


# ---------------------------------------------------------------- the verdict


def test_optimise_json_has_a_verdict_per_tuned_and_held_out_load(robust_run):
    """`optimise --robust --json` carries `verdict` (targets, per load, overall) with exit 0 either way;
    each load's g check is that load's worst seed, and the overall pass is every load's."""
    code, rep, _, _ = robust_run
    v = rep["verdict"]
    assert code == 0 and set(v) >= {"targets", "per_load", "pass"}
    assert v["targets"]["rms_current_max_A"] == 12.0 and v["targets"]["delay_margin_min_ms"] == 1.0
    assert v["targets"]["fit_ratio_min_pct"] == 95.0 and v["targets"]["peak_command_max_A"] == pytest.approx(42.0)
    assert [r["c_em_N_s_m"] for r in v["per_load"]] == [*TUNED_LOADS, *HELD_OUT_LOADS]
    for r in v["per_load"]:
        lab = "optimised" if r["c_em_N_s_m"] in TUNED_LOADS else "optimised held-out"
        table = {float(c): t for c, t in rep["tables"][lab].items()}[r["c_em_N_s_m"]]
        g = next(c for c in r["checks"] if c["key"] == "fit_ratio_pct")
        assert g["value"] == table["fit_ratio_pct_worst"] and g["pass"] == (g["value"] >= 95.0)
        assert r["pass"] == all(c["pass"] is not False for c in r["checks"])
    assert v["pass"] == all(r["pass"] for r in v["per_load"])
    assert {r["label"] for r in v["robustness"]} == set(rep["achieved"]["robustness"])


def test_optimise_json_reports_both_peaks_per_load_with_the_paper_beside(robust_run, tuning_dict):
    """`peak_current`: per tuned load, the applied (`peak_current_A`) and commanded (`peak_command_A`) peak,
    worst over the seeds, the paper tuning's beside them; the tuning records the 60 % budget it was made
    under, and its worst commanded peak is within it."""
    _, rep, _, _ = robust_run
    rows = rep["peak_current"]
    assert [r["c_em_N_s_m"] for r in rows] == list(TUNED_LOADS)
    for r in rows:
        table = {float(c): t for c, t in rep["tables"]["optimised"].items()}[r["c_em_N_s_m"]]
        assert r["peak_command_A"] == table["peak_command_A_max"] and r["peak_current_A"] == table["peak_current_A_max"]
        assert 0 < r["peak_current_A"] <= r["peak_command_A"] + 1e-9 <= 70.0
        assert r["paper"]["peak_command_A"] > 0 and r["paper"]["peak_current_A"] > 0
    assert tuning_dict["limits"] == {"peak_command_max_fraction": 0.6, "peak_command_max_A": pytest.approx(42.0), "saturated_max_pct": 0.01}
    assert max(m["peak_command_A"] for m in rep["optimiser"]["peak_current"]) <= 42.0


def test_a_stricter_target_fails_the_same_tuning(robust_run):
    from remsa_tune.optimise.workflow import tuning_verdict
    from remsa_tune.verdict import Targets

    _, rep, _, _ = robust_run
    tables = {lab: {float(c): v for c, v in t.items()} for lab, t in rep["tables"].items()}
    v = tuning_verdict(tables, rep["achieved"]["margins"], Targets(fit_ratio_min_pct=99.9).resolved(70.0))
    assert v["pass"] is False and not any(r["pass"] for r in v["per_load"])


def test_report_opens_with_the_verdict(robust_run):
    _, rep, _, _ = robust_run
    md = open(rep["report"]["report_md"], encoding="utf-8").read()
    assert md.index("## Verdict") < md.index("## Table 1 style")
    assert ("**PASS**" if rep["verdict"]["pass"] else "**FAIL**") in md
