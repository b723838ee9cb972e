"""`predict` and `out_of_reach` (ildmpc/plans.py) give, bit for bit, what numpy's plain
formulas give: they run per neighbour per sample and were rewritten for speed, and both a
lockstep launch and `simulate` depend on every bit of their results."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from ildmpc.plans import REACH_SLACK, NeighbourPlan, out_of_reach, predict

floats = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False) | st.sampled_from(
    [0.0, -0.0, 1e-300, -1e300]
)


def predict_formula(plan: NeighbourPlan, k: int, length: int) -> np.ndarray:
    t = np.arange(k, k + length + 1) - plan.k
    last = len(plan.rho) - 1
    return plan.rho[np.clip(t, 0, last)] + np.maximum(t - last, 0) * plan.rate


def reach_formula(rho: np.ndarray, k: int, rho0: float, rate: float, step: float) -> int | None:
    """The first sample whose value or step is out of reach (values checked first)."""
    t = np.arange(k, k + len(rho))
    off = np.abs(rho - rho0 - t * rate) > t * step + REACH_SLACK * (1 + t)
    if off.any():
        return int(t[np.argmax(off)])
    steps = np.abs(np.diff(rho) - rate) > step + REACH_SLACK
    return int(t[np.argmax(steps)]) if steps.any() else None


@settings(max_examples=400, deadline=None)
@given(
    rho=st.lists(floats, min_size=1, max_size=14),
    made=st.integers(0, 60),
    ahead=st.integers(-3, 20),
    length=st.integers(0, 14),
    rate=floats,
)
def test_predict_is_the_shift_and_extend_formula(
    rho: list[float], made: int, ahead: int, length: int, rate: float
) -> None:
    plan = NeighbourPlan(made, np.array(rho), rate)
    got = predict(plan, made + ahead, length)
    assert got.tobytes() == predict_formula(plan, made + ahead, length).tobytes()


@settings(max_examples=400, deadline=None)
@given(
    rho=st.lists(st.floats(-50, 50, allow_nan=False), min_size=1, max_size=14),
    k=st.integers(0, 300),
    rho0=st.floats(-5, 5),
    rate=st.floats(-0.2, 0.2),
    step=st.sampled_from([0.0, 0.01, 0.05, 0.3]),
    as_list=st.booleans(),
)
def test_out_of_reach_flags_what_the_formula_flags(
    rho: list[float], k: int, rho0: float, rate: float, step: float, as_list: bool
) -> None:
    values = np.array(rho)
    why = out_of_reach(rho if as_list else values, k, rho0=rho0, rate=rate, step=step)
    first = reach_formula(values, k, rho0, rate, step)
    assert (why is None) == (first is None)
    if first is not None:
        assert why is not None and why.startswith(f"ρ({first})")


def test_a_plan_along_the_nominal_rate_is_in_reach_and_a_jump_is_not() -> None:
    plan = [1.0 + 0.1 * t for t in range(5, 16)]
    assert out_of_reach(plan, 5, rho0=1.0, rate=0.1, step=0.05) is None
    plan[4] += 1.0
    assert out_of_reach(plan, 5, rho0=1.0, rate=0.1, step=0.05) is not None
