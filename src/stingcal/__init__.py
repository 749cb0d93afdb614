"""stingcal: calibration, tare, versioning and reduction for wind-tunnel dynamic-stability rigs."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("stingcal")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0+source"
