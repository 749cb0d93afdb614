"""stingcal: calibration, tare, versioning and reduction for wind-tunnel dynamic-stability rigs."""

#: the package version (pyproject.toml reads it from here); a plain constant, so that a command that only
#: lists the store does not pay for importlib.metadata (about 18 ms of its start-up)
__version__ = "0.1.0"
