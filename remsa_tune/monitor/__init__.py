"""The live monitor: a Bokeh page in its own process, fed by the rig loop through shared memory
(:class:`MonitorLink`), with a Stop button; and the replay of a finished run's CAN log."""

from .link import MonitorLink
from .process import Monitor

__all__ = ["Monitor", "MonitorLink"]
