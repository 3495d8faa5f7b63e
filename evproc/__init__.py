"""evproc: offline event-camera obstacle perception for UAV logs."""

__version__ = "0.1.0"
