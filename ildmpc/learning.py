"""The learning step between iterations: what a robot makes of its own iteration memory.

Each robot, on its own data only:

1. identifies its uncertainty weights (λ1, λ2) from the difference of stored iterations,
   in which the repetitive disturbance cancels:
   X^q(k+1) − X^p(k+1) = A(λ) ΔX(k) + B(λ) ΔU(k)   (beyond the paper: its future work);
2. learns the repetitive one-step prediction error of its best stored iteration under that
   model, e(t) = X(t+1) − Â X(t) − B̂ U(t), and adds it to the prediction model;
3. keeps the few stored iterations of lowest fleet Φ as its safe set: their states at each
   sample span the terminal set of ILDMPC and their cost-to-go is its terminal cost
   (Learning MPC's convex safe set, which generalises the paper's closed-loop constraint).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from ildmpc.memory import StoredIteration
from ildmpc.model import LinearModel, nominal_model, uncertain_matrices
from ildmpc.scenario import RobotSpec, Scenario

FloatArray = NDArray[np.float64]
log = logging.getLogger(__name__)

# Below this, two iterations are the same as far as identification can tell.
MIN_EXCITATION = 1e-9


@dataclass(frozen=True)
class Identification:
    lam: FloatArray  # (2,) estimated (λ1, λ2)
    updated: bool  # False: the data did not excite the model; the previous estimate stands
    residual: float  # RMS one-step error of the fit on the difference data
    pairs: int


def identify_uncertainty(
    robot: RobotSpec,
    dt: float,
    stored: Sequence[StoredIteration],
    previous: FloatArray,
    bound: float,
) -> Identification:
    """Least-squares fit of (λ1, λ2) on every stored iteration's difference to the first."""
    if len(stored) < 2:
        return Identification(previous, False, float("nan"), 0)
    ref = stored[0]
    dx_now = np.concatenate([s.x[:-1] - ref.x[:-1] for s in stored[1:]])
    du_now = np.concatenate([s.u - ref.u for s in stored[1:]])
    dx_next = np.concatenate([s.x[1:] - ref.x[1:] for s in stored[1:]])
    if np.linalg.norm(du_now) < MIN_EXCITATION:
        return Identification(previous, False, float("nan"), len(stored) - 1)
    # Imported here: scipy.optimize is a quarter of a second of every agent's start-up.
    from scipy.optimize import least_squares

    def residuals(lam: FloatArray) -> FloatArray:
        a, b = uncertain_matrices(robot.v_ref, robot.w_ref, dt, lam)
        return (dx_next - dx_now @ a.T - du_now @ b.T).ravel()

    limit = min(0.99, max(bound, 1e-6) * 1.5)
    start = np.clip(previous, -limit + 1e-9, limit - 1e-9)
    fit = least_squares(
        residuals, start, bounds=(-limit, limit), xtol=1e-14, ftol=1e-14, gtol=1e-14, method="trf"
    )
    singular = np.linalg.svd(fit.jac, compute_uv=False)
    if singular[-1] < 1e-6 * max(singular[0], 1e-300):
        # One direction of λ is not seen in the data (e.g. ω_r = 0 hides λ1): keep it.
        return Identification(previous, False, float(np.sqrt(np.mean(fit.fun**2))), len(stored) - 1)
    return Identification(fit.x, True, float(np.sqrt(np.mean(fit.fun**2))), len(stored) - 1)


def prediction_residuals(model: LinearModel, it: StoredIteration) -> FloatArray:
    """e(t) = X(t+1) − A X(t) − B U(t), t = 0 … T−1: the repetitive part the model misses."""
    return it.x[1:] - it.x[:-1] @ model.A.T - it.u @ model.B.T


def select_safe_set(stored: Sequence[StoredIteration], size: int) -> list[StoredIteration]:
    """The `size` stored iterations of lowest fleet Φ, best first (ties: the later one).

    The fleet's Φ, not the robot's own Φ_i: every robot must follow the same iterations,
    or robot i steers towards one iteration's path parameters while its neighbours steer
    towards another's, and the coupling cost that none of them sees alone explodes.
    """
    return sorted(stored, key=lambda s: (s.fleet_phi, -s.q))[:size]


@dataclass
class RobotLearner:
    """One robot's iteration memory and what it has learned from it."""

    scenario: Scenario
    robot: int
    stored: list[StoredIteration] = field(default_factory=list)
    lam: FloatArray = field(default_factory=lambda: np.zeros(2))
    last_identification: Identification | None = None

    def remember(self, it: StoredIteration) -> None:
        if any(s.q == it.q for s in self.stored):
            self.stored = [s for s in self.stored if s.q != it.q]
        self.stored.append(it)
        self.stored.sort(key=lambda s: s.q)

    def learn(self) -> tuple[LinearModel, list[StoredIteration], FloatArray]:
        """Model, safe set and prediction offsets for the next learning iteration."""
        spec = self.scenario.robots[self.robot]
        settings = self.scenario.controller
        ident = identify_uncertainty(
            spec, self.scenario.dt, self.stored, self.lam, settings.uncertainty_bound
        )
        self.last_identification = ident
        self.lam = ident.lam
        model = nominal_model(spec, self.scenario.dt, self.lam)
        safe_set = select_safe_set(self.stored, settings.safe_set_size)
        offsets = prediction_residuals(model, safe_set[0])
        log.debug(
            "robot %d: λ̂ = %s (updated %s), safe set %s",
            self.robot + 1,
            self.lam,
            ident.updated,
            [s.q for s in safe_set],
        )
        return model, safe_set, offsets
