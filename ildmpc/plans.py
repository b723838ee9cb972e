"""Neighbours' predicted path parameters (classic DMPC, algorithm.md §4).

Robot i at sample k uses robot j's latest plan, made at some earlier sample k_p:
ρ_j(k_p|k_p) … ρ_j(k_p+N_j|k_p), shifted to start at k and extended past its end at j's
nominal rate D_j [v_j^r, ω_j^r]ᵀ. A plan that did not arrive leaves the previous one in
place, which is then simply shifted once more. Before any plan has arrived (k = 0), the
neighbour's known initial path parameter, advanced at its nominal rate, stands in.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class NeighbourPlan:
    """The part of a neighbour's broadcast plan that robot i uses."""

    k: int  # the sample at which the plan was made
    rho: FloatArray  # ρ_j(k|k) … ρ_j(k+N|k)
    rate: float  # nominal advance of ρ_j per sample

    @classmethod
    def initial(cls, rho0: float, rate: float) -> NeighbourPlan:
        return cls(k=0, rho=np.array([rho0], dtype=float), rate=rate)


def predict(plan: NeighbourPlan, k: int, length: int) -> FloatArray:
    """ρ_j(t) for t = k … k+length (length+1 values) from plan, shifted and extended."""
    t = np.arange(k, k + length + 1) - plan.k
    last = len(plan.rho) - 1
    inside = np.clip(t, 0, last)
    return plan.rho[inside] + np.maximum(t - last, 0) * plan.rate


# Slack for a solver's constraint tolerance (OSQP's are ~1e-3): only gross violations count.
REACH_SLACK = 1e-2


def out_of_reach(rho: FloatArray, k: int, *, rho0: float, rate: float, step: float) -> str | None:
    """Why a plan ρ(k|k) … ρ(k+N|k) of a robot is not one it could follow, or None.

    From ρ(0) = rho0, ρ(t+1) = ρ(t) + C U(t) + rate with |U| ≤ u_max per component, so
    |ρ(t) − rho0 − t·rate| ≤ t·step and |ρ(t+1) − ρ(t) − rate| ≤ step, step = ‖C‖₁·u_max
    (the path parameter is not disturbed: `ildmpc.model.LinearModel.step`, `Plant.step`)."""
    values = np.asarray(rho, dtype=float)
    t = np.arange(k, k + len(values))
    window = t * step + REACH_SLACK * (1 + t)
    off = np.abs(values - rho0 - t * rate) > window
    if off.any():
        s = int(t[np.argmax(off)])
        return f"ρ({s}) is beyond what the robot can reach from ρ(0) = {rho0:g} by sample {s}"
    steps = np.abs(np.diff(values) - rate) > step + REACH_SLACK
    if steps.any():
        s = int(t[np.argmax(steps)])
        return f"ρ({s}) → ρ({s + 1}) is a step no input within ±u_max makes"
    return None
