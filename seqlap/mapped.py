"""A CasADi function mapped over the intervals of a lap, evaluated in place.

CasADi's buffer interface lets a Function read its inputs from and write its outputs
to numpy arrays directly, without converting to and from ``DM``.  The collocation
NLP's values (:meth:`seqlap.collocation.CollocationNLP.evaluate`) and the SQP's
per-interval derivatives (:mod:`seqlap.sqp.stage_eval`) are evaluated this way.
"""

from __future__ import annotations

import threading

import casadi as ca
import numpy as np


class Mapped:
    """``fn`` mapped over n intervals (on ``threads`` threads), evaluated in place.

    Inputs are (n, size) C-ordered arrays (a column of CasADi's (size, n) matrix is
    one interval, which is exactly a row of numpy's), outputs likewise (one row of
    nonzeros per interval).  Calls are serialised: the buffers are shared.
    """

    def __init__(self, fn: ca.Function, n: int, threads: int = 1):
        mapped = fn.map(n, "thread", threads) if threads > 1 else fn.map(n)
        self._buf, self._eval = mapped.buffer()
        self.args = [np.zeros((n, fn.size1_in(i))) for i in range(fn.n_in())]
        self.res = [np.zeros((n, fn.nnz_out(j))) for j in range(fn.n_out())]
        for i, a in enumerate(self.args):
            self._buf.set_arg(i, memoryview(a))
        for j, r in enumerate(self.res):
            self._buf.set_res(j, memoryview(r))
        self._lock = threading.Lock()

    def __call__(self, *inputs: np.ndarray) -> list[np.ndarray]:
        """The outputs (copies, (n, nnz) each) at ``inputs`` ((n, size) each)."""
        with self._lock:
            for a, x in zip(self.args, inputs, strict=True):
                np.copyto(a, x)
            self._eval()
            return [r.copy() for r in self.res]
