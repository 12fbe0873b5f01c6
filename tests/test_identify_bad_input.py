"""Bad input to `identify`, table-driven: every case is one stderr line naming the file and the
defect, exit 2 (1 for a plausibly wrong fit), no traceback, and no identified.toml written."""

from __future__ import annotations

import gzip
import tracemalloc

import asammdf
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import scipy.io

from remsa_tune import params as P
from remsa_tune import twin
from remsa_tune.cli import main
from remsa_tune.errors import UserError
from remsa_tune.identify import data, formats

TS = 2.5e-4


@pytest.fixture(scope="module")
def good():
    """A 6 s twin sweep, in the sweep format's columns."""
    from remsa_tune.resources import data_path

    return twin.record_sweep(P.load_params(data_path("truth_hot.toml")), seed=4, duration_s=6.0)


def _csv(tmp, df, name="s.csv", head="# c_em_N_s_m = 0\n"):
    p = tmp / name
    p.write_text(head + df.to_csv(index=False))
    return p


def _mdf(tmp, df, name="s.mf4", units=None, stamps=None):
    m = asammdf.MDF(version="4.10")
    t = df["time_s"].to_numpy()
    units = units or {}
    sigs = [asammdf.Signal(df[c].to_numpy(), t, name=c, unit=units.get(c, "")) for c in df.columns if c != "time_s"]
    m.append(sigs)
    if stamps is not None:
        m.append([asammdf.Signal(df["force_N"].to_numpy()[: len(stamps)], stamps, name="late_force")])
    p = tmp / name
    m.save(str(p), overwrite=True)
    m.close()
    return p


def _truncate(p, frac=0.5):
    b = p.read_bytes()
    p.write_bytes(b[: int(len(b) * frac)])
    return p


def _drop_row(df, k=500):
    return df.drop(index=k).reset_index(drop=True)


def _can(tmp, df, name="run.blf", ref=True, mutate=None):
    p = tmp / name
    formats.write_can_log(df, p)
    if ref:
        df[["time_s", "theta_ref_deg"]].to_csv(p.with_name(p.stem + ".csv"), index=False)
    if mutate:
        import can

        msgs = list(can.BLFReader(str(p)))
        msgs = mutate(msgs)
        with can.Logger(str(p)) as log:
            for m in msgs:
                log(m)
    return p


def _drop_sensor(msgs):
    from remsa_tune.rig.can_io import codecs

    sid = codecs()["SENSOR"].frame_id
    idx = [k for k, m in enumerate(msgs) if m.arbitration_id == sid]
    k = idx[300]
    return msgs[:k] + msgs[k + 2 :]  # the sensor frame and its command


def _bad_checksum(msgs):
    from remsa_tune.rig.can_io import codecs

    sid = codecs()["SENSOR"].frame_id
    k = [k for k, m in enumerate(msgs) if m.arbitration_id == sid][200]
    msgs[k].data[4] ^= 0x0F
    return msgs


def _gzip_corrupt(tmp, df):
    raw = gzip.compress(df.to_csv(index=False).encode())
    b = bytearray(raw)
    for k in range(len(b) // 2, len(b) // 2 + 64):
        b[k] ^= 0x5A
    p = tmp / "corrupt.csv.gz"
    p.write_bytes(bytes(b))
    return p


def _gzip_truncated(tmp, df):
    p = tmp / "trunc.csv.gz"
    p.write_bytes(gzip.compress(df.to_csv(index=False).encode())[:20000])
    return p


def _latin1(tmp, df):
    p = tmp / "latin1.csv"
    p.write_bytes("# c_em_N_s_m = 0\n# oil température 60\n".encode("latin-1") + df.to_csv(index=False).encode())
    return p


def _dupes(tmp, df):
    d = df.copy()
    d.insert(3, "theta_deg_copy", d["theta_deg"])
    p = tmp / "dupes.csv"
    p.write_text(
        "\ufeff# BOM, comments, then a duplicate column\n" + d.to_csv(index=False).replace("theta_deg_copy", "theta_deg"), encoding="utf-8"
    )
    return p


def _sparse(tmp, df):
    p = _csv(tmp, df.iloc[:2000], "sparse.csv")
    with open(p, "r+b") as fh:
        fh.truncate(200 * 1024 * 1024)  # a 200 MB file that was never completely written (a hole of NULs)
    return p


def _ms(tmp, df):
    d = df.copy()
    d["time_s"] = d["time_s"] * 1000
    return _csv(tmp, d, "ms.csv")


def _parquet(tmp, df, name="s.parquet", unit=None, table=None):
    tab = table if table is not None else pa.Table.from_pandas(df, preserve_index=False)
    if unit:
        col, u = unit
        i = tab.schema.get_field_index(col)
        tab = tab.cast(tab.schema.set(i, tab.schema.field(i).with_metadata({"unit": u})))
    p = tmp / name
    pq.write_table(tab, p)
    return p


def _mat(tmp, df, name="s.mat", extra=None):
    p = tmp / name
    scipy.io.savemat(p, {**{c: df[c].to_numpy() for c in df.columns}, **(extra or {})})
    return p


def _flip(tmp, df):
    d = df.copy()
    d["i_in_A"] = -d["i_in_A"]
    return _csv(tmp, d, "flipped.csv")


def _not_a_bench_sweep(tmp, df):
    """Every column the same slow sine: a valid table whose best fit is no bench."""
    s = np.sin(df["time_s"].to_numpy())
    return _csv(tmp, df.assign(theta_ref_deg=s, theta_deg=s, i_in_A=s))


def _cem1500(tmp, head, name="cem1500.csv"):
    from remsa_tune.resources import data_path

    d = twin.record_sweep(P.load_params(data_path("truth_hot.toml")), seed=4, duration_s=6.0, c_em=1500)
    return _csv(tmp, d, name, head=head)


def _current_x3(tmp, df):
    return _csv(tmp, df.assign(i_in_A=3 * df["i_in_A"]), "x3.csv")


# case id -> (build(tmp, good) -> path, extra argv, expected exit code, phrases in the message)
CASES = {
    # --- CSV and gzip
    "gzip truncated": (_gzip_truncated, [], 2, ["trunc.csv.gz", "gzip stream ends before", "truncated"]),
    "gzip corrupt": (_gzip_corrupt, [], 2, ["corrupt.csv.gz", "gzip stream"]),
    "latin-1 byte": (_latin1, [], 2, ["latin1.csv", "byte 0xe9 at byte", "line 2, column", "UTF-8"]),
    "BOM, comments, duplicate column": (_dupes, [], 2, ["dupes.csv", "'theta_deg' appears more than once"]),
    "UTF-16": (
        lambda t, d: (t / "u16.csv").write_text("time_s,theta_deg\n1,2\n", encoding="utf-16") and t / "u16.csv",
        [],
        2,
        ["u16.csv", "UTF-16"],
    ),
    "sparse 200 MB": (_sparse, [], 2, ["sparse.csv", "NUL byte at byte", "never completely written"]),
    "time in ms": (_ms, [], 2, ["ms.csv", "looks like milliseconds", "--map time_s=time_s:ms"]),
    "time in ms + resample": (_ms, ["--resample"], 2, ["ms.csv", "would make", "refused", "milliseconds"]),
    "map: unit of another quantity": (
        lambda t, d: _csv(t, d),
        ["--map", "theta_deg=theta_deg:A"],
        2,
        ["--map theta_deg=theta_deg:A", "'A' is not a unit of angle"],
    ),
    "map: unknown unit": (lambda t, d: _csv(t, d), ["--map", "i_in_A=i_in_A:V"], 2, ["'V' is not a unit of current"]),
    "map: wrong signal name": (
        lambda t, d: _csv(t, d),
        ["--map", "i_in_A=Iq:mA"],
        2,
        ["s.csv", "missing column 'Iq'", "mapped from --map i_in_A=Iq"],
    ),
    "map: kA for amperes": (
        lambda t, d: _csv(t, d, "big.csv"),
        ["--map", "i_in_A=i_in_A:kA"],
        2,
        ["big.csv", "implausible for a drive limited to 70 A", "--map i_in_A=NAME:mA"],
    ),
    "header c_em contradicts --cem": (
        lambda t, d: _csv(t, d, head="# c_em_N_s_m = 1500\n"),
        ["--cem", "0"],
        2,
        ["s.csv", "recorded at c_em = 1500", "c_em = 0 was asked for"],
    ),
    "header c_em not a number": (
        lambda t, d: _csv(t, d, head="# c_em_N_s_m = hard\n"),
        [],
        2,
        ["s.csv", "c_em_N_s_m = 'hard'", "not a number"],
    ),
    "--cem negative": (lambda t, d: _csv(t, d), ["--cem", "-5"], 2, ["--cem -5"]),
    "non-uniform time (CSV)": (lambda t, d: _csv(t, _drop_row(d)), [], 2, ["s.csv", "not uniformly sampled", "line 503"]),
    "ragged row": (
        lambda t, d: (t / "rag.csv").write_text(d.to_csv(index=False) + "6.0,0,0,0,0,0,0,0,9\n") and t / "rag.csv",
        [],
        2,
        ["rag.csv", "not a valid CSV table"],
    ),
    "folder": (lambda t, d: t, [], 2, ["is a folder"]),
    # --- Parquet
    "parquet truncated": (lambda t, d: _truncate(_parquet(t, d)), [], 2, ["s.parquet", "not a readable Parquet file"]),
    "parquet wrong names": (
        lambda t, d: _parquet(t, d.rename(columns={"theta_deg": "Angle"})),
        [],
        2,
        ["s.parquet", "missing column 'theta_deg'", "Angle"],
    ),
    "parquet text column": (
        lambda t, d: _parquet(t, d.assign(i_in_A=d["i_in_A"].astype(str))),
        [],
        2,
        ["s.parquet", "'i_in_A' holds string"],
    ),
    "parquet unit metadata": (
        lambda t, d: _parquet(t, d, unit=("theta_deg", "V")),
        [],
        2,
        ["s.parquet", "'theta_deg' is in 'V', not a unit of angle"],
    ),
    "parquet non-uniform time": (lambda t, d: _parquet(t, _drop_row(d)), [], 2, ["s.parquet", "not uniformly", "sample 500"]),
    "parquet is CSV inside": (
        lambda t, d: (t / "x.parquet").write_text(d.to_csv(index=False)) and t / "x.parquet",
        [],
        2,
        ["x.parquet", "not a PARQUET file"],
    ),
    # --- MATLAB
    "mat truncated": (lambda t, d: _truncate(_mat(t, d)), [], 2, ["s.mat", "not a readable MATLAB file"]),
    "mat wrong names": (lambda t, d: _mat(t, d.rename(columns={"i_in_A": "Iq"})), [], 2, ["s.mat", "missing variable 'i_in_A'", "Iq"]),
    "mat matrix": (
        lambda t, d: _mat(t, d.drop(columns=["theta_deg"]), extra={"theta_deg": np.ones((3, 4))}),
        [],
        2,
        ["s.mat", "'theta_deg' is a 3x4 matrix"],
    ),
    "mat non-uniform time": (lambda t, d: _mat(t, _drop_row(d)), [], 2, ["s.mat", "not uniformly sampled"]),
    "mat v7.3 truncated": (
        lambda t, d: _truncate(
            (t / "v73.mat").write_bytes(b"MATLAB 7.3 MAT-file".ljust(512, b" ") + b"\x89HDF\r\n\x1a\n" + b"\0" * 4000) and t / "v73.mat"
        ),
        [],
        2,
        ["v73.mat", "not a readable MATLAB v7.3"],
    ),
    # --- MDF4
    "mf4 truncated": (lambda t, d: _truncate(_mdf(t, d), 0.3), [], 2, ["s.mf4", "MDF"]),
    "not a bench sweep": (_not_a_bench_sweep, [], 2, ["the fitted parameters:", "implausible", "does not look like a closed-loop sweep"]),
    "mf4 wrong names": (
        lambda t, d: _mdf(t, d.rename(columns={"theta_deg": "LeverAngle"})),
        [],
        2,
        ["s.mf4", "missing channel 'theta_deg'", "LeverAngle"],
    ),
    "mf4 wrong unit": (
        lambda t, d: _mdf(t, d, units={"theta_deg": "V"}),
        [],
        2,
        ["s.mf4", "signal 'theta_deg' is in 'V', not a unit of angle"],
    ),
    "mf4 unit overridden by the map": (
        lambda t, d: _mdf(t, d, units={"i_in_A": "V"}),
        ["--map", "i_in_A=i_in_A:kA"],
        2,
        ["s.mf4", "implausible for a drive limited to 70 A"],
    ),
    "mf4 two time bases": (
        lambda t, d: _mdf(t, d, stamps=d["time_s"].to_numpy()[:1000] + 1e-4),
        ["--map", "force_N=late_force"],
        2,
        ["s.mf4", "'late_force' is sampled on another time base"],
    ),
    "mf4 non-uniform time": (lambda t, d: _mdf(t, _drop_row(d)), [], 2, ["s.mf4", "not uniformly sampled", "sample 500"]),
    # --- CAN logs
    "blf truncated": (lambda t, d: _truncate(_can(t, d)), [], 2, ["run.blf"]),
    "blf no reference": (lambda t, d: _can(t, d, ref=False), [], 2, ["run.blf", "does not put theta_ref on CAN", "--reference chirp:"]),
    "blf bad reference spec": (
        lambda t, d: _can(t, d, ref=False),
        ["--reference", "chirp:0.5:1"],
        2,
        ["--reference chirp:0.5:1", "expected chirp:AMP_DEG:F0_HZ:F1_HZ"],
    ),
    "blf lost frame": (
        lambda t, d: _can(t, d, mutate=_drop_sensor),
        [],
        2,
        ["run.blf", "sensor counter jumps", "sample 300", "frames were lost"],
    ),
    "blf bad checksum": (lambda t, d: _can(t, d, mutate=_bad_checksum), [], 2, ["run.blf", "sample 200 fails its checksum"]),
    "blf not a rig log": (
        lambda t, d: _can(t, d, mutate=lambda ms: [m for m in ms if m.arbitration_id != 256]),
        [],
        2,
        ["run.blf", "no SENSOR frames"],
    ),
    "blf with --map": (lambda t, d: _can(t, d), ["--map", "theta_deg=Angle"], 2, ["run.blf", "--map does not apply"]),
    "blf extension, CSV inside": (lambda t, d: (t / "x.blf").write_text("time_s\n0\n") and t / "x.blf", [], 2, ["x.blf", "not a BLF file"]),
    "asc truncated mid-line": (lambda t, d: _truncate(_can(t, d, "run.asc"), 0.5), [], 2, ["run.asc"]),
    # --- plausibly wrong fits (exit 1, identified.toml not written)
    "current sign flipped": (
        _flip,
        [],
        1,
        ["identified.toml not written", "plausibly wrong", "fit", "below 90 %", "--accept-implausible writes it anyway"],
    ),
    "current sign flipped, --force": (_flip, ["--force"], 1, ["identified.toml not written", "below 90 %"]),
    "current channel x3": (
        _current_x3,
        [],
        1,
        ["identified.toml not written", "contradicts K_in = 3 N*m/A", "reads the current x3", "--accept-implausible"],
    ),
    # --- a stated c_em the load cell contradicts (exit 2, both values)
    "header c_em 0, recorded at 1500": (
        lambda t, d: _cem1500(t, "# c_em_N_s_m = 0\n"),
        [],
        2,
        ["cem1500.csv", "c_em = 0 N*s/m (its header) contradicts the load-cell force", "gives c_em = 150", "N*s/m"],
    ),
    "--cem 0, recorded at 1500": (
        lambda t, d: _cem1500(t, "", "cem1500b.csv"),
        ["--cem", "0"],
        2,
        ["cem1500b.csv", "--cem 0 N*s/m contradicts the load-cell force", "gives c_em = 150"],
    ),
    "header c_em negative": (lambda t, d: _csv(t, d, head="# c_em_N_s_m = -5\n"), [], 2, ["s.csv", "c_em_N_s_m = -5", ">= 0"]),
    "parquet metadata c_em negative": (
        lambda t, d: _parquet(t, d, table=pa.Table.from_pandas(d, preserve_index=False).replace_schema_metadata({"c_em_N_s_m": "-5"})),
        [],
        2,
        ["s.parquet", "c_em_N_s_m = -5", "must be a damping >= 0"],
    ),
}


@pytest.mark.parametrize("case", list(CASES))
def test_identify_bad_input(case, tmp_path, good, capsys):
    build, extra, code, phrases = CASES[case]
    d = tmp_path / "in"
    d.mkdir()
    path = build(d, good)
    out = tmp_path / "out"
    rc = main(["identify", str(path), "--out", str(out), "--quiet", "--structure", "base", *extra])
    err = capsys.readouterr().err.strip().splitlines()
    err = [e for e in err if not e.startswith("remsa-tune: warning:")]
    assert rc == code, (case, err)
    assert len(err) == 1 and err[0].startswith("remsa-tune: error:"), err
    assert "Traceback" not in err[0]
    for ph in phrases:
        assert ph in err[0], (ph, err[0])
    assert not (out / "identified.toml").exists()


def test_a_corrupt_mf4_is_one_line_in_a_real_process(tmp_path, good):
    """asammdf's half-built MDF4 of a truncated file fails again in its __del__; in a real process
    (where no test harness catches it) stderr still has the one error line and no traceback."""
    import subprocess
    import sys

    path = _truncate(_mdf(tmp_path, good), 0.3)
    r = subprocess.run(
        [sys.executable, "-m", "remsa_tune.cli", "identify", str(path), "--out", str(tmp_path / "out")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2 and r.stderr.startswith("remsa-tune: error: "), r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr, r.stderr


def test_bom_and_comments_are_read(tmp_path, good):
    """A UTF-8 BOM before the comment lines, and conditions in the comments, load cleanly."""
    p = tmp_path / "bom.csv"
    p.write_text("\ufeff# made in a spreadsheet\n# c_em_N_s_m = 250\n\n" + good.to_csv(index=False), encoding="utf-8")
    sw = data.load_sweep(p, Ts=TS, i_sat=70)
    assert sw.c_em_N_s_m == 250 and sw.comments[0] == "made in a spreadsheet" and sw.n == len(good)


def test_refusals_stay_small_in_memory(tmp_path, good):
    """A 200 MB sparse file and a ms time column with --resample are refused within a few MB."""
    for build, kw in ((_sparse, {}), (_ms, {"resample": True})):
        path = build(tmp_path, good)
        tracemalloc.start()
        with pytest.raises(UserError):
            data.load_sweep(path, Ts=TS, i_sat=70, **kw)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        assert peak < 64e6, (path.name, peak)


@pytest.mark.slow  # two fits of a sign-flipped 30 s recording: ~80 s on 2 cores
def test_plausibly_wrong_fit_is_written_with_accept_implausible(tmp_path, good, capsys):
    """--accept-implausible (not --force, which only overwrites) writes identified.toml anyway, with the
    reasons in its [meta] and the JSON warnings."""
    import json

    path = _flip(tmp_path, good)
    rc = main(["identify", str(path), "--out", str(tmp_path / "o"), "--quiet", "--structure", "base", "--force", "--json"])
    assert rc == 1  # --force overwrites, it does not accept a wrong fit
    assert not (tmp_path / "o" / "identified.toml").exists()
    capsys.readouterr()
    rc = main(["identify", str(path), "--out", str(tmp_path / "a"), "--quiet", "--structure", "base", "--accept-implausible", "--json"])
    cap = capsys.readouterr()
    assert rc == 0
    rep = json.loads(cap.out)
    assert any("below 90 %" in w for w in rep["warnings"])
    assert "remsa-tune: warning:" in cap.err
    ident = P.load_params(tmp_path / "a" / "identified.toml")
    assert "below 90 %" in ident.meta["warnings"]
    assert "accept_implausible" in ident.meta["accept_implausible"]
