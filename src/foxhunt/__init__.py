"""foxhunt: find radio emitters with UAVs.

TDOA measurements from two or more UAVs feed a batched extended Kalman filter;
planners steer the UAVs to shrink the estimate's uncertainty (D-, A- or
E-optimality) under turn-rate, speed and geometric constraints.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("foxhunt")
except PackageNotFoundError:  # running from a source tree without installing
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
