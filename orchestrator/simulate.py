"""`simulate`: the whole run in one process, no network."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from rich.console import Console
from rich.table import Table

from ildmpc.memory import Iteration
from ildmpc.simulate import RunResult, simulate
from ildmpc.summary import run_summary
from orchestrator.options import add_scenario_options, default_out, scenario_from_args


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help="the same run in one process, no network")
    add_scenario_options(p)
    p.set_defaults(run=run)


def phi_table(iterations: list[Iteration], title: str) -> Table:
    table = Table(title=title)
    for col in (
        "q",
        "kind",
        "controller",
        "Φ",
        "ΔΦ vs best before",
        "solve p50 ms",
        "terminal residual",
    ):
        table.add_column(col, justify="right")
    best = float("inf")
    for it in iterations:
        summary_solve = sorted(float(v) for r in it.robots for v in r.solve_ms)
        p50 = summary_solve[len(summary_solve) // 2]
        change = "" if best == float("inf") else f"{100 * (it.phi / best - 1):+.2f} %"
        residual = max(float(r.terminal_residual.max()) for r in it.robots)
        table.add_row(
            str(it.q),
            it.kind,
            it.controller,
            f"{it.phi:.4f}",
            change,
            f"{p50:.3f}",
            f"{residual:.1e}",
        )
        best = min(best, it.phi)
    return table


def write_summary(out: Path, summary: dict) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    path = out / "summary.json"
    path.write_text(json.dumps(summary, indent=2) + "\n")
    return path


def summarise(result: RunResult, mode: str) -> dict:
    return run_summary(
        scenario=result.scenario.name,
        controller=result.controller,
        robots=result.scenario.n,
        mode=mode,
        iterations=result.iterations,
        converged=result.converged,
        wall_s=result.wall_s,
    )


def run(args: argparse.Namespace) -> int:
    scenario = scenario_from_args(args)
    console = Console()
    result = simulate(scenario, args.controller, args.iterations)
    out = args.out or default_out("simulate", scenario)
    path = write_summary(out, summarise(result, "simulate"))
    console.print(phi_table(result.iterations, f"{scenario.name}: {args.controller}"))
    console.print(f"wall time {result.wall_s:.2f} s; converged: {result.converged}")
    console.print(f"summary: {path}")
    return 0
