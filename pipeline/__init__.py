"""satpose pipeline: truth simulation, stereo rig, measurements, rendering, front end, runs."""

__version__ = "0.1.0"
