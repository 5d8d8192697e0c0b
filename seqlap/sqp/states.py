"""The codes of a QP's row and bound states in the active-set layer.

A row is inactive, held at its lower or upper bound (or at both, an equality), or
elastic (its slack takes the violation, its multiplier fixed at the l1 weight);
a variable of the step is free or fixed at its lower or upper bound.
"""

from __future__ import annotations

import numpy as np

# row states
INACTIVE, LOWER, UPPER, EQUAL, ELASTIC_LO, ELASTIC_HI = range(6)
HELD = (LOWER, UPPER, EQUAL)  # rows held at a bound
# bound states of the step
FREE, AT_LB, AT_UB = range(3)


def held(rows: np.ndarray) -> np.ndarray:
    """Mask of the rows held at a bound (the active rows of the linear system)."""
    return np.isin(rows, HELD)
