"""The DBC's cycle times in the standard attribute (GenMsgCycleTime, whole ms), as `cantools dump` shows them."""

import re
import subprocess
import sys
from pathlib import Path

import cantools

#: the repository's DBC (what data_path ships; read from the checkout so a worktree tests its own copy)
DBC = Path(__file__).resolve().parent.parent / "data" / "remsa_rig.dbc"


def test_gen_msg_cycle_time_is_declared_wherever_the_rate_is_whole_milliseconds():
    dbc = DBC
    db = cantools.database.load_file(str(dbc))
    out = subprocess.run([sys.executable, "-m", "cantools", "dump", str(dbc)], capture_output=True, text=True, check=True).stdout
    shown = dict(re.findall(r"Name:\s+(\w+)\n(?:.*\n)*?\s+Cycle time:\s+(\S+) ms", out))
    whole = 0
    for m in db.messages:
        attrs = m.dbc.attributes
        us = attrs["CycleTime_us"].value if "CycleTime_us" in attrs else None
        if us and us % 1000 == 0:
            whole += 1
            assert m.cycle_time == us // 1000 and shown[m.name] == str(us // 1000), m.name
        else:  # 250 us (or no cycle): no whole-ms figure to state, so none is invented
            assert m.cycle_time is None and shown[m.name] == "-", m.name
    assert whole == 2 and shown["STATUS"] == shown["REMSA_CMD"] == "10"
    text = dbc.read_text()  # the standard attribute itself, beside the private one the rig reads
    assert 'BA_DEF_ BO_ "GenMsgCycleTime" INT' in text and 'BA_ "GenMsgCycleTime" BO_ 240 10;' in text
