"""The rig's CAN frames, re-exported: they live in :mod:`remsa_tune.can_frames` (layer 0), since
the twin and the log readers use them as well as the rig loop."""

from ..can_frames import (  # noqa: F401
    FAULTS,
    FD_DLC,
    MAX_BITRATE,
    MAX_BUS_LOAD_PCT,
    MAX_DATA_BITRATE,
    OWN_FRAMES,
    SCHEDULE,
    STATES,
    FrameCodec,
    Packer,
    TxFrame,
    Unpacker,
    bus_load,
    check_loop_on_bus,
    classic_frame_bits,
    codecs,
    cycle_ticks,
    database,
    fd_frame_seconds,
    frame_checksum,
    frame_value,
    transmit_table,
)
