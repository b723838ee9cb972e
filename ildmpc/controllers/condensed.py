"""Condensed predictions and the small dense QP that DMPC and ILDMPC solve with OSQP.

The model is linear, so the states over the horizon are an affine function of the inputs:
[X(1); …; X(N)] = F x0 + G U + E e, with e the learned one-step offsets, and
ρ(t) = ρ(0) + t·rate + (L U)_t. Eliminating the states leaves a QP in the 2N inputs (plus
ILDMPC's few safe-set weights) with box constraints: an order of magnitude fewer
variables than the sparse form and a problem OSQP solves in a few dozen iterations. Every
matrix is built once per horizon length; a sample updates vectors (and, for a safe set of
more than one iteration, the few entries of P that couple inputs and weights).
"""

from __future__ import annotations

import clarabel
import numpy as np
import osqp
import scipy.sparse as sp
from numpy.typing import NDArray

from ildmpc.controllers.base import SOLVED

FloatArray = NDArray[np.float64]

OSQP_SETTINGS = {
    "verbose": False,
    "eps_abs": 1e-6,
    "eps_rel": 1e-6,
    "max_iter": 10000,
    "check_termination": 5,  # these small problems converge in a few dozen iterations
    "polishing": False,
    "warm_starting": True,
}


def tolerances(tolerance: float | None) -> dict[str, float]:
    return {} if tolerance is None else {"eps_abs": tolerance, "eps_rel": tolerance}


class DenseQP:
    """min ½ zᵀPz + qᵀz s.t. l ≤ Az ≤ u, P dense, set up once and updated per sample.

    The per-sample calls go to OSQP's extension object (`OSQP._solver`) rather than the
    Python wrapper: the wrapper's `solve` builds a namespace of every info field and its
    `update` looks constants up through importlib on every call, together about 20 µs
    against 5 µs of solving here. The extension's methods are the ones the wrapper itself
    calls (osqp 1.x); `tests/test_controllers.py` checks the two paths agree.
    """

    def __init__(
        self,
        p: FloatArray,
        a: sp.csc_matrix,
        lower: FloatArray,
        upper: FloatArray,
        *,
        polish: bool = False,
        tolerance: float | None = None,
    ) -> None:
        self.n = len(p)
        # OSQP's infinity, as the wrapper would substitute: the hot path bypasses it.
        infinity = osqp.constant("OSQP_INFTY")
        self.lower = np.maximum(lower, -infinity)
        self.upper = np.minimum(upper, infinity)
        self.solver = osqp.OSQP()
        # Polishing refines the point on its active set; OSQP 1.x prints a line to stdout
        # whenever it finds none, so it stays off unless a problem asks for it.
        self.solver.setup(
            sp.triu(sp.csc_matrix(p), format="csc"),
            np.zeros(self.n),
            a,
            self.lower,
            self.upper,
            **{**OSQP_SETTINGS, "polishing": polish, **tolerances(tolerance)},
        )
        self._ext = self.solver._solver
        # Kept for the rare problem ADMM does not finish (see `_interior_point`).
        self._p = sp.triu(sp.csc_matrix(p), format="csc")
        self._a = sp.csc_matrix(a, copy=True)

    def solve(
        self,
        q: FloatArray,
        *,
        lower: FloatArray | None = None,
        upper: FloatArray | None = None,
        a_values: FloatArray | None = None,
        a_index: NDArray[np.int64] | None = None,
        start: FloatArray | None = None,
    ) -> tuple[FloatArray, str]:
        """Solve with a new q (and, if given, new bounds and matrix entries of A), from
        the primal point `start` if given (the duals stay those of the last solve)."""
        self._ext.update_data_vec(q=q, l=lower, u=upper)
        if a_values is not None:
            self._ext.update_data_mat(P_x=None, P_i=None, A_x=a_values, A_i=a_index)
            self._a.data[a_index] = a_values
        if start is not None:
            self._ext.warm_start(start, None)
        self._ext.solve()
        status = str(self._ext.info.status)
        if status == SOLVED:
            return self._ext.solution.x, status
        return self._interior_point(
            q,
            self.lower if lower is None else lower,
            self.upper if upper is None else upper,
            status,
        )

    def _interior_point(
        self, q: FloatArray, lower: FloatArray, upper: FloatArray, admm_status: str
    ) -> tuple[FloatArray, str]:
        """The same problem by Clarabel, for the few that ADMM does not finish to its
        tolerance within its iteration limit (a stiff terminal weight with tight bounds): an
        interior-point method does not mind the conditioning, at about 1 ms a problem."""
        infinity = osqp.constant("OSQP_INFTY")
        equal = lower == upper
        above = ~equal & (upper < infinity)
        below = ~equal & (lower > -infinity)
        a = self._a
        rows = sp.vstack([a[equal], a[above], -a[below]], format="csc")
        b = np.concatenate([upper[equal], upper[above], -lower[below]])
        cones = [
            clarabel.ZeroConeT(int(equal.sum())),
            clarabel.NonnegativeConeT(int(above.sum() + below.sum())),
        ]
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        solution = clarabel.DefaultSolver(self._p, q, rows, b, cones, settings).solve()
        status = str(solution.status)
        if status == "Solved":
            return np.asarray(solution.x), SOLVED
        if status == "AlmostSolved":
            return np.asarray(solution.x), f"{SOLVED} inaccurate"
        return np.full(self.n, np.nan), f"{admm_status}; clarabel {status}"
