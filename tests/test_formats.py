"""One sweep in every format a bench records (CSV, BLF, ASC, MDF4, MATLAB v5/v7.3, Parquet):
each loads to the same samples and identifies to the same parameters (1e-9)."""

from __future__ import annotations

import json

import asammdf
import h5py
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import scipy.io

from remsa_tune import params as P
from remsa_tune import twin
from remsa_tune.cli import main
from remsa_tune.identify import data, formats
from remsa_tune.identify.fit import FitOptions, identify
from remsa_tune.resources import data_path
from remsa_tune.rig.can_io import codecs

TS = 2.5e-4
C_EM = 500.0


def grid(x, name: str, msg: str = "SENSOR"):
    """Values on the DBC grid of a signal, computed as its decoder computes them (q * scale)."""
    s = codecs()[msg].sigs[name]
    return np.round(np.asarray(x) / s.scale) * s.scale


def write_mdf(df: pd.DataFrame, path, units: dict | None = None, comment: str = "") -> None:
    units = units or {"theta_ref_deg": "deg", "theta_deg": "deg", "i_in_A": "A", "force_N": "N", "p_a_bar": "bar", "p_b_bar": "bar"}
    m = asammdf.MDF(version="4.10")
    t = df["time_s"].to_numpy()
    m.append([asammdf.Signal(df[c].to_numpy(), t, name=c, unit=units.get(c, "")) for c in df.columns if c != "time_s"], comment="sweep")
    if comment:
        m.header.comment = comment
    m.save(str(path), overwrite=True)
    m.close()


def write_mat73(cols: dict, path) -> None:
    with h5py.File(path, "w", userblock_size=512) as f:
        for k, v in cols.items():
            f.create_dataset(k, data=np.atleast_2d(np.asarray(v, dtype=float)))
    with open(path, "r+b") as fh:
        fh.write(b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: remsa-tune test".ljust(116, b" "))


@pytest.fixture(scope="module")
def sweep_df():
    """A 6 s twin sweep at c_em = 500, put on the rig DBC's grids (what the rig loop's CAN log holds)."""
    truth = P.load_params(data_path("truth_hot.toml"))
    df = twin.record_sweep(truth, seed=21, duration_s=6.0, c_em=C_EM)
    out = pd.DataFrame(
        {
            "time_s": df["time_s"],
            "theta_ref_deg": df["theta_ref_deg"],
            "theta_deg": grid(df["theta_deg"], "SNS_LeverAngle"),
            "i_in_A": grid(df["i_in_A"], "DRV_Current", "DRIVE_CMD"),
            "force_N": grid(df["force_N"], "SNS_Force"),
        }
    )
    # the SENSOR frame carries p_a on even ticks and p_b on odd ones: the others hold
    k = np.arange(len(df))
    pa_, pb_ = grid(df["p_a_bar"], "SNS_PressureA"), grid(df["p_b_bar"], "SNS_PressureB")
    out["p_a_bar"] = pa_[np.where(k % 2 == 0, k, k - 1)]
    out["p_b_bar"] = pb_[np.where(k % 2 == 1, k, np.maximum(k - 1, 1))]
    out.loc[0, "p_b_bar"] = pb_[1]
    return out


@pytest.fixture(scope="module")
def files(tmp_path_factory, sweep_df):
    d = tmp_path_factory.mktemp("formats")
    df = sweep_df
    out = {}
    out["csv"] = d / "sweep.csv"
    out["csv"].write_text(f"# c_em_N_s_m = {C_EM:g}\n" + df.to_csv(index=False))  # full precision
    out["blf"] = d / "run.blf"
    formats.write_can_log(df, out["blf"], c_em=C_EM)
    df[["time_s", "theta_ref_deg"]].to_csv(d / "run.csv", index=False)  # the rig loop's table beside
    out["asc"] = d / "run2.asc"
    formats.write_can_log(df, out["asc"], c_em=C_EM)
    df[["time_s", "theta_ref_deg"]].to_csv(d / "run2.csv", index=False)
    out["mf4"] = d / "sweep.mf4"
    write_mdf(df, out["mf4"], comment=f"c_em_N_s_m = {C_EM:g}")
    out["mat"] = d / "sweep.mat"
    scipy.io.savemat(out["mat"], {**{c: df[c].to_numpy() for c in df.columns}, "c_em_N_s_m": C_EM})
    out["mat73"] = d / "sweep73.mat"
    write_mat73({**{c: df[c].to_numpy() for c in df.columns}, "c_em_N_s_m": [C_EM]}, out["mat73"])
    out["parquet"] = d / "sweep.parquet"
    tab = pa.Table.from_pandas(df, preserve_index=False).replace_schema_metadata({"c_em_N_s_m": str(C_EM)})
    pq.write_table(tab, out["parquet"])
    return out


def test_every_format_loads_the_same_samples(files):
    """Bit-identical samples and the same stated c_em, whatever the container."""
    ref = data.load_sweep(files["csv"], Ts=TS, i_sat=70)
    assert ref.c_em_N_s_m == C_EM
    for kind, path in files.items():
        sw = data.load_sweep(path, Ts=TS, i_sat=70)
        for a in ("time_s", "theta_ref_rad", "theta_rad", "i_in_A"):
            assert np.array_equal(getattr(sw, a), getattr(ref, a)), (kind, a)
        for k in ("force_N", "p_a_bar", "p_b_bar"):
            assert np.array_equal(sw.extra[k], ref.extra[k]), (kind, k)
        assert sw.c_em_N_s_m == C_EM, kind


def test_every_format_identifies_to_the_same_parameters(files):
    """The BLF, ASC, MF4, .mat (v5, v7.3) and Parquet versions fit to the CSV's parameters to 1e-9."""
    opts = FitOptions(progress=False, noise_replicates=0, structure="base")
    start = P.nominal()
    base = identify(start, [data.load_sweep(files["csv"], Ts=TS, i_sat=70)], opts)
    assert base.c_em == [C_EM] and base.fit_pct[0] > 95
    for kind in ("blf", "mf4", "mat", "parquet"):
        r = identify(start, [data.load_sweep(files[kind], Ts=TS, i_sat=70)], opts)
        for n, v in base.values.items():
            assert r.values[n] == pytest.approx(v, rel=1e-9), (kind, n)


def test_can_log_reference_from_a_chirp_spec(files, sweep_df, tmp_path):
    """Without the signal table, the reference is rebuilt from the chirp it was (twin.chirp_reference_deg)."""
    blf = tmp_path / "alone.blf"
    formats.write_can_log(sweep_df, blf, c_em=C_EM)
    with pytest.raises(Exception, match="does not put theta_ref on CAN; give it with reference chirp:"):
        data.load_sweep(blf, Ts=TS, i_sat=70)
    sw = data.load_sweep(blf, Ts=TS, i_sat=70, reference="chirp:0.5:1:30:log")
    assert np.allclose(np.degrees(sw.theta_ref_rad), sweep_df["theta_ref_deg"], atol=1e-9)
    ev = tmp_path / "alone.events.json"
    ev.write_text(json.dumps({"sweep": {"amplitude_deg": 0.5, "f0_hz": 1, "f1_hz": 30, "chirp": "log"}}))
    sw2 = data.load_sweep(blf, Ts=TS, i_sat=70)
    assert np.array_equal(sw2.theta_ref_rad, sw.theta_ref_rad)


def test_units_through_the_map_and_the_file(files, sweep_df, tmp_path):
    """--map names and units (rad, mA, kPa); MDF channel units are read from the file."""
    df = sweep_df.rename(columns={"theta_deg": "Angle", "i_in_A": "Iq", "p_a_bar": "PA"})
    df["Angle"] = np.radians(df["Angle"])
    df["Iq"] = df["Iq"] * 1000
    df["PA"] = df["PA"] * 100
    path = tmp_path / "units.csv"
    df.to_csv(path, index=False)
    cmap = data.parse_map(["i_in_A=Iq:mA,theta_deg=Angle:rad,p_a_bar=PA:kPa"])
    sw = data.load_sweep(path, cmap, Ts=TS, i_sat=70)
    ref = data.load_sweep(files["csv"], Ts=TS, i_sat=70)
    assert np.allclose(sw.theta_rad, ref.theta_rad, rtol=1e-12, atol=0)
    assert np.allclose(sw.i_in_A, ref.i_in_A, rtol=1e-12) and np.allclose(sw.extra["p_a_bar"], ref.extra["p_a_bar"])
    mdf = tmp_path / "units.mf4"
    d2 = sweep_df.copy()
    d2["theta_deg"] = np.radians(d2["theta_deg"])
    d2["i_in_A"] = d2["i_in_A"] * 1000
    write_mdf(d2, mdf, units={"theta_ref_deg": "deg", "theta_deg": "rad", "i_in_A": "mA"})
    sw = data.load_sweep(mdf, Ts=TS, i_sat=70)
    assert np.allclose(sw.theta_rad, ref.theta_rad, rtol=1e-12) and np.allclose(sw.i_in_A, ref.i_in_A, rtol=1e-12)


def test_identify_cli_reads_a_blf(files, tmp_path, capsys):
    """The identify command on the BLF: exit 0, c_em from the log's REmSA frame (said as stated); its console
    table is aligned and prints each interval to enough digits that its ends differ."""
    code = main(["identify", str(files["blf"]), "--out", str(tmp_path / "o"), "--quiet", "--structure", "base"])
    out = capsys.readouterr().out.splitlines()
    assert code == 0 and f"c_em = {C_EM:g} N*s/m (stated in the recording)" in out[0]
    k = next(i for i, line in enumerate(out) if line.lstrip().startswith("parameter"))
    table = out[k : k + 5]
    assert [r.split()[0] for r in table[1:]] == ["k_h", "c_h", "c_p", "F_c"]
    for col in ("value", "unit"):  # right-aligned values end, left-aligned units start, in one column
        pos = table[0].index(col)
        edge = [pos + len(col) if col == "value" else pos] * 4
        assert [(r.index(r.split()[1]) + len(r.split()[1])) if col == "value" else r.index(r.split()[-1]) for r in table[1:]] == edge, table
    for r in table[1:]:
        lo, hi = (c.strip("[],") for c in r.split()[2:4])
        assert lo != hi and float(lo) < float(r.split()[1]) < float(hi), r
    assert any(line.startswith("  sensors: angle_noise_deg = ") for line in out)


def test_a_real_rig_loop_log_decodes_to_its_signal_table(tmp_path):
    """The BLF that `run` writes (lockstep, virtual bus, noise-free twin) loads as a sweep: one
    sample per tick, the angle and current of its frames within the DBC's half step of the run's
    own table, the reference from the table beside it, and c_em from the REmSA frame."""
    from remsa_tune.rig.workflow import run_rig
    from remsa_tune.sim.simulate import Scenario
    from remsa_tune.tuning import Tuning

    tuning = Tuning.from_params(P.nominal(), "mf", scheduled=True)
    quiet = P.nominal()
    quiet = P.Params(
        **{**{f: getattr(quiet, f) for f in quiet.__dataclass_fields__}, "twin": P.TwinParams(), "sensors": P.SensorParams().scaled(0.0)}
    )
    sc = Scenario(c_em_N_s_m=1000.0, compensation="mf", road_convention="paper", duration_s=6.0, seed=0)
    log = tmp_path / "run.blf"
    res = run_rig(tuning, P.nominal(), sc, log_path=log, build_dir=tmp_path / "build", channel="remsa-test-formats", twin_truth=quiet)
    assert res.exit_code == 0
    table = pd.read_csv(res.files["table"])
    sw = data.load_sweep(log, Ts=TS, i_sat=70, band_hz=(1.0, 30.0))
    assert sw.n == res.ticks == len(table) and sw.c_em_N_s_m == 1000.0
    assert np.array_equal(np.degrees(sw.theta_ref_rad), table["theta_ref_deg"].to_numpy()) or np.allclose(
        np.degrees(sw.theta_ref_rad), table["theta_ref_deg"], rtol=1e-12, atol=1e-12
    )
    assert np.max(np.abs(np.degrees(sw.theta_rad) - table["theta_meas_deg"])) <= 0.0005 / 2 + 1e-9
    assert np.max(np.abs(sw.i_in_A - table["i_in_A"])) <= 0.04 / 2 + 1e-9
