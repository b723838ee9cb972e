"""Open-loop min-max robust MPC over the four vertices of the uncertainty set, the paper's
comparison (section I, type (1)), as a second-order cone program solved by Clarabel:

    min_{U, γ}  γ + Σ_t ‖U(t)‖²_Q + Σ_t Σ_j w_ij (ρ(t) − ρ_j(t) − ρ_ij^r)²
    s.t.        Σ_{t=1}^{N} ‖X_v(t)‖²_S ≤ γ   for each vertex v = (±b, ±b)
                |U| ≤ u_max

in epigraph form: each vertex's bound is the cone ‖(2√S X_v, γ − 1)‖ ≤ γ + 1. The baseline
gets the same care as ILDMPC: every matrix is built once per horizon length and a sample
updates only q and b. Two forms, whichever is faster for the horizon (measured in
benchmarks/): for short horizons the condensed one, X_v = F_v x0 + G_v U, with dense cone
blocks that grow as N²; for long ones the sparse one, with each vertex's states as
variables and its model as equality rows.
"""

from __future__ import annotations

from dataclasses import dataclass

import clarabel
import numpy as np
import scipy.sparse as sp

from ildmpc.controllers.base import SOLVED, FloatArray, RawSolution
from ildmpc.controllers.dmpc import TraditionalCostController
from ildmpc.model import LinearModel, Prediction, vertex_models
from ildmpc.scenario import Scenario

SPARSE_FROM = 15  # the forms are about as fast at N = 10; sparse is 1.5× faster at 15, 3× at 40


@dataclass
class _Problem:
    solver: clarabel.DefaultSolver
    q: FloatArray
    b: FloatArray
    sparse: bool
    rho_rows: slice  # sparse: the path-parameter equality rows (condensed: unused)
    x_rows: list[slice]  # where each vertex's X(k)-dependent entries of b sit
    x_maps: list[FloatArray]  # … and the matrices that take X(k) there
    lc: FloatArray  # condensed: ρ(t) − ρ(0) − t·rate = (lc U)_t


def _settings() -> clarabel.DefaultSettings:
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.presolve_enable = False  # data updates need the full problem kept
    settings.input_sparse_dropzeros = False  # structural zeros stay, so a sample is an update
    return settings


class RMPCController(TraditionalCostController):
    name = "rmpc"

    def __init__(
        self, scenario: Scenario, robot: int, model: LinearModel, *, input_weight: float
    ) -> None:
        super().__init__(scenario, robot, model, input_weight=input_weight)
        bound = scenario.controller.uncertainty_bound
        self.vertices = vertex_models(self.spec, scenario.dt, bound)
        self.last_gamma = float("nan")
        self._last: tuple[FloatArray, FloatArray] | None = None

    def _build(self, n_h: int) -> _Problem:
        return self._build_sparse(n_h) if n_h >= SPARSE_FROM else self._build_condensed(n_h)

    def _build_condensed(self, n_h: int) -> _Problem:
        n_u = 2 * n_h
        n_z = n_u + 1  # [U, γ]
        lc = Prediction.build(self.model, n_h).L
        w, n_j = self.coupling_weight, self.n_coupling
        p = np.zeros((n_z, n_z))
        p[:n_u, :n_u] = 2.0 * (self.input_weight * np.eye(n_u) + w * n_j * lc.T @ lc)
        blocks = [
            np.hstack([np.eye(n_u), np.zeros((n_u, 1))]),
            np.hstack([-np.eye(n_u), np.zeros((n_u, 1))]),
        ]
        b_parts = [np.full(2 * n_u, self.u_max)]
        root = 2.0 * np.sqrt(self.state_weight)
        cone_rows = 3 * n_h + 2
        x_rows, x_maps = [], []
        for v, vertex in enumerate(self.vertices):
            pred = Prediction.build(vertex, n_h)
            block = np.zeros((cone_rows, n_z))
            block[0, -1] = -1.0
            block[1:-1, :n_u] = -root * pred.G
            block[-1, -1] = -1.0
            blocks.append(block)
            b_parts.append(np.concatenate([[1.0], np.zeros(3 * n_h), [-1.0]]))
            start = 2 * n_u + v * cone_rows + 1
            x_rows.append(slice(start, start + 3 * n_h))
            x_maps.append(root * pred.F)
        q = np.zeros(n_z)
        q[-1] = 1.0
        cones = [clarabel.NonnegativeConeT(2 * n_u)] + [
            clarabel.SecondOrderConeT(cone_rows) for _ in self.vertices
        ]
        solver = clarabel.DefaultSolver(
            sp.triu(sp.csc_matrix(p), format="csc"),
            q,
            sp.csc_matrix(np.vstack(blocks)),
            np.concatenate(b_parts),
            cones,
            _settings(),
        )
        return _Problem(solver, q, np.concatenate(b_parts), False, slice(0), x_rows, x_maps, lc)

    def _build_sparse(self, n_h: int) -> _Problem:
        n_u, n_x = 2 * n_h, 3 * n_h
        n_v = len(self.vertices)
        u0, r0, g0, x0 = 0, n_u, n_u + n_h, n_u + n_h + 1  # column offsets: U, ρ, γ, X_v
        n_z = x0 + n_v * n_x
        p = sp.diags(
            np.concatenate(
                [
                    np.full(n_u, 2.0 * self.input_weight),
                    np.full(n_h, 2.0 * self.coupling_weight * self.n_coupling),
                    np.zeros(1 + n_v * n_x),
                ]
            ),
            format="csc",
        )
        rows: list[sp.spmatrix] = []
        eye = sp.identity(n_h, format="csc")
        shift = sp.eye(n_h, k=-1, format="csc")  # picks sample t−1 for row t
        c_block = sp.kron(eye, sp.csc_matrix(self.model.C[None, :]))  # (N, 2N)
        x_rows, x_maps = [], []
        # Equalities: each vertex's model, X(t+1) − A X(t) − B U(t) = (A x0 at t = 0).
        for v, vertex in enumerate(self.vertices):
            row = sp.lil_matrix((n_x, n_z))
            dyn = sp.kron(eye, sp.identity(3)) - sp.kron(shift, sp.csc_matrix(vertex.A))
            row[:, x0 + v * n_x : x0 + (v + 1) * n_x] = dyn
            row[:, u0 : u0 + n_u] = -sp.kron(eye, sp.csc_matrix(vertex.B))
            rows.append(row.tocsc())
            x_rows.append(slice(v * n_x, v * n_x + 3))
            x_maps.append(vertex.A)
        # ρ(t+1) − ρ(t) − C U(t) = rate (+ ρ(k) at t = 0), the same for every vertex.
        row = sp.lil_matrix((n_h, n_z))
        row[:, r0 : r0 + n_h] = eye - shift
        row[:, u0 : u0 + n_u] = -c_block
        rows.append(row.tocsc())
        n_eq = n_v * n_x + n_h
        # Input bounds.
        row = sp.lil_matrix((2 * n_u, n_z))
        row[:n_u, :n_u] = sp.identity(n_u)
        row[n_u:, :n_u] = -sp.identity(n_u)
        rows.append(row.tocsc())
        # One cone per vertex: (γ + 1, 2√S X_v, γ − 1).
        root = 2.0 * np.sqrt(self.state_weight)
        cone_rows = n_x + 2
        for v in range(n_v):
            row = sp.lil_matrix((cone_rows, n_z))
            row[0, g0] = -1.0
            row[1:-1, x0 + v * n_x : x0 + (v + 1) * n_x] = -root * sp.identity(n_x)
            row[-1, g0] = -1.0
            rows.append(row.tocsc())
        a = sp.vstack(rows, format="csc")
        b = np.concatenate(
            [
                np.zeros(n_eq),
                np.full(2 * n_u, self.u_max),
                np.tile(np.concatenate([[1.0], np.zeros(n_x), [-1.0]]), n_v),
            ]
        )
        q = np.zeros(n_z)
        q[g0] = 1.0
        cones = [
            clarabel.ZeroConeT(n_eq),
            clarabel.NonnegativeConeT(2 * n_u),
            *(clarabel.SecondOrderConeT(cone_rows) for _ in range(n_v)),
        ]
        solver = clarabel.DefaultSolver(sp.triu(p, format="csc"), q, a, b, cones, _settings())
        rho_rows = slice(n_v * n_x, n_v * n_x + n_h)
        return _Problem(solver, q, b, True, rho_rows, x_rows, x_maps, np.zeros((0, 0)))

    def _solve(
        self,
        problem: _Problem,
        k: int,
        n_h: int,
        x: FloatArray,
        rho: float,
        targets: FloatArray,
    ) -> RawSolution:
        n_u = 2 * n_h
        if problem.sparse:
            problem.q[n_u : n_u + n_h] = -2.0 * self.coupling_weight * targets[1:]
            problem.b[problem.rho_rows] = self.model.rho_rate
            problem.b[problem.rho_rows.start] += rho
        else:
            steps = np.arange(1, n_h + 1)
            offset = self.n_coupling * (rho + steps * self.model.rho_rate) - targets[1:]
            problem.q[:n_u] = 2.0 * self.coupling_weight * problem.lc.T @ offset
        for rows, x_map in zip(problem.x_rows, problem.x_maps, strict=True):
            problem.b[rows] = x_map @ x
        problem.solver.update(q=problem.q, b=problem.b)
        solution = problem.solver.solve()
        status = str(solution.status)
        if status not in ("Solved", "AlmostSolved"):
            return RawSolution(np.zeros((n_h, 2)), f"clarabel {status}")
        z = np.asarray(solution.x)
        u = z[:n_u]
        self.last_gamma = float(z[n_u + n_h] if problem.sparse else z[-1])
        self._last = (x.copy(), u.copy())
        word = SOLVED if status == "Solved" else f"{SOLVED} inaccurate"
        return RawSolution(u.reshape(n_h, 2), word, cost=float(solution.obj_val))

    @property
    def last_vertex_costs(self) -> FloatArray:
        """Σ_t S ‖X_v(t)‖² of the last plan under each vertex model (the epigraph's left
        sides), computed on demand so that checking it costs the timed solve nothing."""
        if self._last is None:
            return np.full(len(self.vertices), np.nan)
        x, u = self._last
        n_h = len(u) // 2
        costs = []
        for vertex in self.vertices:
            pred = Prediction.build(vertex, n_h)
            costs.append(self.state_weight * float(np.sum((pred.F @ x + pred.G @ u) ** 2)))
        return np.array(costs)
