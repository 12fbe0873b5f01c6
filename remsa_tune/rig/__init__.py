"""The rig loop over CAN (python-can), its frames (cantools DBC), the twin node and safety."""
