"""The wall time of a whole in-process run: `simulate(scenario, "ildmpc", Q)`.

Timed around the call with perf_counter (and the process's CPU time beside it: on a shared
machine a wall time well above the CPU time means the run waited for a core). The sum of
the per-sample solve times says how much of the run is the solvers and how much the rest.

The same run is also timed in a child process with BLAS on one thread: scipy's OpenBLAS
threads make the small matrix exponentials of the learning step (the λ fit evaluates one per
residual call) much slower on a busy 2-core machine; the two figures side by side show it.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ildmpc.scenario import ScenarioError, load_scenario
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
    blas = {k: os.environ[k] for k in SINGLE_THREAD_ENV if k in os.environ}
    return {
        "env": blas or "default (BLAS picks its thread count)",
        "scenario": scenario.name,
        "controller": "ildmpc",
        "learning_iterations": iterations,
        "initial_runs": len(scenario.controller.input_weights),
        "repeats": repeats,
        "wall_s_median": float(np.median(walls)),
        "wall_s_min": float(np.min(walls)),
        "runs": runs,
    }


SINGLE_THREAD_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def time_simulate_single_thread(
    scenario_name: str, iterations: int, repeats: int, timeout_s: float = 600.0
) -> dict[str, Any]:
    """The same measurement in a child process whose BLAS runs on one thread.

    The BLAS thread count is fixed when numpy and scipy load, so it takes a new process;
    the child is waited for (and killed on timeout) before this returns.
    """
    env = {**os.environ, **SINGLE_THREAD_ENV}
    argv = [sys.executable, "-m", "benchmarks.simulate_time", scenario_name]
    argv += ["--iterations", str(iterations), "--repeats", str(repeats)]
    done = subprocess.run(
        argv,
        env=env,
        cwd=Path(__file__).resolve().parents[1],
        capture_output=True,
        text=True,
        timeout=timeout_s,
        check=False,
    )
    if done.returncode != 0:
        tail = (done.stderr.strip().splitlines() or ["no output"])[-1]
        raise RuntimeError(f"single-thread simulate run failed ({done.returncode}): {tail}")
    result = json.loads(done.stdout)
    result["env"] = SINGLE_THREAD_ENV
    return result


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.simulate_time",
        description="Time simulate(scenario, 'ildmpc', Q) and print the figures as JSON.",
    )
    p.add_argument("scenario")
    p.add_argument("--iterations", type=int, default=10)
    p.add_argument("--repeats", type=int, default=1)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        result = time_simulate(args.scenario, args.iterations, args.repeats)
    except ScenarioError as exc:
        sys.stderr.write(f"{exc}\n")
        return 2
    except KeyboardInterrupt:
        return 130
    sys.stdout.write(json.dumps(result) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
