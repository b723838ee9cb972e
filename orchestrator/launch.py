"""`launch`: the networked run — the plant emulator and an agent process per robot, over
Zenoh, with the orchestrator as their router (orchestrator/fleet.py does the work)."""

from __future__ import annotations

import argparse
import re
import secrets
import signal
from datetime import datetime

import numpy as np
from rich.console import Console

from ildmpc.memory import Iteration
from ildmpc.summary import run_summary
from orchestrator.cli import BadInput
from orchestrator.dashboard import Dashboard, FleetMonitor
from orchestrator.fleet import Fleet, FleetConfig, FleetFailure, ListenError
from orchestrator.options import add_scenario_options, default_out
from orchestrator.simulate import add_report_option, finish, phi_table, write_summary
from orchestrator.store import IterationStore, StoreError, scenario_meta
from orchestrator.watch import subscribe
from orchestrator.zenoh_util import (
    EXIT_FAILURE,
    EXIT_OK,
    Terminated,
    add_zenoh_arguments,
    child_scenario,
    child_scenario_argv,
    install_signal_handlers,
)

_ENDPOINT = re.compile(r"tcp/[^\s:/]+:\d{1,5}|tls/[^\s:/]+:\d{1,5}|tcp/\[[0-9a-fA-F:]+\]:\d{1,5}")


def positive_seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number of seconds, got {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be > 0 seconds, got {text!r}")
    return value


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "launch",
        help="the networked run: the plant and an agent process per robot over Zenoh",
    )
    add_scenario_options(p)
    add_zenoh_arguments(p, router=True)
    p.add_argument(
        "--realtime", action="store_true", help="pace the plant at Δt of wall-clock time"
    )
    p.add_argument("--relay", action="store_true", help="carry plans over the plant's radio relay")
    p.add_argument(
        "--no-dashboard",
        action="store_true",
        help="no live dashboard (it is shown only when stdout is a terminal anyway)",
    )
    add_report_option(p)
    p.add_argument(
        "--plan-timeout",
        type=positive_seconds,
        default=2.0,
        help="seconds an agent waits for a neighbour's plan before shifting the last one",
    )
    p.add_argument(
        "--cmd-timeout",
        type=positive_seconds,
        default=2.0,
        help="seconds the plant waits for a sample's commands before holding the last ones",
    )
    p.add_argument(
        "--startup-timeout",
        type=positive_seconds,
        default=60.0,
        help="seconds for every process to come up",
    )
    p.add_argument(
        "--stall-timeout",
        type=positive_seconds,
        default=30.0,
        help="seconds without a new state before the run counts as hung",
    )
    p.set_defaults(run=run)


def config_from_args(args: argparse.Namespace) -> FleetConfig:
    scenario = child_scenario(args)
    if args.listen is not None and not _ENDPOINT.fullmatch(args.listen):
        raise BadInput(f"--listen: {args.listen!r} is not an endpoint like tcp/127.0.0.1:7447")
    if args.zenoh_config is not None and not args.zenoh_config.is_file():
        raise BadInput(f"--zenoh-config: {args.zenoh_config}: no such file")
    run_id = args.run_id or datetime.now().strftime("%Y%m%d%H%M%S-") + secrets.token_hex(3)
    if not re.fullmatch(r"[A-Za-z0-9_\-]{1,64}", run_id):
        raise BadInput(f"--run-id: {run_id!r} must be 1–64 of A–Z a–z 0–9 _ -")
    return FleetConfig(
        scenario=scenario,
        scenario_argv=child_scenario_argv(args),
        controller=args.controller,
        iterations=scenario.iterations if args.iterations is None else args.iterations,
        run_id=run_id,
        listen=args.listen,
        zenoh_config=args.zenoh_config,
        realtime=args.realtime,
        relay=args.relay,
        plan_timeout=args.plan_timeout,
        cmd_timeout=args.cmd_timeout,
        startup_timeout=args.startup_timeout,
        stall_timeout=args.stall_timeout,
        verbose=args.verbose,
    )


def percentile(values: list[float], p: float) -> float:
    return float(np.percentile(values, p)) if values else float("nan")


def run(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    scenario = config.scenario
    out = args.out or default_out("launch", scenario)
    console = Console(soft_wrap=True, highlight=False)
    errors = Console(stderr=True, soft_wrap=True, highlight=False)
    install_signal_handlers()

    dash: Dashboard | None = None
    if console.is_terminal and not args.no_dashboard:
        monitor = FleetMonitor(
            scenario,
            run_id=config.run_id,
            controller=config.controller,
            iterations=config.iterations,
        )
        dash = Dashboard(monitor, console, footer="Ctrl-C stops the run")
    subscription = None

    def ready(endpoint: str) -> None:
        nonlocal subscription
        console.print(f"router: {endpoint} (run id {config.run_id})")
        if dash is not None:  # the fleet's own session is open now; the dashboard only listens
            subscription = subscribe(fleet.session, fleet.keys, dash.put)
            dash.start()

    def progress(it: Iteration) -> None:
        if dash is not None:
            dash.iteration_finished(it)  # the orchestrator's Φ, authoritative
        else:
            console.print(f"  iteration {it.q} ({it.kind}, {it.controller}): Φ = {it.phi:.6f}")

    try:
        store = IterationStore(out / "memory.sqlite")
    except StoreError as exc:
        raise BadInput(str(exc)) from None
    with store:
        if len(store):
            raise BadInput(
                f"{store.path}: already holds {len(store)} iterations of another run; "
                "choose another --out"
            )
        store.set_meta(
            **scenario_meta(
                args.scenario,
                robots=scenario.n,
                nominal=args.nominal,
                graph=args.graph,
                graph_seed=args.graph_seed,
            ),
            samples=scenario.samples,
            controller=config.controller,
            iterations=config.iterations,
            mode="launch",
            run_id=config.run_id,
        )
        fleet = Fleet(config, store)
        try:
            try:
                result = fleet.run(on_ready=ready, on_iteration=progress)
            finally:
                if dash is not None:
                    dash.stop()  # leaves the last frame on the screen
                if subscription is not None:
                    subscription.close()
        except ListenError as exc:
            raise BadInput(f"--listen: {exc}") from None
        except FleetFailure as exc:
            errors.print(f"[red]launch failed:[/red] {exc}")
            return EXIT_FAILURE
        except Terminated:
            errors.print("launch: terminated (SIGTERM); every process stopped")
            return 128 + signal.SIGTERM
    summary = run_summary(
        scenario=scenario.name,
        controller=config.controller,
        robots=scenario.n,
        mode="launch",
        iterations=result.iterations,
        converged=result.converged,
        wall_s=result.wall_s,
        run_id=config.run_id,
        endpoint=fleet.endpoint,
        samples=scenario.samples,
        sample_ms_p50=percentile(fleet.sample_ms, 50),
        sample_ms_p99=percentile(fleet.sample_ms, 99),
        messages_rejected={
            "orchestrator": fleet.rejections.total,
            "fleet": int(sum(r.messages_rejected for it in result.iterations for r in it.robots)),
        },
    )
    for entry, it in zip(summary["iterations"], result.iterations, strict=True):
        entry["messages_rejected"] = int(sum(r.messages_rejected for r in it.robots))
    path = write_summary(out, summary)
    console.print(phi_table(result.iterations, f"{scenario.name}: {config.controller} (launch)"))
    console.print(
        f"wall time {result.wall_s:.2f} s; lockstep sample p50 "
        f"{summary['sample_ms_p50']:.2f} ms, p99 {summary['sample_ms_p99']:.2f} ms; "
        f"converged: {result.converged}"
    )
    console.print(f"summary: {path}")
    finish(console, out, make_report=args.report)
    return EXIT_OK
