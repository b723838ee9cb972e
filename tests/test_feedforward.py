"""The whole-iteration problem's constraint matrix (ildmpc/feedforward.py `_constraints`),
built from index arithmetic, against the same rows written with scipy's block constructors
(how it was built before): the same pattern and values, bit for bit, so that Clarabel
factors the same matrix and the learning iterations' Φ is unchanged."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from ildmpc.feedforward import _constraints
from ildmpc.model import LinearModel, nominal_model, true_model
from ildmpc.scenario import load_scenario


def by_blocks(model: LinearModel, samples: int, n_fixed: int) -> sp.csc_matrix:
    """δX(t+1) − Â δX(t) − B̂ δU(t) = 0; δρ(t+1) − δρ(t) − C δU(t) = 0; the pinned inputs,
    then δU and −δU, over the columns δU, δX(1 … T), δρ(1 … T)."""
    n_u, n_x, n_r = 2 * samples, 3 * samples, samples
    eye_t = sp.identity(samples, format="csc")
    shift = sp.eye(samples, k=-1, format="csc")
    dyn_x = sp.hstack(
        [
            -sp.kron(eye_t, model.B),
            sp.kron(eye_t, sp.identity(3)) - sp.kron(shift, model.A),
            sp.csc_matrix((n_x, n_r)),
        ]
    )
    dyn_r = sp.hstack([-sp.kron(eye_t, model.C[None, :]), sp.csc_matrix((n_r, n_x)), eye_t - shift])
    box = sp.hstack([sp.identity(n_u), sp.csc_matrix((n_u, n_x + n_r))], format="csr")
    return sp.vstack([dyn_x, dyn_r, box[:n_fixed], box, -box], format="csc")


@pytest.mark.parametrize("name", ["lane-change", "concentric-circles", "line"])
@pytest.mark.parametrize(("samples", "n_fixed"), [(None, 0), (None, 4), (7, 2), (1, 0)])
def test_the_constraints_equal_the_block_construction(
    name: str, samples: int | None, n_fixed: int
) -> None:
    scenario = load_scenario(name)
    t = scenario.samples if samples is None else samples
    for robot in scenario.robots:
        lam = np.array([0.3, -0.2])  # an identified model: every entry of B̂ moves
        for model in (
            nominal_model(robot, scenario.dt),
            true_model(robot, scenario.dt),
            nominal_model(robot, scenario.dt, lam),
        ):
            expected, built = by_blocks(model, t, n_fixed), _constraints(model, t, n_fixed)
            expected.sort_indices()
            assert built.has_canonical_format
            assert built.shape == expected.shape
            np.testing.assert_array_equal(built.indptr, expected.indptr)
            np.testing.assert_array_equal(built.indices, expected.indices)
            np.testing.assert_array_equal(built.data, expected.data)
