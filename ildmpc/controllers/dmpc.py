"""DMPC with the paper's traditional cost (section III-A), the baseline and the feasible
initial iterations of ILDMPC:

    min Σ_{t=1}^{N} ‖X(t)‖²_S + Σ_{t=0}^{N−1} ‖U(t)‖²_Q + Σ_t Σ_j w_ij (ρ(t) − ρ_j(t) − ρ_ij^r)²

on the nominal model, inputs bounded, no terminal constraint.
"""

from __future__ import annotations

from dataclasses import dataclass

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

    def _build(self, n_h: int) -> _Horizon:
        pred = Prediction.build(self.model, n_h)
        s, w, n_j = self.state_weight, self.coupling_weight, self.n_coupling
        hessian = 2.0 * (
            s * pred.G.T @ pred.G
            + self.input_weight * np.eye(2 * n_h)
            + w * n_j * pred.L.T @ pred.L
        )
        box = np.full(2 * n_h, self.u_max)
        # q = 2s Gᵀ F X(k) + 2w Lᵀ (n_j (ρ(k) + t·rate) − targets(k+1 … k+N)) is affine in
        # v = [X(k), targets, ρ(k)]: one product and a constant.
        steps = np.arange(1, n_h + 1) * self.model.rho_rate
        affine = np.hstack(
            [
                2.0 * s * pred.G.T @ pred.F,
                -2.0 * w * pred.L.T,
                2.0 * w * n_j * pred.L.T.sum(axis=1)[:, None],
            ]
        )
        return _Horizon(
            DenseQP(hessian, np.eye(2 * n_h), -box, box),
            affine,
            2.0 * w * n_j * pred.L.T @ steps,
            np.zeros(affine.shape[1]),
            np.zeros(2 * n_h),
        )

    def _solve(
        self,
        problem: _Horizon,
        k: int,
        n_h: int,
        x: FloatArray,
        rho: float,
        targets: FloatArray,
    ) -> RawSolution:
        h = problem
        v, q = h.v, h.q
        v[:3] = x
        v[3:-1] = targets[1:]
        v[-1] = rho
        np.dot(h.affine, v, out=q)
        q += h.constant
        z, status = h.qp.solve(q)
        return RawSolution(z.reshape(n_h, 2), status)


@dataclass(frozen=True)
class _Horizon:
    qp: DenseQP
    affine: FloatArray  # q from v = [X(k), targets(k+1 … k+N), ρ(k)] …
    constant: FloatArray  # … plus this
    v: FloatArray  # buffers refilled every sample
    q: FloatArray
