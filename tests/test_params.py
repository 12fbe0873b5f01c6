"""Parameter files: nominal values, exact round trips, every defect as a one-line UserError."""

from __future__ import annotations

import math
import tomllib

import pytest

from remsa_tune import params as P
from remsa_tune.errors import UserError

from conftest import assert_one_line_error, nominal_tables, run_cli, toml_text, write_toml

# ---------------------------------------------------------------- nominal values


def test_nominal_has_the_paper_appendix_values(nominal):
    """The built-in file carries the Appendix A-D numbers the notes anchor on."""
    d = nominal.as_dict()
    assert d["k_h"] == 1.695e13 and d["c_h"] == 8.0e10
    assert d["A_p"] == 1.05e-4 and d["D_p"] == 1.81e-6 and d["J_theta"] == 0.1
    assert d["m_s"] == 416.5 and d["m_u"] == 40.0 and d["k_s"] == 23260.0 and d["k_u"] == 223000.0
    assert (d["P"], d["I"], d["D"], d["N"], d["Ts"]) == (3.0, 0.1, 0.03, 600.0, 2.5e-4)
    assert d["m_eq"] == 5.58 and d["c_eq"] == 200.0 and d["i_sat"] == 70.0
    assert d["tau_r"] == pytest.approx(1 / 87.35, rel=1e-15)
    assert d["n0"] == 0.1 and d["n_min"] == 0.01
    assert nominal.source.endswith("nominal.toml")
    assert nominal.meta["source"].startswith("paper")


def test_flat_names_are_unique_and_match_vector(nominal):
    """Bare names are unique (ParamView and --set rely on it) and vector() follows names()."""
    names = P.Params.names()
    assert len(names) == len(set(names)) == len(nominal.vector())
    for g in P.GROUPS:
        for k, v in vars(getattr(nominal, g)).items():
            assert nominal[k] == v
    info = P.param_info()
    assert set(info) == set(names)
    assert info["k_h"]["group"] == "bench" and info["k_h"]["unit"] == "N/m^5"


# ---------------------------------------------------------------- round trips


def _awkward(nominal):
    """Values whose decimal form is not short: a round trip must keep every bit."""
    return nominal.replace(k_h=1.695e13 * (1 + 2**-50), tau_r=1 / 87.35, c_p=0.1 + 0.2, F_c=5e-324, P=3.0000000000000004, n_min=1 / 3)


def test_write_load_round_trip_is_exact(nominal, tmp_path):
    """write_params -> load_params returns every value bit-for-bit, and the meta table."""
    p = _awkward(nominal)
    path = P.write_params(p, tmp_path / "sub" / "p.toml", meta={"fit": "unit test"})
    q = P.load_params(path)
    assert q.as_dict() == p.as_dict()
    for a, b in zip(q.vector(), p.vector()):
        assert a == b and type(a) is float
    assert q.meta == {**p.meta, "fit": "unit test"}
    assert q.source == str(path)


def test_dumps_load_round_trip_is_exact(nominal, tmp_path):
    """dumps_params text written verbatim loads back to equal groups (dataclass equality)."""
    p = _awkward(nominal)
    f = tmp_path / "p.toml"
    f.write_text(P.dumps_params(p), encoding="utf-8")
    q = P.load_params(f)
    for g in P.GROUPS:
        assert getattr(q, g) == getattr(p, g)


def test_meta_strings_with_quotes_backslashes_newlines_round_trip(nominal, tmp_path):
    """Meta values needing escapes survive dumps -> load unchanged."""
    meta = {"note": 'he said "ok" \\ C:\\path\nsecond line\tend', "unicode": "θ_l ±3 dB, N·s/m"}
    q = P.load_params(P.write_params(nominal, tmp_path / "p.toml", meta=meta))
    assert q.meta["note"] == meta["note"] and q.meta["unicode"] == meta["unicode"]


@pytest.mark.parametrize(
    "meta",
    [
        {"fitted by": "identification run 3"},  # key with a space (needs quoting in TOML)
        {"rig.oil": "hot"},  # dotted key would become a nested table
        {"log": "line1\r\nline2"},  # carriage return must be escaped in TOML
        {"raw": "bell\x07"},  # control character must be escaped in TOML
    ],
    ids=["key-with-space", "dotted-key", "carriage-return", "control-char"],
)
def test_any_meta_table_round_trips(nominal, tmp_path, meta):
    """write_params writes a file load_params reads back, whatever free-text meta it was given."""
    path = P.write_params(nominal, tmp_path / "p.toml", meta=meta)
    q = P.load_params(path)
    for k, v in meta.items():
        assert q.meta.get(k) == v


def test_write_params_refuses_to_overwrite_without_force(nominal, tmp_path):
    """An existing file is kept unless force=True, and the error says how to proceed."""
    f = tmp_path / "p.toml"
    f.write_text("keep me", encoding="utf-8")
    with pytest.raises(UserError) as exc:
        P.write_params(nominal, f)
    assert "force" in str(exc.value) and exc.value.fields == ("force",) and str(f) in str(exc.value)
    assert "--force" not in str(exc.value)  # the library names the field; the CLI says the flag
    assert f.read_text(encoding="utf-8") == "keep me"
    P.write_params(nominal, f, force=True)
    assert P.load_params(f).as_dict() == nominal.as_dict()


# ---------------------------------------------------------------- bad files


def _set(group, key, value):
    def mutate(t):
        t.setdefault(group, {})[key] = value

    return mutate


def _delete(group, key):
    def mutate(t):
        del t[group][key]

    return mutate


BAD_FILES = {
    "unknown-table": (_set("nope", "x", 1.0), ["nope"]),
    "unknown-key": (_set("bench", "k_hh", 1.0), ["bench.k_hh"]),
    "missing-key": (_delete("bench", "k_h"), ["bench.k_h", "missing"]),
    "string-value": (_set("bench", "k_h", "1.695e13"), ["bench.k_h", "number"]),
    "bool-value": (_set("quarter_car", "m_s", True), ["quarter_car.m_s", "number"]),
    "negative-mass": (_set("quarter_car", "m_s", -416.5), ["quarter_car.m_s", "> 0"]),
    "zero-Ts": (_set("controller", "Ts", 0.0), ["controller.Ts", "> 0"]),
    "negative-damping": (_set("bench", "c_p", -1.0), ["bench.c_p", ">= 0"]),
    "nan": (_set("bench", "c_h", float("nan")), ["bench.c_h", "finite"]),
    "inf": (_set("remsa", "l_r", float("inf")), ["remsa.l_r", "finite"]),
    "huge-integer": (_set("bench", "k_h", 10**400), ["bench.k_h"]),
}


def _bad_file(tmp_path, case):
    mutate, needles = BAD_FILES[case]
    t = nominal_tables()
    mutate(t)
    return write_toml(tmp_path / f"bad-{case}.toml", t), needles


@pytest.mark.parametrize("case", list(BAD_FILES))
def test_bad_file_raises_user_error_naming_key_and_file(tmp_path, case):
    """Each defect in a parameter file is a UserError whose message names the key and the file."""
    path, needles = _bad_file(tmp_path, case)
    with pytest.raises(UserError) as exc:
        P.load_params(path)
    msg = str(exc.value)
    assert str(path) in msg
    for n in needles:
        assert n in msg


def test_table_that_is_not_a_table_is_rejected(tmp_path):
    """`bench = 1` instead of a [bench] table is a UserError naming 'bench' and the file."""
    t = nominal_tables()
    t.pop("bench")
    path = tmp_path / "p.toml"
    path.write_text("bench = 1\n" + toml_text(t), encoding="utf-8")
    with pytest.raises(UserError, match=r"'bench' must be a table") as exc:
        P.load_params(path)
    assert str(path) in str(exc.value)


def test_invalid_toml_is_a_user_error_naming_the_file(tmp_path):
    """A syntax error is reported as 'not valid TOML' with the file name."""
    path = tmp_path / "broken.toml"
    path.write_text("[bench]\nk_h = = 3\n", encoding="utf-8")
    with pytest.raises(UserError, match="not valid TOML") as exc:
        P.load_params(path)
    assert str(path) in str(exc.value)


def test_missing_file_is_a_user_error(tmp_path):
    """A path that does not exist is reported as not found."""
    with pytest.raises(UserError, match="not found"):
        P.load_params(tmp_path / "nope.toml")


def test_integer_values_are_accepted_as_floats(tmp_path, nominal):
    """TOML integers (m_s = 416) are valid numbers and load as floats."""
    t = nominal_tables()
    t["quarter_car"]["m_s"] = 416
    q = P.load_params(write_toml(tmp_path / "p.toml", t))
    assert q.quarter_car.m_s == 416.0 and isinstance(q.quarter_car.m_s, float)


def test_replace_validates(nominal):
    """Params.replace rejects unknown names and unphysical values, and leaves the original alone."""
    with pytest.raises(UserError, match="unknown parameter 'nope'"):
        nominal.replace(nope=1.0)
    with pytest.raises(UserError, match="quarter_car.m_s"):
        nominal.replace(m_s=-1.0)
    q = nominal.replace(k_h=2e13)
    assert q.bench.k_h == 2e13 and nominal.bench.k_h == 1.695e13


# ---------------------------------------------------------------- through the CLI


@pytest.mark.parametrize("case", list(BAD_FILES))
def test_cli_params_bad_file_is_one_line_exit_2(tmp_path, capsys, case):
    """`params --params BAD` exits 2 with one 'remsa-tune: error:' line naming the file, no traceback."""
    path, needles = _bad_file(tmp_path, case)
    code, out, err = run_cli(capsys, "params", "--params", path)
    assert_one_line_error(code, err, str(path), *needles)
    assert out == ""


def test_cli_params_invalid_toml_is_one_line_exit_2(tmp_path, capsys):
    """Invalid TOML through the CLI: exit 2, one line, no traceback."""
    path = tmp_path / "broken.toml"
    path.write_text("[bench\nk_h = 1\n", encoding="utf-8")
    code, _, err = run_cli(capsys, "params", "--params", path)
    assert_one_line_error(code, err, str(path), "TOML")


def _printed(out: str) -> dict:
    """`params` prints a complete parameter file: its values as one flat dict."""
    t = tomllib.loads(out)
    return {k: v for g in P.GROUPS for k, v in t[g].items()}


def test_cli_params_prints_a_loadable_nominal_file(capsys, tmp_path, nominal):
    """`params` with no options prints the nominal values as a file load_params accepts."""
    code, out, err = run_cli(capsys, "params")
    assert code == 0 and err == ""
    f = tmp_path / "printed.toml"
    f.write_text(out, encoding="utf-8")
    assert P.load_params(f).as_dict() == nominal.as_dict()


def test_cli_set_changes_k_h(capsys, nominal):
    """--set k_h=2e13 changes k_h and nothing else."""
    code, out, _ = run_cli(capsys, "params", "--set", "k_h=2e13")
    assert code == 0
    got = _printed(out)
    assert got["k_h"] == 2e13
    assert {k: v for k, v in got.items() if k != "k_h"} == {k: v for k, v in nominal.as_dict().items() if k != "k_h"}


def test_cli_set_dotted_name(capsys):
    """--set bench.k_h=... is the same as the bare name."""
    code, out, _ = run_cli(capsys, "params", "--set", "bench.k_h=3.5e13", "--set", "controller.P=2.5")
    assert code == 0
    got = _printed(out)
    assert got["k_h"] == 3.5e13 and got["P"] == 2.5


@pytest.mark.parametrize(
    "item, needles",
    [
        ("nope=1", ["nope", "unknown"]),
        ("remsa.k_h=1", ["remsa.k_h", "unknown"]),
        ("k_h=abc", ["abc", "not a number"]),
        ("m_s=-1", ["quarter_car.m_s", "> 0"]),
        ("k_h=inf", ["bench.k_h", "finite"]),
        ("k_h", ["name=value"]),
    ],
)
def test_cli_bad_set_is_one_line_exit_2(capsys, item, needles):
    """A bad --set (unknown name, not a number, unphysical, non-finite, no '=') exits 2 with one line."""
    code, out, err = run_cli(capsys, "params", "--set", item)
    assert_one_line_error(code, err, "--set", *needles)
    assert out == ""


def test_cli_override_overlays_only_given_keys(capsys, tmp_path, nominal):
    """--override partial.toml changes exactly the keys it names; --set applies after it."""
    partial = write_toml(tmp_path / "partial.toml", {"bench": {"k_h": 2.2e13, "c_h": 9e10}, "quarter_car": {"m_s": 400.0}})
    code, out, _ = run_cli(capsys, "params", "--override", partial)
    assert code == 0
    got = _printed(out)
    changed = {"k_h": 2.2e13, "c_h": 9e10, "m_s": 400.0}
    assert got == {**nominal.as_dict(), **changed}

    code, out, _ = run_cli(capsys, "params", "--override", partial, "--set", "k_h=1e13")
    assert code == 0
    assert _printed(out) == {**nominal.as_dict(), **changed, "k_h": 1e13}


def test_cli_bad_override_names_the_override_file(capsys, tmp_path):
    """An unphysical value in an --override file is reported against that file."""
    partial = write_toml(tmp_path / "partial.toml", {"controller": {"Ts": -1.0}})
    code, _, err = run_cli(capsys, "params", "--override", partial)
    assert_one_line_error(code, err, str(partial), "controller.Ts")


def test_resolve_applies_file_then_overrides_then_sets(tmp_path, nominal):
    """resolve(): params file, then override files in order, then --set."""
    base = P.write_params(nominal.replace(k_s=20000.0), tmp_path / "base.toml")
    o1 = write_toml(tmp_path / "o1.toml", {"quarter_car": {"k_s": 21000.0, "k_u": 2e5}})
    o2 = write_toml(tmp_path / "o2.toml", {"quarter_car": {"k_u": 2.1e5}})
    p = P.resolve(base, [o1, o2], ["k_s=22000"])
    assert (p.quarter_car.k_s, p.quarter_car.k_u) == (22000.0, 2.1e5)
    assert p.source == f"{base} + {o1} + {o2}"
    assert math.isclose(p.bench.k_h, nominal.bench.k_h)


def test_cli_missing_override_file_is_one_line_exit_2(capsys, tmp_path):
    """--override with a path that does not exist: exit 2, one line naming the file."""
    missing = tmp_path / "nope.toml"
    code, out, err = run_cli(capsys, "params", "--override", missing)
    assert_one_line_error(code, err, str(missing), "not found")
    assert out == ""


def test_every_parameter_has_a_plausible_range():
    """A key without a range would pass every file check and then fail at run time."""
    import dataclasses

    names = {
        f.name for groups in (P.GROUPS, P.OPTIONAL_GROUPS, P.DEFAULTED_GROUPS) for cls in groups.values() for f in dataclasses.fields(cls)
    }
    assert names <= set(P.PLAUSIBLE), sorted(names - set(P.PLAUSIBLE))
