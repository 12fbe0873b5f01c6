"""remsa-tune: hardware-in-the-loop testing of rotary electromagnetic shock absorbers."""

__version__ = "0.1.0"
