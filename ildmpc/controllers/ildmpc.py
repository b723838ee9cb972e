"""ILDMPC, the paper's eq. (10), with the closed-loop constraint made a convex safe set.

At iteration q, sample k, horizon N:

    min  Σ_{t=k+1}^{k+N−1} Ψ_i(X(t|k), ρ(t|k)) + Σ_l μ_l Q_i^l(k+N) + W ‖s‖₁ + ε ‖U‖²
    s.t. X(t+1|k) = Â X(t|k) + B̂ U(t|k) + e(t)          (identified model + learned error)
         ρ(t+1|k) = ρ(t|k) + C U(t|k) + D [v^r, ω^r]ᵀ    (eq. (9))
         X(k|k) = X(k), ρ(k|k) = ρ(k), |U| ≤ u_max
         [X(k+N|k); ρ(k+N|k)] = Σ_l μ_l [X^l(k+N); ρ^l(k+N)] + s,   μ ≥ 0, Σ_l μ_l = 1

where l runs over the safe set (stored iterations of lowest Φ_i) and Q_i^l is their
cost-to-go. With one stored iteration this is the paper's constraint
X(k+N|k) = X^{q−1}(k+N), ρ(k+N|k) = ρ^{q−1}(k+N), held softly by an exact (L1) penalty so
that every solve has a solution; with an exact model the slack is zero and, as in
Learning MPC, the closed-loop cost cannot exceed the safe set's (Theorem 2).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import scipy.sparse as sp

from ildmpc.controllers.base import FloatArray, RawSolution, RobotController
from ildmpc.controllers.sparse import (
    Layout,
    OsqpProblem,
    Triplets,
    add_dynamics,
    dynamics_rhs,
    entry_indices,
)
from ildmpc.memory import StoredIteration
from ildmpc.model import LinearModel
from ildmpc.scenario import Scenario

SLACKS = 4  # X (3) and ρ (1) at the end of the horizon, each as s⁺ − s⁻


class ILDMPCController(RobotController):
    name = "ildmpc"

    def __init__(
        self,
        scenario: Scenario,
        robot: int,
        model: LinearModel,
        *,
        safe_set: Sequence[StoredIteration],
        offsets: FloatArray,
    ) -> None:
        super().__init__(scenario, robot, model)
        if not safe_set:
            raise ValueError("ILDMPC needs at least one stored iteration")
        settings = scenario.controller
        self.safe_set = list(safe_set)
        self.offsets = offsets  # (T, 3) learned one-step error e(t)
        self.epsilon = settings.input_regularisation
        self.penalty = settings.terminal_penalty
        # Terminal points and cost-to-go of the safe set, (L, T+1, 4) and (L, T+1).
        self.terminal_points = np.stack([np.column_stack([s.x, s.rho]) for s in self.safe_set])
        self.terminal_costs = np.stack([s.cost_to_go for s in self.safe_set])

    def prediction_offset(self, s: int) -> FloatArray:
        return self.offsets[s]

    def _build(self, n_h: int) -> tuple[Layout, OsqpProblem, int, np.ndarray]:
        n_l = len(self.safe_set)
        lay = Layout(n_h, n_extra=n_l + SLACKS)
        mu = lay.extra
        slack = mu + n_l

        diag = np.full(lay.size, 2.0 * self.epsilon)
        diag[: 3 * (n_h - 1)] = 2.0  # ‖X(t)‖², t = 1 … N−1
        diag[3 * n_h : 4 * n_h - 1] = 2.0 * len(self.neighbours)  # coupling, t = 1 … N−1
        diag[slack : slack + SLACKS] = 2.0 * self.penalty
        q = np.zeros(lay.size)

        m = Triplets()
        add_dynamics(m, lay, self.model)
        terminal = m.new_rows(SLACKS)
        end_columns = [*range(lay.x(n_h).start, lay.x(n_h).stop), lay.r(n_h)]
        mu_rows, mu_cols = [], []
        for a, col in enumerate(end_columns):
            m.add(terminal + a, col, 1.0)
            m.add(terminal + a, slack + a, -1.0)
            for l in range(n_l):
                m.add(terminal + a, mu + l, -1.0)  # placeholder, replaced every sample
                mu_rows.append(terminal + a)
                mu_cols.append(mu + l)
        simplex = m.new_rows(1)
        for l in range(n_l):
            m.add(simplex, mu + l, 1.0)
        bounds = m.new_rows(2 * n_h + n_l)
        for n in range(2 * n_h):
            m.add(bounds + n, lay.u_all.start + n, 1.0)
        for n in range(n_l):
            m.add(bounds + 2 * n_h + n, mu + n, 1.0)

        inf = np.inf
        lower = np.concatenate(
            [
                np.zeros(4 * n_h + SLACKS),
                [1.0],
                np.full(2 * n_h, -self.u_max),
                np.zeros(n_l),
            ]
        )
        upper = np.concatenate(
            [
                np.zeros(4 * n_h + SLACKS),
                [1.0],
                np.full(2 * n_h, self.u_max),
                np.full(n_l, inf),
            ]
        )
        matrix = m.matrix(lay.size)
        mu_idx = entry_indices(matrix, mu_rows, mu_cols)
        problem = OsqpProblem(sp.diags(diag, format="csc"), q, matrix, lower, upper)
        return lay, problem, terminal, mu_idx

    def _solve(
        self,
        problem: tuple[Layout, OsqpProblem, int, np.ndarray],
        k: int,
        n_h: int,
        x: FloatArray,
        rho: float,
        targets: FloatArray,
    ) -> RawSolution:
        lay, qp, _terminal, mu_idx = problem
        n_l = len(self.safe_set)
        end = k + n_h
        rhs = dynamics_rhs(lay, self.model, x, rho, self.offsets[k:end])
        qp.lower[: 4 * n_h] = rhs
        qp.upper[: 4 * n_h] = rhs
        qp.q[3 * n_h : 4 * n_h - 1] = -2.0 * targets[1:n_h]  # Σ_j (ρ − ρ_j − ρ_ij^r)²
        qp.q[lay.extra : lay.extra + n_l] = self.terminal_costs[:, end]
        # Rows are X(N) components then ρ(N); within each row one entry per stored l.
        ax = -self.terminal_points[:, end, :].T.ravel()
        z, status, cost = qp.solve(q=qp.q, l=qp.lower, u=qp.upper, Ax=ax, Ax_idx=mu_idx)
        residual = float(np.max(np.abs(z[lay.extra + n_l :])))
        return RawSolution(z[lay.u_all].reshape(n_h, 2), status, residual, cost)
