"""The sparse prediction problem that DMPC and ILDMPC share, set up once per horizon.

Decision vector z = [X(1) … X(N), ρ(1) … ρ(N), U(0) … U(N−1), extras], with the model as
equality rows, so that a new sample changes only vectors (and, for ILDMPC, a few matrix
values): OSQP's `update` and warm start, never a new `setup`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sp
from numpy.typing import NDArray

from ildmpc.controllers.base import SOLVED
from ildmpc.model import LinearModel

FloatArray = NDArray[np.float64]

OSQP_SETTINGS = {
    "verbose": False,
    "eps_abs": 1e-6,
    "eps_rel": 1e-6,
    "max_iter": 20000,
    "polishing": True,
    "warm_starting": True,
    "adaptive_rho": True,
}


@dataclass(frozen=True)
class Layout:
    """Where each quantity sits in z for horizon n_h, with n_extra trailing variables."""

    n_h: int
    n_extra: int = 0

    def x(self, t: int) -> slice:  # X(t), t = 1 … N
        return slice(3 * (t - 1), 3 * t)

    def r(self, t: int) -> int:  # ρ(t), t = 1 … N
        return 3 * self.n_h + t - 1

    def u(self, t: int) -> slice:  # U(t), t = 0 … N−1
        start = 4 * self.n_h + 2 * t
        return slice(start, start + 2)

    @property
    def u_all(self) -> slice:
        return slice(4 * self.n_h, 6 * self.n_h)

    @property
    def extra(self) -> int:
        return 6 * self.n_h

    @property
    def size(self) -> int:
        return 6 * self.n_h + self.n_extra


class Triplets:
    """Sparse matrix entries collected row by row."""

    def __init__(self) -> None:
        self.rows: list[int] = []
        self.cols: list[int] = []
        self.vals: list[float] = []
        self.n_rows = 0

    def add(self, row: int, col: int, val: float) -> None:
        self.rows.append(row)
        self.cols.append(col)
        self.vals.append(val)

    def new_rows(self, count: int) -> int:
        first = self.n_rows
        self.n_rows += count
        return first

    def matrix(self, n_cols: int) -> sp.csc_matrix:
        return sp.csc_matrix((self.vals, (self.rows, self.cols)), shape=(self.n_rows, n_cols))


def add_dynamics(m: Triplets, lay: Layout, model: LinearModel) -> int:
    """X(t+1) − A X(t) − B U(t) = rhs and ρ(t+1) − ρ(t) − C U(t) = rhs, t = 0 … N−1.

    Returns the first row: rows first … first+3N−1 are the state equations (sample t at
    first+3t), rows first+3N … first+4N−1 the path-parameter equations.
    """
    first = m.new_rows(4 * lay.n_h)
    for t in range(lay.n_h):
        for a in range(3):
            row = first + 3 * t + a
            m.add(row, lay.x(t + 1).start + a, 1.0)
            if t > 0:
                for b in range(3):
                    if model.A[a, b] != 0.0:
                        m.add(row, lay.x(t).start + b, -model.A[a, b])
            for b in range(2):
                if model.B[a, b] != 0.0:
                    m.add(row, lay.u(t).start + b, -model.B[a, b])
        row = first + 3 * lay.n_h + t
        m.add(row, lay.r(t + 1), 1.0)
        if t > 0:
            m.add(row, lay.r(t), -1.0)
        for b in range(2):
            if model.C[b] != 0.0:
                m.add(row, lay.u(t).start + b, -float(model.C[b]))
    return first


def dynamics_rhs(
    lay: Layout, model: LinearModel, x0: FloatArray, rho0: float, offsets: FloatArray
) -> FloatArray:
    """Right-hand side of the dynamics rows: A x0 at t = 0, plus the learned offsets."""
    rhs = np.empty(4 * lay.n_h)
    rhs[: 3 * lay.n_h] = offsets.ravel()
    rhs[:3] += model.A @ x0
    rhs[3 * lay.n_h :] = model.rho_rate
    rhs[3 * lay.n_h] += rho0
    return rhs


def entry_indices(matrix: sp.csc_matrix, rows: list[int], cols: list[int]) -> NDArray[np.int64]:
    """Positions of entries (row, col) in matrix.data, for OSQP's Ax_idx updates."""
    out = np.empty(len(rows), dtype=np.int64)
    for n, (r, c) in enumerate(zip(rows, cols, strict=True)):
        start, stop = matrix.indptr[c], matrix.indptr[c + 1]
        hits = np.flatnonzero(matrix.indices[start:stop] == r)
        if hits.size != 1:
            raise ValueError(f"entry ({r}, {c}) is not in the sparsity pattern")
        out[n] = start + hits[0]
    return out


class OsqpProblem:
    """One OSQP instance: set up once, then updated and warm-started every sample."""

    def __init__(
        self,
        P: sp.csc_matrix,
        q: FloatArray,
        A: sp.csc_matrix,
        lower: FloatArray,
        upper: FloatArray,
    ) -> None:
        self.solver = osqp.OSQP()
        self.solver.setup(sp.triu(P, format="csc"), q, A, lower, upper, **OSQP_SETTINGS)
        self.lower = lower.copy()
        self.upper = upper.copy()
        self.q = q.copy()

    def solve(self, **updates: object) -> tuple[FloatArray, str, float]:
        """Apply the updates (q, l, u, Ax, Ax_idx) and solve; returns (z, status, cost)."""
        if updates:
            self.solver.update(**updates)
        result = self.solver.solve()
        status = str(result.info.status)
        if status.startswith(SOLVED):  # "solved inaccurate" is still a usable point
            return result.x, status, float(result.info.obj_val)
        return np.full(len(self.q), np.nan), status, float("nan")
