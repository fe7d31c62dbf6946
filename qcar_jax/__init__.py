"""qcar_jax: differentiable quarter-car active suspension with GPI disturbance observers.

Importing the package switches JAX to float64 (see :mod:`qcar_jax._x64`).
"""

from ._x64 import enable_x64, require_x64

enable_x64()

from . import baselines, controllers, costs, digital, gains, objective, riccati, roads, scenarios, stability  # noqa: E402
from .baselines import LQG, KalmanNoise, LQRWeights, Skyhook  # noqa: E402
from .closed_loop import SCHEMES, closed_loop  # noqa: E402
from .controllers import AbstractController, FixedOrder  # noqa: E402
from .digital import Digital  # noqa: E402
from .extended import Extended  # noqa: E402
from .model import Poles, QuarterCar  # noqa: E402
from .simulate import Trajectory, simulate  # noqa: E402

__all__ = [
    "AbstractController",
    "Digital",
    "Extended",
    "FixedOrder",
    "controllers",
    "KalmanNoise",
    "LQG",
    "LQRWeights",
    "Skyhook",
    "baselines",
    "riccati",
    "Poles",
    "QuarterCar",
    "SCHEMES",
    "Trajectory",
    "closed_loop",
    "costs",
    "digital",
    "objective",
    "scenarios",
    "stability",
    "enable_x64",
    "gains",
    "require_x64",
    "roads",
    "simulate",
]


def _version() -> str:
    import importlib.metadata

    try:
        return importlib.metadata.version("qcar_jax")
    except importlib.metadata.PackageNotFoundError:  # not installed (a bare checkout on the path)
        return "0.1.0"


__version__ = _version()
