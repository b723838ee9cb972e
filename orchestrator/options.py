"""Options that several commands share, and turning them into a Scenario."""

from __future__ import annotations

import argparse
from pathlib import Path

from ildmpc.formation import scale_formation
from ildmpc.iteration import CONTROLLERS
from ildmpc.scenario import Scenario, load_scenario

DEFAULT_SCENARIO = "lane-change"


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be ≥ 1, got {value}")
    return value


def add_scenario_options(parser: argparse.ArgumentParser, *, controller: bool = True) -> None:
    parser.add_argument(
        "--scenario",
        default=DEFAULT_SCENARIO,
        help="a built-in scenario name or a TOML file (default: lane-change)",
    )
    if controller:
        parser.add_argument("--controller", choices=CONTROLLERS, default="ildmpc")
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
        "--nominal", action="store_true", help="switch uncertainty and disturbance off"
    )
    parser.add_argument("--out", type=Path, default=None, help="run directory")


def scenario_from_args(args: argparse.Namespace) -> Scenario:
    scenario = load_scenario(args.scenario)
    if args.robots is not None:
        scenario = scale_formation(scenario, args.robots)
    if args.nominal:
        scenario = scenario.nominal()
    return scenario


def default_out(command: str, scenario: Scenario) -> Path:
    from datetime import datetime

    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{stamp}-{command}-{scenario.name.replace(' ', '-')}"
