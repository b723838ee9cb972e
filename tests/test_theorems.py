"""What must hold (algorithm.md §7): Theorem 2 without uncertainty, Φ non-increasing with
it, ILDMPC below DMPC and RMPC — on the paper's two scenarios and an untuned third one."""

from __future__ import annotations

from itertools import pairwise

import numpy as np
import pytest

from ildmpc.bound import centralised_optimum
from ildmpc.feedforward import rollout
from ildmpc.formation import GRAPHS, make_graph
from ildmpc.learning import RobotLearner
from ildmpc.memory import INITIAL, LEARNING
from ildmpc.metrics import iteration_performance
from ildmpc.scenario import PATH_KINDS, load_scenario, scenario_from_dict
from ildmpc.simulate import RunResult, simulate

pytestmark = pytest.mark.slow
SCENARIOS = ["lane-change", "concentric-circles", "line"]


def learning_sequence(result: RunResult) -> list[float]:
    """[best initial Φ, Φ of each learning iteration]: what must not rise (system.md)."""
    best_initial = min(it.phi for it in result.iterations if it.kind == INITIAL)
    return [best_initial] + [it.phi for it in result.iterations if it.kind == LEARNING]


def assert_non_increasing(phis: list[float], rel: float) -> None:
    for q, (before, after) in enumerate(pairwise(phis)):
        assert after <= before * (1 + rel), f"Φ rose at learning step {q}: {before} → {after}"


@pytest.fixture(scope="module", params=SCENARIOS)
def runs(request):
    s = load_scenario(request.param)
    return s, simulate(s.nominal(), "ildmpc"), simulate(s, "ildmpc"), simulate(s, "rmpc")


def test_theorem_2_without_uncertainty_and_disturbance(runs) -> None:
    _, nominal, _, _ = runs
    phis = learning_sequence(nominal)
    assert len(phis) == 11
    assert_non_increasing(phis, 1e-6)


def test_phi_does_not_rise_under_the_papers_uncertainty(runs) -> None:
    _, _, uncertain, _ = runs
    assert_non_increasing(learning_sequence(uncertain), 0.0)


def test_final_ildmpc_beats_dmpc_and_rmpc(runs) -> None:
    _, _, uncertain, robust = runs
    final = uncertain.iterations[-1].phi
    dmpc = min(it.phi for it in uncertain.iterations if it.kind == INITIAL)
    assert final < dmpc
    assert final < robust.iterations[-1].phi


GRAPH_KINDS = ("directed-ring", *GRAPHS)


def random_graph(rng: np.random.Generator, n: int, seed: int) -> np.ndarray:
    """One of every graph kind: a ring with some reverse edges (directed), or one of
    `ildmpc.formation`'s (ring, ring with chords, random geometric)."""
    kind = GRAPH_KINDS[int(rng.integers(len(GRAPH_KINDS)))]
    if kind != "directed-ring":
        return make_graph(kind, n, seed)
    adj = np.zeros((n, n), dtype=int)
    for i in range(n):
        adj[i, (i + 1) % n] = 1
        if rng.random() < 0.5:
            adj[i, (i - 1) % n] = 1
    np.fill_diagonal(adj, 0)
    return adj


def random_scenario(seed: int, iterations: int = 6):
    """3–7 robots, every graph and path kind, random speeds, weights, bounds, uncertainty
    and disturbance."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(3, 8))
    adj = random_graph(rng, n, seed)
    path = PATH_KINDS[int(rng.integers(len(PATH_KINDS)))]
    robots = [
        {
            "x0": list(rng.uniform(-0.4, 0.4, 3)),
            "rho0": float(rng.uniform(0, 5)),
            "v_ref": float(rng.uniform(0.2, 1.5)),
            "w_ref": float(rng.uniform(-1, 1)),
            "C": list(rng.uniform(-0.3, 0.3, 2)),
            "D": [0.1, 0.0],
            "lam": list(rng.uniform(-0.5, 0.5, 2)),
            "disturbance": [
                [float(rng.uniform(0, 0.2)), float(rng.integers(0, 3)), float(rng.uniform(0, 2))]
                for _ in range(3)
            ],
            "path": {"radius": 0.25 * (i + 1)} if path == "circle" else {},
        }
        for i in range(n)
    ]
    return scenario_from_dict(
        {
            "name": f"random-{seed}",
            "dt": 0.1,
            "samples": int(rng.integers(30, 60)),
            "horizon": int(rng.integers(3, 12)),
            "u_max": float(rng.uniform(0.5, 2.5)),
            "iterations": iterations,
            "adjacency": adj.tolist(),
            "path": {"kind": path},
            "robots": robots,
        },
        source=f"<random scenario {seed}>",
    )


@pytest.mark.parametrize("seed", [1, 5, 11])
def test_theorem_2_on_generated_scenarios(seed: int) -> None:
    """Random graphs (some directed), paths, speeds, weights and bounds: Φ never rises."""
    s = random_scenario(seed)
    assert_non_increasing(learning_sequence(simulate(s.nominal(), "ildmpc")), 1e-6)
    assert_non_increasing(learning_sequence(simulate(s, "ildmpc")), 1e-6)


def test_ildmpc_ends_within_ten_percent_of_the_centralised_optimum(runs) -> None:
    """Issue 13: ten learning iterations at the shipped horizon reach 1.10 Φ*, nominal or not."""
    scenario, nominal, uncertain, _ = runs
    for s, run in ((scenario, uncertain), (scenario.nominal(), nominal)):
        optimum = centralised_optimum(s).phi
        assert optimum <= run.iterations[-1].phi <= 1.10 * optimum


@pytest.mark.parametrize("seed", [2, 8])
def test_the_fleets_references_cost_no_more_than_the_best_iteration(seed: int) -> None:
    """The whole-iteration plans, each robot halfway to its proposal against its
    neighbours' best stored iteration: with an exact model their combination costs the
    fleet no more than that iteration (convexity, README "Learning design"), and each
    reference is what the model makes of its inputs."""
    s = random_scenario(seed).nominal()
    history = simulate(s, "ildmpc", 0)  # the two initial runs
    best = min(history.iterations, key=lambda it: it.phi)
    learners = [RobotLearner(s, i) for i in range(s.n)]
    for learner in learners:
        for it in history.iterations:
            learner.remember_iteration(it)
    learned = [learner.learn() for learner in learners]
    assert all(item.reference.gain > 0 for item in learned)  # every robot moves
    x = np.stack([item.reference.x for item in learned])
    rho = np.stack([item.reference.rho for item in learned])
    combined = float(iteration_performance(s, x, rho).sum())
    assert combined <= best.phi * (1 + 1e-9)
    assert combined < best.phi * (1 - 1e-3)  # and it is a real step, not the best again
    for i, item in enumerate(learned):
        ref = item.reference
        assert np.abs(ref.u).max() <= s.u_max
        x_model, rho_model = rollout(
            item.model, s.robots[i].x0, s.robots[i].rho0, ref.u, item.offsets
        )
        np.testing.assert_allclose(ref.x, x_model, atol=1e-12)
        np.testing.assert_allclose(ref.rho, rho_model, atol=1e-12)
