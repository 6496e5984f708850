"""nanonav: the laptop side (OCU), the simulator and the Python face of the drone's C."""

__version__ = "0.1.0"
