"""The wall time of a whole in-process run: `simulate(scenario, "ildmpc", Q)`.

Timed around the call with perf_counter (and the process's CPU time beside it: on a shared
machine a wall time well above the CPU time means the run waited for a core). The sum of
the per-sample solve times says how much of the run is the solvers and how much the rest.
"""

from __future__ import annotations

import gc
import time
from typing import Any

import numpy as np

from ildmpc.scenario import load_scenario
from ildmpc.simulate import simulate


def time_simulate(scenario_name: str, iterations: int, repeats: int) -> dict[str, Any]:
    scenario = load_scenario(scenario_name)
    runs = []
    for _ in range(repeats):
        gc.collect()
        cpu, start = time.process_time(), time.perf_counter()
        result = simulate(scenario, "ildmpc", iterations)
        wall = time.perf_counter() - start
        cpu = time.process_time() - cpu
        solve_ms = sum(float(np.sum(r.solve_ms)) for it in result.iterations for r in it.robots)
        runs.append(
            {
                "wall_s": wall,
                "cpu_s": cpu,
                "run_result_wall_s": result.wall_s,
                "iterations_run": len(result.iterations),
                "kinds": [f"{it.kind}:{it.controller}" for it in result.iterations],
                "converged": result.converged,
                "phi": [it.phi for it in result.iterations],
                "solves": sum(len(r.solve_ms) for it in result.iterations for r in it.robots),
                "solve_s_total": solve_ms / 1e3,
                "failed_solves": sum(
                    r.failed_solves for it in result.iterations for r in it.robots
                ),
            }
        )
    walls = [r["wall_s"] for r in runs]
    return {
        "scenario": scenario.name,
        "controller": "ildmpc",
        "learning_iterations": iterations,
        "initial_runs": len(scenario.controller.input_weights),
        "repeats": repeats,
        "wall_s_median": float(np.median(walls)),
        "wall_s_min": float(np.min(walls)),
        "runs": runs,
    }
