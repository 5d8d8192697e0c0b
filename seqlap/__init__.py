"""seqlap: time-optimal race-car trajectories on wheel-specific friction maps.

The physics and the transcription follow Christ, Wischnewski, Heilmeier and Lohmann,
"Time-optimal trajectory planning for a race car considering variable tyre-road
friction coefficients", Vehicle System Dynamics, 2019.
"""

from seqlap.errors import InputError, SeqlapError, SolverError
from seqlap.friction import CirclePatch, FrictionMap, PolygonPatch, ScalePatch
from seqlap.planner import Planner
from seqlap.solution import Solution
from seqlap.track import Track
from seqlap.vehicle import Vehicle, load_vehicle

__version__ = "0.1.0"

__all__ = [
    "CirclePatch",
    "FrictionMap",
    "InputError",
    "Planner",
    "PolygonPatch",
    "ScalePatch",
    "SeqlapError",
    "Solution",
    "SolverError",
    "Track",
    "Vehicle",
    "__version__",
    "load_vehicle",
]
