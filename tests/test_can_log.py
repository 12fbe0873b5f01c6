"""A run's files and its CAN log: one reader with one checksum policy, the transmit table from the DBC."""

from __future__ import annotations

import can
import pytest

from remsa_tune.can_frames import OWN_FRAMES, codecs, database, transmit_table
from remsa_tune.can_log import CanLog, run_files, signal_table_beside
from remsa_tune.errors import UserError
from remsa_tune.monitor.replay import blf_snapshots


def _write_log(path, n: int, bad: set[int]) -> None:
    """n SENSOR frames (each answered by a DRIVE_CMD) bracketed by STATUS running/safe; the SENSOR
    frames of the samples in ``bad`` carry a wrong checksum."""
    c = codecs()
    sens, drv, st = c["SENSOR"], c["DRIVE_CMD"], c["STATUS"]
    with can.Logger(str(path)) as log:
        log(can.Message(timestamp=0.0, arbitration_id=st.frame_id, is_extended_id=False, data=st.encode({"ST_State": 2})))
        for k in range(n):
            data = bytearray(sens.encode({"SNS_LeverAngle": 0.01 * k, "SNS_Force": k, "SNS_Counter": k % 16, "SNS_PressureSel": 0}))
            if k in bad:
                data[4] ^= 0x0F  # the checksum's nibble (start bit 32)
            t = (k + 1) * 2.5e-4
            log(can.Message(timestamp=t, arbitration_id=sens.frame_id, is_extended_id=False, is_rx=True, data=bytes(data)))
            log(can.Message(timestamp=t, arbitration_id=drv.frame_id, is_extended_id=False, data=drv.encode({"DRV_Current": 0.04 * k})))
        log(can.Message(timestamp=1.0, arbitration_id=st.frame_id, is_extended_id=False, data=st.encode({"ST_State": 4})))


def test_a_bad_checksum_is_refused_by_default_and_skipped_only_when_asked(tmp_path):
    log = tmp_path / "run.blf"
    _write_log(log, 12, bad={5})
    with pytest.raises(UserError, match="SENSOR frame at sample 5 fails its checksum"):
        list(CanLog(log))
    frames = CanLog(log, skip_bad_checksums=True)
    sensor = [f.signals["SNS_Force"] for f in frames if f.name == "SENSOR"]
    assert frames.skipped_checksums == 1 and frames.sensor_frames == 11
    assert sensor == [k for k in range(12) if k != 5]


def test_the_replay_reports_the_frames_it_skipped(tmp_path, nominal):
    log = tmp_path / "run.blf"
    _write_log(log, 300, bad={7, 8})
    final = blf_snapshots(log, nominal)[-1]["watchdog_state"]
    assert "2 SENSOR frames failing their checksum skipped" in final, final
    _write_log(log, 300, bad=set())
    assert "skipped" not in blf_snapshots(log, nominal)[-1]["watchdog_state"]


def test_a_runs_file_names_and_the_table_beside_its_log(tmp_path):
    assert run_files(tmp_path / "run.blf") == (tmp_path / "run.blf", tmp_path / "run.csv", tmp_path / "run.events.json")
    assert run_files(tmp_path / "run.csv").table == tmp_path / "run.signals.csv"  # never the log itself
    assert run_files(tmp_path / "run.blf", tmp_path / "t.parquet").table == tmp_path / "t.parquet"
    log = tmp_path / "run.csv"
    log.write_text("")
    assert signal_table_beside(log) is None
    (tmp_path / "run.parquet").write_bytes(b"")
    assert signal_table_beside(log) == tmp_path / "run.parquet"
    (tmp_path / "run.signals.csv").write_text("")
    assert signal_table_beside(log) == tmp_path / "run.signals.csv"


def test_the_transmit_table_is_the_dbcs():
    """Every frame the DBC has RT send, with its counter first and every other signal but the checksum."""
    tx = transmit_table("RT")
    assert set(tx) == set(OWN_FRAMES) == {"DRIVE_CMD", "STATUS", "REMSA_CMD"}
    for name, t in tx.items():
        m = database().get_message_by_name(name)
        assert {t.counter, *t.values} | {s.name for s in m.signals if s.name.endswith("Checksum")} == {s.name for s in m.signals}
        assert t.modulo == m.get_signal_by_name(t.counter).dbc.attributes["CounterModulo"].value
    assert tx["STATUS"].values == ("ST_State", "ST_Fault") and tx["DRIVE_CMD"].modulo == 4


def test_a_packer_of_more_than_three_signals_encodes_as_the_dbc_does():
    """The SENSOR frame (five signals and a checksum) packed per tick equals cantools' encoding."""
    sens = codecs()["SENSOR"]
    names = ("SNS_Counter", "SNS_LeverAngle", "SNS_Force", "SNS_PressureSel", "SNS_PressureB")
    values = (9, -3.2105, 417.0, 1, 55.25)
    data = bytearray(sens.length)
    sens.packer(names)(data, *values)
    assert sens.checksum_ok(bytes(data))
    want = database().get_message_by_name("SENSOR")
    decoded = want.decode(bytes(data))
    for n, v in zip(names, values):
        assert decoded[n] == pytest.approx(v, abs=want.get_signal_by_name(n).scale / 2), n
