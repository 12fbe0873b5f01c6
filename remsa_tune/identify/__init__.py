"""Identification of the bench from measured closed-loop sweeps (section III-A)."""
