"""DMPC with the paper's traditional cost (section III-A), the baseline and the feasible
initial iterations of ILDMPC:

    min Σ_{t=1}^{N} ‖X(t)‖²_S + Σ_{t=0}^{N−1} ‖U(t)‖²_Q + Σ_t Σ_j w_ij (ρ(t) − ρ_j(t) − ρ_ij^r)²

on the nominal model, inputs bounded, no terminal constraint.
"""

from __future__ import annotations

import numpy as np

from ildmpc.controllers.base import FloatArray, RawSolution, RobotController
from ildmpc.controllers.condensed import DenseQP
from ildmpc.model import LinearModel, Prediction
from ildmpc.scenario import Scenario


class TraditionalCostController(RobotController):
    """A controller with the traditional cost's weights S = s·I, Q = q·I and w_ij = w."""

    def __init__(
        self, scenario: Scenario, robot: int, model: LinearModel, *, input_weight: float
    ) -> None:
        super().__init__(scenario, robot, model)
        settings = scenario.controller
        self.state_weight = settings.state_weight
        self.input_weight = input_weight
        self.coupling_weight = settings.coupling_weight


class DMPCController(TraditionalCostController):
    name = "dmpc"

    def _build(self, n_h: int) -> tuple[Prediction, DenseQP]:
        pred = Prediction.build(self.model, n_h)
        s, w, n_j = self.state_weight, self.coupling_weight, self.n_coupling
        hessian = 2.0 * (
            s * pred.G.T @ pred.G
            + self.input_weight * np.eye(2 * n_h)
            + w * n_j * pred.L.T @ pred.L
        )
        box = np.full(2 * n_h, self.u_max)
        return pred, DenseQP(hessian, np.eye(2 * n_h), -box, box)

    def _solve(
        self,
        problem: tuple[Prediction, DenseQP],
        k: int,
        n_h: int,
        x: FloatArray,
        rho: float,
        targets: FloatArray,
    ) -> RawSolution:
        pred, qp = problem
        free_x = pred.F @ x
        free_rho = rho + np.arange(1, n_h + 1) * self.model.rho_rate
        n_j = self.n_coupling
        q = 2.0 * self.state_weight * pred.G.T @ free_x + 2.0 * self.coupling_weight * (
            pred.L.T @ (n_j * free_rho - targets[1:])
        )
        z, status = qp.solve(q)
        return RawSolution(z.reshape(n_h, 2), status)
