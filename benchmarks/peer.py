"""The peers: our controllers' problems as a researcher would first write them, in cvxpy.

ILDMPC (`CvxpyILDMPC`): the problem of `ildmpc/controllers/ildmpc.py` (its docstring) in
the plain sparse form with every variable kept — X, ρ, U, μ, s — and the sample's data as
cvxpy Parameters, so that cvxpy compiles the problem once (DPP) and a sample only refills
the parameters:

    min  Σ_{t=1}^{N−1} ‖X(t)‖² + Σ_j (ρ(t) − ρ_j(t) − ρ_ij^r)²
         + Σ_l μ_l Q^l(k+N) + W ‖s‖² + ε ‖U‖² + ε ‖μ‖²
    s.t. X(0) = X(k), ρ(0) = ρ(k)
         X(t+1) = Â X(t) + B̂ U(t) + e(k+t),  ρ(t+1) = ρ(t) + C U(t) + rate
         |U| ≤ u_max,  μ ≥ 0,  Σ μ = 1
         [X(N); ρ(N)] − Σ_l μ_l [X^l(k+N); ρ^l(k+N)] = s

(ε‖μ‖² is not in that docstring but is in the controller's P; it is kept here so that the
two are the same problem.) Â, B̂, e, the safe set and its cost-to-go come from the same
`RobotLearner.learn()` that `make_controller` calls. Solved with OSQP through cvxpy (our
controller's tolerances, warm-started) and with Clarabel through cvxpy (its defaults).

RMPC (`CvxpyRMPC`), a check on the baseline: the min-max problem of
`ildmpc/controllers/rmpc.py` in the sparse form, one state trajectory per vertex,

    min  γ + q Σ_t ‖U(t)‖² + w Σ_{t=1}^{N} Σ_j (ρ(t) − ρ_j(t) − ρ_ij^r)²
    s.t. s Σ_{t=1}^{N} ‖X_v(t)‖² ≤ γ,  X_v(t+1) = A_v X_v(t) + B_v U(t),  X_v(0) = X(k)
         ρ as above, |U| ≤ u_max

with the vertex models computed here from algorithm.md §2 (A0_v = (1+λ1)A0,
B0_v = (1+λ2)B0, zero-order hold, λ ∈ {±bound}²), solved with Clarabel through cvxpy.

cvxpy is a benchmark-only extra: import this module only when it is installed.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import cvxpy as cp
import numpy as np
from numpy.typing import NDArray
from scipy.linalg import expm

from ildmpc.learning import RobotLearner
from ildmpc.scenario import RobotSpec, Scenario

FloatArray = NDArray[np.float64]

_OSQP = {"eps_abs": 1e-6, "eps_rel": 1e-6, "max_iter": 10000, "polishing": True}
# name: (problem, solver, options)
PEERS: dict[str, tuple[str, str, dict[str, Any]]] = {
    "cvxpy-osqp": ("ildmpc", cp.OSQP, {**_OSQP, "warm_start": True}),
    "cvxpy-clarabel": ("ildmpc", cp.CLARABEL, {}),
    "cvxpy-rmpc-clarabel": ("rmpc", cp.CLARABEL, {}),
}
_USABLE = (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)


@dataclass(frozen=True)
class PeerResult:
    u: FloatArray  # (2,) the first input (NaN when the solve failed)
    status: str
    solve_ms: float  # the solver's own time, as cvxpy reports it
    success: bool


@dataclass
class _Compiled:
    problem: cp.Problem
    u: cp.Variable
    params: dict[str, cp.Parameter]


class _CvxpyController(ABC):
    """What both peers share: one compiled problem per horizon length, timing, status."""

    def __init__(self, scenario: Scenario, robot: int, name: str) -> None:
        self.scenario, self.robot, self.name = scenario, robot, name
        _, self.solver, self.options = PEERS[name]
        self.neighbours = scenario.neighbours(robot)
        self.refs = np.array([scenario.rho_ref[robot, j] for j in self.neighbours])
        self._compiled: dict[int, _Compiled] = {}
        self.compile_ms: dict[int, float] = {}

    def horizon(self, k: int) -> int:
        return min(self.scenario.horizon, self.scenario.samples - k)

    def prepare(self, n_h: int) -> _Compiled:
        """Build and compile the problem of horizon n_h once; its time goes to compile_ms."""
        c = self._compiled.get(n_h)
        if c is None:
            if n_h < 2:
                raise ValueError("the peers need a horizon of at least 2 samples")
            start = time.perf_counter()
            c = self._build(n_h)
            if not c.problem.is_dpp():
                raise RuntimeError(f"{self.name}: not DPP, it would recompile every sample")
            zeros = {j: np.zeros(n_h + 1) for j in self.neighbours}
            self._fill(c, 0, n_h, np.zeros(3), 0.0, zeros)
            c.problem.get_problem_data(self.solver)  # canonicalise now, not in the first solve
            self.compile_ms[n_h] = (time.perf_counter() - start) * 1e3
            self._compiled[n_h] = c
        return c

    def solve(
        self, k: int, x: FloatArray, rho: float, neighbour_rho: Mapping[int, FloatArray]
    ) -> PeerResult:
        n_h = self.horizon(k)
        c = self.prepare(n_h)
        self._fill(c, k, n_h, x, rho, neighbour_rho)
        try:
            c.problem.solve(solver=self.solver, **self.options)
            status = str(c.problem.status)
        except cp.error.SolverError as exc:
            status = f"error: {exc}"
        stats = c.problem.solver_stats
        solve_ms = float("nan")
        if stats is not None and stats.solve_time is not None:
            solve_ms = float(stats.solve_time) * 1e3
        ok = status in _USABLE and c.u.value is not None
        u = np.asarray(c.u.value[0], dtype=float) if ok else np.full(2, np.nan)
        return PeerResult(u=u, status=status, solve_ms=solve_ms, success=ok)

    def _neighbour_matrix(self, n_h: int, neighbour_rho: Mapping[int, FloatArray]) -> FloatArray:
        return np.stack([np.asarray(neighbour_rho[j])[: n_h + 1] for j in self.neighbours])

    def _coupling(self, rho: cp.Variable, nbr: cp.Parameter, first: int, stop: int) -> Any:
        """Σ_j Σ_{t=first}^{stop−1} (ρ(t) − ρ_j(t) − ρ_ij^r)²."""
        return sum(
            cp.sum_squares(rho[first:stop] - nbr[j, first:stop] - self.refs[j])
            for j in range(len(self.neighbours))
        )

    @abstractmethod
    def _build(self, n_h: int) -> _Compiled: ...

    @abstractmethod
    def _fill(
        self,
        c: _Compiled,
        k: int,
        n_h: int,
        x: FloatArray,
        rho: float,
        neighbour_rho: Mapping[int, FloatArray],
    ) -> None: ...


class CvxpyILDMPC(_CvxpyController):
    """Robot `robot`'s ILDMPC problem, from the learner's model, offsets and safe set."""

    def __init__(self, scenario: Scenario, robot: int, learner: RobotLearner, name: str) -> None:
        super().__init__(scenario, robot, name)
        model, safe_set, offsets = learner.learn()
        self.a, self.b = np.asarray(model.A), np.asarray(model.B)
        self.c, self.rate = np.asarray(model.C, dtype=float), float(model.rho_rate)
        self.offsets = np.asarray(offsets, dtype=float)
        # Terminal points [X; ρ] of the safe set, (L, T+1, 4), and their cost-to-go (L, T+1).
        self.points = np.stack([np.column_stack([s.x, s.rho]) for s in safe_set])
        self.costs = np.stack([s.cost_to_go for s in safe_set])

    def _build(self, n_h: int) -> _Compiled:
        settings = self.scenario.controller
        n_l, n_j = len(self.points), len(self.neighbours)
        par = {
            "x0": cp.Parameter(3),
            "rho0": cp.Parameter(),
            "e": cp.Parameter((n_h, 3)),
            "nbr": cp.Parameter((n_j, n_h + 1)),
            "points": cp.Parameter((n_l, 4)),
            "costs": cp.Parameter(n_l),
        }
        x = cp.Variable((n_h + 1, 3), name="X")
        rho = cp.Variable(n_h + 1, name="rho")
        u = cp.Variable((n_h, 2), name="U")
        mu = cp.Variable(n_l, name="mu", nonneg=True)
        s = cp.Variable(4, name="s")
        constraints = [
            x[0] == par["x0"],
            rho[0] == par["rho0"],
            x[1:] == x[:-1] @ self.a.T + u @ self.b.T + par["e"],
            rho[1:] == rho[:-1] + u @ self.c + self.rate,
            cp.abs(u) <= self.scenario.u_max,
            cp.sum(mu) == 1,
            cp.hstack([x[n_h], rho[n_h]]) - par["points"].T @ mu == s,
        ]
        cost = (
            cp.sum_squares(x[1:n_h])
            + self._coupling(rho, par["nbr"], 1, n_h)
            + par["costs"] @ mu
            + settings.terminal_penalty * cp.sum_squares(s)
            + settings.input_regularisation * (cp.sum_squares(u) + cp.sum_squares(mu))
        )
        return _Compiled(cp.Problem(cp.Minimize(cost), constraints), u, par)

    def _fill(
        self,
        c: _Compiled,
        k: int,
        n_h: int,
        x: FloatArray,
        rho: float,
        neighbour_rho: Mapping[int, FloatArray],
    ) -> None:
        end = k + n_h
        c.params["x0"].value = np.asarray(x, dtype=float)
        c.params["rho0"].value = float(rho)
        c.params["e"].value = self.offsets[k:end]
        c.params["nbr"].value = self._neighbour_matrix(n_h, neighbour_rho)
        c.params["points"].value = self.points[:, end, :]
        c.params["costs"].value = self.costs[:, end]


def vertex_matrices(
    robot: RobotSpec, dt: float, bound: float
) -> list[tuple[FloatArray, FloatArray]]:
    """(A_v, B_v) of the four vertices λ ∈ {−bound, bound}², from algorithm.md §2."""
    a0 = np.array([[0.0, robot.w_ref, 0.0], [-robot.w_ref, 0.0, robot.v_ref], [0.0, 0.0, 0.0]])
    b0 = np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 1.0]])
    out = []
    for l1 in (-bound, bound):
        for l2 in (-bound, bound):
            block = np.zeros((5, 5))
            block[:3, :3], block[:3, 3:] = (1.0 + l1) * a0, (1.0 + l2) * b0
            phi = expm(block * dt)
            out.append((phi[:3, :3], phi[:3, 3:]))
    return out


class CvxpyRMPC(_CvxpyController):
    """Robot `robot`'s RMPC min-max problem, nominal ρ dynamics, four vertex trajectories."""

    def __init__(self, scenario: Scenario, robot: int, name: str = "cvxpy-rmpc-clarabel") -> None:
        super().__init__(scenario, robot, name)
        spec = scenario.robots[robot]
        settings = scenario.controller
        self.vertices = vertex_matrices(spec, scenario.dt, settings.uncertainty_bound)
        self.c, self.rate = np.asarray(spec.C, dtype=float), float(spec.rho_rate)
        self.input_weight = float(settings.input_weights[0])

    def _build(self, n_h: int) -> _Compiled:
        settings = self.scenario.controller
        par = {
            "x0": cp.Parameter(3),
            "rho0": cp.Parameter(),
            "nbr": cp.Parameter((len(self.neighbours), n_h + 1)),
        }
        u = cp.Variable((n_h, 2), name="U")
        gamma = cp.Variable(name="gamma")
        rho = cp.Variable(n_h + 1, name="rho")
        constraints = [
            rho[0] == par["rho0"],
            rho[1:] == rho[:-1] + u @ self.c + self.rate,
            cp.abs(u) <= self.scenario.u_max,
        ]
        for v, (a, b) in enumerate(self.vertices):
            x = cp.Variable((n_h + 1, 3), name=f"X{v}")
            constraints += [
                x[0] == par["x0"],
                x[1:] == x[:-1] @ a.T + u @ b.T,
                settings.state_weight * cp.sum_squares(x[1:]) <= gamma,
            ]
        cost = (
            gamma
            + self.input_weight * cp.sum_squares(u)
            + settings.coupling_weight * self._coupling(rho, par["nbr"], 1, n_h + 1)
        )
        return _Compiled(cp.Problem(cp.Minimize(cost), constraints), u, par)

    def _fill(
        self,
        c: _Compiled,
        k: int,
        n_h: int,
        x: FloatArray,
        rho: float,
        neighbour_rho: Mapping[int, FloatArray],
    ) -> None:
        c.params["x0"].value = np.asarray(x, dtype=float)
        c.params["rho0"].value = float(rho)
        c.params["nbr"].value = self._neighbour_matrix(n_h, neighbour_rho)


def make_peer(scenario: Scenario, robot: int, learner: RobotLearner, name: str) -> Any:
    problem = PEERS[name][0]
    if problem == "ildmpc":
        return CvxpyILDMPC(scenario, robot, learner, name)
    return CvxpyRMPC(scenario, robot, name)
