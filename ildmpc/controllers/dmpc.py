"""DMPC with the paper's traditional cost (section III-A), the baseline and the feasible
initial iterations of ILDMPC:

    min Σ_{t=1}^{N} ‖X(t)‖²_S + Σ_{t=0}^{N−1} ‖U(t)‖²_Q + Σ_t Σ_j w_ij (ρ(t) − ρ_j(t) − ρ_ij^r)²

on the nominal model, inputs bounded, no terminal constraint.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ildmpc.controllers.base import FloatArray, RawSolution, RobotController
from ildmpc.controllers.sparse import (
    Layout,
    OsqpProblem,
    Triplets,
    add_dynamics,
    dynamics_rhs,
)
from ildmpc.model import LinearModel
from ildmpc.scenario import Scenario


class DMPCController(RobotController):
    name = "dmpc"

    def __init__(
        self, scenario: Scenario, robot: int, model: LinearModel, *, input_weight: float
    ) -> None:
        super().__init__(scenario, robot, model)
        settings = scenario.controller
        self.state_weight = settings.state_weight
        self.input_weight = input_weight
        self.coupling_weight = settings.coupling_weight

    def _build(self, n_h: int) -> tuple[Layout, OsqpProblem]:
        lay = Layout(n_h)
        diag = np.zeros(lay.size)
        diag[: 3 * n_h] = 2.0 * self.state_weight
        diag[3 * n_h : 4 * n_h] = 2.0 * self.coupling_weight * len(self.neighbours)
        diag[lay.u_all] = 2.0 * self.input_weight
        m = Triplets()
        add_dynamics(m, lay, self.model)
        box = m.new_rows(2 * n_h)
        for n in range(2 * n_h):
            m.add(box + n, lay.u_all.start + n, 1.0)
        lower = np.concatenate([np.zeros(4 * n_h), np.full(2 * n_h, -self.u_max)])
        upper = np.concatenate([np.zeros(4 * n_h), np.full(2 * n_h, self.u_max)])
        problem = OsqpProblem(
            sp.diags(diag, format="csc"), np.zeros(lay.size), m.matrix(lay.size), lower, upper
        )
        return lay, problem

    def _solve(
        self,
        problem: tuple[Layout, OsqpProblem],
        k: int,
        n_h: int,
        x: FloatArray,
        rho: float,
        targets: FloatArray,
    ) -> RawSolution:
        lay, qp = problem
        rhs = dynamics_rhs(lay, self.model, x, rho, np.zeros((n_h, 3)))
        qp.lower[: 4 * n_h] = rhs
        qp.upper[: 4 * n_h] = rhs
        qp.q[3 * n_h : 4 * n_h] = -2.0 * self.coupling_weight * targets[1:]
        z, status, cost = qp.solve(q=qp.q, l=qp.lower, u=qp.upper)
        return RawSolution(z[lay.u_all].reshape(n_h, 2), status, cost=cost)
