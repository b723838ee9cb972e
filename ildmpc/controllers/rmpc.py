"""Open-loop min-max robust MPC over the four vertices of the uncertainty set, the paper's
comparison (section I, type (1)), as a second-order cone program solved by Clarabel:

    min_{U, γ}  γ + Σ_t ‖U(t)‖²_Q + Σ_t Σ_j w_ij (ρ(t) − ρ_j(t) − ρ_ij^r)²
    s.t.        Σ_{t=1}^{N} ‖X_v(t)‖²_S ≤ γ   for each vertex v = (±b, ±b)
                |U| ≤ u_max

X_v = F_v x0 + G_v U is the vertex's condensed prediction; ρ does not depend on the vertex.
Every matrix is built once per horizon length; a sample updates only q and b.
"""

from __future__ import annotations

import clarabel
import numpy as np
import scipy.sparse as sp

from ildmpc.controllers.base import SOLVED, FloatArray, RawSolution
from ildmpc.controllers.dmpc import TraditionalCostController
from ildmpc.model import LinearModel, Prediction, vertex_models
from ildmpc.scenario import Scenario


class _Problem:
    def __init__(
        self,
        solver: clarabel.DefaultSolver,
        f: list[FloatArray],
        lc: FloatArray,
        g: list[FloatArray],
        q: FloatArray,
        b: FloatArray,
    ) -> None:
        self.solver, self.f, self.g, self.lc, self.q, self.b = solver, f, g, lc, q, b


class RMPCController(TraditionalCostController):
    name = "rmpc"

    def __init__(
        self, scenario: Scenario, robot: int, model: LinearModel, *, input_weight: float
    ) -> None:
        super().__init__(scenario, robot, model, input_weight=input_weight)
        bound = scenario.controller.uncertainty_bound
        self.vertices = vertex_models(self.spec, scenario.dt, bound)
        self.last_gamma = float("nan")
        self._last: tuple[_Problem, FloatArray, FloatArray] | None = None

    def _build(self, n_h: int) -> _Problem:
        n_u = 2 * n_h
        n_z = n_u + 1  # [U, γ]
        lc = np.zeros((n_h, n_u))  # ρ(t) − ρ(0) − t·rate = (lc U)_t
        for t in range(n_h):
            for s in range(t + 1):
                lc[t, 2 * s : 2 * s + 2] = self.model.C
        w, n_j = self.coupling_weight, self.n_coupling
        p = np.zeros((n_z, n_z))
        p[:n_u, :n_u] = 2.0 * (self.input_weight * np.eye(n_u) + w * n_j * lc.T @ lc)
        fs, gs, blocks, b_parts = [], [], [], []
        blocks.append(np.hstack([np.eye(n_u), np.zeros((n_u, 1))]))
        blocks.append(np.hstack([-np.eye(n_u), np.zeros((n_u, 1))]))
        b_parts.append(np.full(2 * n_u, self.u_max))
        root = 2.0 * np.sqrt(self.state_weight)
        cone_rows = 3 * n_h + 2
        for vertex in self.vertices:
            pred = Prediction.build(vertex, n_h)
            f, g = pred.F, pred.G
            fs.append(root * f)
            gs.append(root * g)
            block = np.zeros((cone_rows, n_z))
            block[0, -1] = -1.0
            block[1:-1, :n_u] = -root * g
            block[-1, -1] = -1.0
            blocks.append(block)
            b_parts.append(np.concatenate([[1.0], np.zeros(3 * n_h), [-1.0]]))
        a = sp.csc_matrix(np.vstack(blocks))
        b = np.concatenate(b_parts)
        q = np.zeros(n_z)
        q[-1] = 1.0
        cones = [clarabel.NonnegativeConeT(2 * n_u)] + [
            clarabel.SecondOrderConeT(cone_rows) for _ in self.vertices
        ]
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        settings.presolve_enable = False  # data updates need the full problem kept
        settings.input_sparse_dropzeros = False
        # Structural zeros stay in the pattern so that every sample is an update.
        a_full = sp.csc_matrix(a)
        solver = clarabel.DefaultSolver(
            sp.triu(sp.csc_matrix(p), format="csc"), q, a_full, b, cones, settings
        )
        return _Problem(solver, fs, lc, gs, q, b)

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
        steps = np.arange(1, n_h + 1)
        n_j = self.n_coupling
        offset = n_j * (rho + steps * self.model.rho_rate) - targets[1:]
        problem.q[:n_u] = 2.0 * self.coupling_weight * problem.lc.T @ offset
        cone_rows = 3 * n_h + 2
        for v, f in enumerate(problem.f):
            start = 2 * n_u + v * cone_rows + 1
            problem.b[start : start + 3 * n_h] = f @ x
        problem.solver.update(q=problem.q, b=problem.b)
        solution = problem.solver.solve()
        status = str(solution.status)
        if status not in ("Solved", "AlmostSolved"):
            return RawSolution(np.zeros((n_h, 2)), f"clarabel {status}")
        z = np.asarray(solution.x)
        u = z[:n_u]
        self.last_gamma = float(z[-1])
        self._last = (problem, x.copy(), u.copy())
        word = SOLVED if status == "Solved" else f"{SOLVED} inaccurate"
        return RawSolution(u.reshape(n_h, 2), word, cost=float(solution.obj_val))

    @property
    def last_vertex_costs(self) -> FloatArray:
        """Σ_t S ‖X_v(t)‖² of the last plan under each vertex model (the epigraph's left
        sides), computed on demand so that checking it costs the timed solve nothing."""
        if self._last is None:
            return np.full(len(self.vertices), np.nan)
        problem, x, u = self._last
        return np.array(
            [
                float(np.sum((f @ x + g @ u) ** 2)) / 4.0
                for f, g in zip(problem.f, problem.g, strict=True)
            ]
        )
