"""`resume DIR`: continue a networked run whose orchestrator was killed.

A launch stores every finished iteration in `DIR/memory.sqlite` (one transaction each) and
its options as run metadata (`launch_options`: scenario, controller, iterations, robots,
nominal, samples, graph, the radio's seed and impairments, timeouts, faults …). `resume`
parses them back into a `launch` of the same run in the same directory, which starts a new
router and fleet (a new run id unless `--run-id` says one), hands the agents their memory
through the queryable, and continues the schedule at the first unfinished iteration. The
finished iterations' rows are never written again; the summary at the end covers every
iteration. An iteration that was under way when the orchestrator died is run again from its
start (nothing of it was stored).
"""

from __future__ import annotations

import argparse
import time
from datetime import datetime
from pathlib import Path
from typing import Any

from rich.console import Console

from fleetlink.options import BadInput
from ildmpc.iteration import Schedule
from orchestrator.cli import EXIT_OK
from runstore.store import FILENAME, IterationStore, StoreError

# Options whose stored value is a path, and those that are lists of tuples.
_PATHS = ("zenoh_config", "key_file", "radio")
_FAULTS = ("kill", "hang")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "resume",
        help="continue a launch whose orchestrator was killed, at its next unfinished iteration",
    )
    p.add_argument("dir", type=Path, metavar="DIR", help="the run directory of the launch")
    p.add_argument(
        "--listen",
        default=None,
        metavar="ENDPOINT",
        help="the router's endpoint (default: tcp/127.0.0.1:<a free port>)",
    )
    p.add_argument("--run-id", default=None, help="the resumed fleet's run id (default: a new one)")
    p.add_argument("--no-dashboard", action="store_true", help="no live dashboard")
    p.add_argument("--report", action="store_true", help="make the report at the end")
    p.set_defaults(run=run)


def launch_args(options: dict[str, Any], where: str) -> argparse.Namespace:
    """A `launch` namespace: launch's defaults, overridden by the stored options."""
    from orchestrator.cli import build_parser

    args = build_parser(["launch"]).parse_args(["launch"])
    for name, value in options.items():
        if not hasattr(args, name) or name in ("command", "run"):
            continue  # an option this version of launch does not have
        if name in _PATHS and value is not None:
            if not isinstance(value, str):
                raise BadInput(f"{where}: launch_options: {name}: not a path: {value!r}")
            value = Path(value)
        elif name in _FAULTS:
            if not isinstance(value, list) or not all(
                isinstance(v, list) and len(v) == 3 and all(isinstance(x, int) for x in v)
                for v in value
            ):
                raise BadInput(f"{where}: launch_options: {name}: not a list of faults")
            value = [tuple(v) for v in value]
        setattr(args, name, value)
    return args


def run(args: argparse.Namespace) -> int:
    from orchestrator import launch

    started = time.perf_counter()
    path = args.dir / FILENAME
    if not path.is_file():
        raise BadInput(f"{args.dir}: no run here (no {FILENAME})")
    try:
        with IterationStore(path) as store:
            meta = store.meta()
            finished = store.finished()
    except StoreError as exc:
        raise BadInput(str(exc)) from None
    if meta.get("mode") != "launch":
        raise BadInput(f"{path}: meta: mode: {meta.get('mode')!r} is not a launch")
    options = meta.get("launch_options")
    if not isinstance(options, dict):
        raise BadInput(f"{path}: meta: launch_options: missing (a launch from before resume)")
    largs = launch_args(options, str(path))
    largs.out = args.dir
    largs.listen = args.listen
    largs.run_id = args.run_id
    largs.no_dashboard = args.no_dashboard or largs.no_dashboard
    largs.report = args.report
    largs.verbose = args.verbose
    largs.resume = True
    console = Console(soft_wrap=True, highlight=False)
    config = launch.launch_config(largs)  # bad stored options are bad input here
    with IterationStore(path, readonly=True) as store:
        done = store.iterations()
    schedule = Schedule(config.scenario, config.fleet.controller, config.fleet.iterations)
    if schedule.next(done) is None and (args.dir / "summary.json").is_file():
        console.print(
            f"resume: {args.dir} is complete ({len(done)} iterations); nothing to do "
            f"(summary: {args.dir / 'summary.json'})"
        )
        return EXIT_OK
    console.print(
        f"resuming {args.dir}: {len(finished)} iterations finished "
        f"({', '.join(map(str, finished)) or 'none'}); the run continues at iteration "
        f"{len(finished)}"
    )
    with IterationStore(path) as store:
        resumes = meta.get("resumes") if isinstance(meta.get("resumes"), list) else []
        store.set_meta(
            resumes=[
                *resumes,
                {"at": datetime.now().isoformat(timespec="seconds"), "from": len(finished)},
            ]
        )
    status = launch.run_launch(config)
    console.print(f"resume: {time.perf_counter() - started:.2f} s in all")
    return status
