"""Options that several commands share, and turning them into a Scenario."""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from ildmpc.formation import GRAPHS, scale_formation
from ildmpc.iteration import CONTROLLERS
from ildmpc.scenario import Scenario, ScenarioError, load_scenario

DEFAULT_SCENARIO = "lane-change"


class BadInput(ValueError):
    """Input the user must fix: printed as one line, exit status 2."""


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be ≥ 1, got {value}")
    return value


def non_negative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number ≥ 0, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be a whole number ≥ 0, got {text!r}")
    return value


def add_scenario_options(
    parser: argparse.ArgumentParser, *, controller: bool = True, iterations: bool = True
) -> None:
    parser.add_argument(
        "--scenario",
        default=DEFAULT_SCENARIO,
        help="a built-in scenario name or a TOML file (default: lane-change)",
    )
    if controller:
        parser.add_argument("--controller", choices=CONTROLLERS, default="ildmpc")
    if iterations:
        parser.add_argument(
            "--iterations",
            type=positive_int,
            default=None,
            help="learning iterations (default: the scenario's)",
        )
    parser.add_argument(
        "--robots",
        type=positive_int,
        default=None,
        help="build a formation of N robots of the scenario's kind",
    )
    parser.add_argument(
        "--graph",
        choices=GRAPHS,
        default=None,
        help="the generated formation's graph (default: ring with chords)",
    )
    parser.add_argument(
        "--graph-seed", type=int, default=0, help="seed of a random-geometric graph"
    )
    parser.add_argument(
        "--samples",
        type=positive_int,
        default=None,
        help="samples per iteration T, for short runs (default: the scenario's)",
    )
    parser.add_argument(
        "--nominal", action="store_true", help="switch uncertainty and disturbance off"
    )
    parser.add_argument("--out", type=Path, default=None, help="run directory")


def positive_seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number of seconds, got {text!r}") from None
    if not value > 0 or value == float("inf"):  # NaN fails the first test
        raise argparse.ArgumentTypeError(f"must be > 0 seconds, got {text!r}")
    return value


def scenario_from_args(args: argparse.Namespace) -> Scenario:
    scenario = load_scenario(args.scenario)
    graph = getattr(args, "graph", None)
    if args.robots is not None or graph is not None:
        scenario = scale_formation(
            scenario, args.robots or scenario.n, graph=graph, seed=getattr(args, "graph_seed", 0)
        )
    scenario = shorten(scenario, getattr(args, "samples", None))
    if args.nominal:
        scenario = scenario.nominal()
    return scenario


def shorten(scenario: Scenario, samples: int | None) -> Scenario:
    """The scenario with T = samples (for short runs), checked like the file's T."""
    if samples is None or samples == scenario.samples:
        return scenario
    if samples < max(2, scenario.horizon):
        raise ScenarioError(
            scenario.source,
            "samples",
            f"must be ≥ 2 and ≥ the horizon ({scenario.horizon}), got {samples}",
        )
    return replace(scenario, samples=samples)


def default_out(command: str, scenario: Scenario) -> Path:
    from datetime import datetime

    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{stamp}-{command}-{scenario.name.replace(' ', '-')}"
