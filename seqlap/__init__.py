"""seqlap: time-optimal race-car trajectories on wheel-specific friction maps.

The physics and the transcription follow Christ, Wischnewski, Heilmeier and Lohmann,
"Time-optimal trajectory planning for a race car considering variable tyre-road
friction coefficients", Vehicle System Dynamics, 2019.
"""

from seqlap.errors import InputError, SeqlapError, SolverError

__version__ = "0.1.0"

__all__ = ["InputError", "SeqlapError", "SolverError", "__version__"]
