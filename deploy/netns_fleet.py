"""A fleet across several hosts on this machine: Linux network namespaces joined by veth.

    sudo python deploy/netns_fleet.py --robots 5 --out runs/netns

builds a small LAN of network namespaces — a hub, where the orchestrator (with its router)
and the plant run, and three robot hosts (`--hosts`), each with its own network stack and
only a veth link to the hub's bridge — and runs a locked-down fleet across it:

    <tag>-hub  br0 10.77.0.1/24   orchestrator + router (tcp/10.77.0.1:7447) + plant
    <tag>-h1   eth0 10.77.0.11/24 agents of robots 1, 4, …
    <tag>-h2   eth0 10.77.0.12/24 agents of robots 2, 5, …
    <tag>-h3   eth0 10.77.0.13/24 agents of robots 3, 6, …

exactly as deploy/README.md describes for real hosts: a deployment from
`python -m fleetlink.secure` (router with user/password authentication and access
control), `launch --deployment … --listen tcp/10.77.0.1:7447 --remote-agents 1,…,N`, and on
each robot host `python -m agents --robot I --connect tcp/10.77.0.1:7447 --zenoh-config
robotI.json5 --key-file robotI.keys`. A robot host reaches the router only over its veth: its
127.0.0.1 is its own. (The hosts share this machine's file system; on real hosts the
deployment's files would be copied, each robot getting only its own credentials.)

Then (unless `--no-compare`) it runs the same fleet on one host — every process in the hub,
over loopback — and compares Φ iteration by iteration: the lockstep run is deterministic,
so the two must agree to rounding (relative difference ≤ 1e-9), else the exit status is 1.

Writes OUT/hosts.json (namespaces, addresses, robots and pids per host), OUT/netns/ (the
run: summary.json, the store, logs/) and OUT/one-host/. Every process it starts is stopped
and every namespace deleted when it ends, however it ends (SIGKILL of this script aside:
then every process it started gets SIGKILL too — they ask the kernel for it at start — and
the next run with the same --tag deletes the namespaces).

Needs root (or CAP_NET_ADMIN and CAP_SYS_ADMIN) and iproute2. Where namespaces cannot be
made it says why in one line and exits with 77 (the test suite skips on that); bad options
exit with 2. The fleet runs without the plant's radio emulation, and the veths add no
latency (this kernel has no netem): what crosses the namespaces is the real protocol over
real TCP, unimpaired.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NoReturn

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # run from a checkout: its own orchestrator and agents

EXIT_OK, EXIT_DIFFERENT, EXIT_BAD_INPUT, EXIT_NO_NAMESPACES = 0, 1, 2, 77
SUBNET = "10.77.0"  # private to the namespaces: no link reaches this machine's own stack
HUB_ADDRESS = f"{SUBNET}.1"
PORT = 7447  # the hub's own stack: nothing else listens there
SAME_PHI = 1e-9  # relative: the lockstep run is deterministic, so only rounding may differ
STOP_GRACE_S = 10.0
PR_SET_PDEATHSIG = 1  # linux/prctl.h


class Unavailable(Exception):
    """Network namespaces cannot be made here."""


class Terminated(Exception):
    """SIGTERM or SIGINT: stop everything and clean up."""


def fail(code: int, message: str) -> NoReturn:
    print(f"netns_fleet: {message}", file=sys.stderr)
    sys.exit(code)


def ip(*args: str) -> None:
    """`ip args…`; a failure raises Unavailable with iproute2's own message."""
    done = subprocess.run(["ip", *args], capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise Unavailable(f"ip {' '.join(args)}: {done.stderr.strip() or done.returncode}")


@dataclass
class Host:
    name: str  # the namespace
    address: str
    robots: list[int] = field(default_factory=list)
    pids: dict[str, int] = field(default_factory=dict)


@dataclass
class Lan:
    """The namespaces: a hub with a bridge, and robot hosts with a veth to it each."""

    tag: str
    hub: Host
    hosts: list[Host]

    @classmethod
    def plan(cls, tag: str, hosts: int, robots: int) -> Lan:
        lan = cls(
            tag,
            Host(f"{tag}-hub", HUB_ADDRESS),
            [Host(f"{tag}-h{h}", f"{SUBNET}.{10 + h}") for h in range(1, hosts + 1)],
        )
        for robot in range(1, robots + 1):
            lan.hosts[(robot - 1) % hosts].robots.append(robot)
        return lan

    def namespaces(self) -> list[str]:
        return [self.hub.name] + [h.name for h in self.hosts]

    def build(self) -> None:
        self.delete()  # a previous run with this tag that was killed
        hub = self.hub.name
        for name in self.namespaces():
            ip("netns", "add", name)
            ip("-n", name, "link", "set", "lo", "up")
        ip("-n", hub, "link", "add", "br0", "type", "bridge")
        ip("-n", hub, "addr", "add", f"{HUB_ADDRESS}/24", "dev", "br0")
        ip("-n", hub, "link", "set", "br0", "up")
        for h, host in enumerate(self.hosts, start=1):
            # Made inside the namespaces: no interface ever appears in this machine's stack.
            port = f"port{h}"
            ip(*f"link add eth0 netns {host.name} type veth peer name {port} netns {hub}".split())
            ip("-n", hub, "link", "set", port, "master", "br0")
            ip("-n", hub, "link", "set", port, "up")
            ip("-n", host.name, "addr", "add", f"{host.address}/24", "dev", "eth0")
            ip("-n", host.name, "link", "set", "eth0", "up")

    def delete(self) -> None:
        existing = subprocess.run(
            ["ip", "netns", "list"], capture_output=True, text=True, check=False
        ).stdout.split()
        for name in self.namespaces():
            if name in existing:
                subprocess.run(["ip", "netns", "delete", name], capture_output=True, check=False)

    def as_dict(self) -> dict[str, Any]:
        def one(h: Host, role: str) -> dict[str, Any]:
            return {
                "namespace": h.name,
                "address": h.address,
                "role": role,
                "robots": h.robots,
                "pids": h.pids,
            }

        return {
            "hub": one(self.hub, "orchestrator, router, plant"),
            "hosts": [one(h, "agents") for h in self.hosts],
        }


class Processes:
    """Every process this script started, stopped (TERM, then KILL) when it ends."""

    def __init__(self) -> None:
        self.running: list[tuple[str, subprocess.Popen]] = []

    def start(self, name: str, namespace: str, argv: list[str], log: Path) -> subprocess.Popen:
        log.parent.mkdir(parents=True, exist_ok=True)
        with log.open("w") as out:
            proc = subprocess.Popen(
                ["ip", "netns", "exec", namespace, *argv],  # ip execs argv: proc.pid is it
                cwd=REPO,
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=subprocess.STDOUT,
                preexec_fn=_die_with_this_script,
            )
        self.running.append((name, proc))
        return proc

    def stop(self) -> None:
        for _, proc in self.running:
            if proc.poll() is None:
                proc.terminate()
        deadline = time.monotonic() + STOP_GRACE_S
        for _, proc in self.running:
            try:
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        self.running.clear()


def _die_with_this_script() -> None:
    """In the child, before exec: SIGKILL when this script dies, even by SIGKILL (the
    request survives `ip netns exec`'s exec). The orchestrator's own children do the same
    for it, so nothing of a run outlives the script."""
    libc = ctypes.CDLL("libc.so.6", use_errno=True)
    libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL)


def scenario_argv(args: argparse.Namespace) -> list[str]:
    """The options that make every process build exactly this scenario (launch's rule)."""
    from fleetlink.options import ScenarioChoice

    return ScenarioChoice.of(args).argv()


def check_scenario(args: argparse.Namespace) -> int:
    """The fleet's size, from the scenario as every process will build it; bad input exits 2
    before any namespace is made."""
    from fleetlink.options import scenario_from_args
    from ildmpc.scenario import ScenarioError

    try:
        return scenario_from_args(args).n
    except ScenarioError as exc:
        fail(EXIT_BAD_INPUT, str(exc))
    except ValueError as exc:  # a generated formation that cannot be built
        fail(EXIT_BAD_INPUT, f"--robots/--graph: {exc}")


def python(*argv: str) -> list[str]:
    return [sys.executable, *argv]


def wait_for(proc: subprocess.Popen, name: str, timeout: float) -> int:
    try:
        return proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        raise TimeoutError(f"{name} did not finish within {timeout:g} s") from None


def run_across(args: argparse.Namespace, lan: Lan, procs: Processes, out: Path) -> Path:
    """The fleet across the namespaces; returns the run directory."""
    scenario = scenario_argv(args)
    deployment, run = out / "deployment", out / "netns"
    secure = python("-m", "fleetlink.secure", *scenario, "--run-id", lan.tag)
    subprocess.run(
        [*secure, "--out", str(deployment)], check=True, capture_output=True, text=True, cwd=REPO
    )
    robots = ",".join(str(r) for h in lan.hosts for r in h.robots)
    endpoint = f"tcp/{HUB_ADDRESS}:{PORT}"
    launch = python("-m", "orchestrator", "launch", *scenario, *launch_options(args))
    launch += ["--deployment", str(deployment), "--listen", endpoint]
    launch += ["--remote-agents", robots, "--out", str(run), "--no-dashboard"]
    orchestrator = procs.start(
        "orchestrator", lan.hub.name, launch, out / "logs" / "orchestrator.log"
    )
    lan.hub.pids["orchestrator"] = orchestrator.pid
    agents = []
    for host in lan.hosts:
        for robot in host.robots:
            argv = python("-m", "agents", "--robot", str(robot), "--connect", endpoint)
            argv += ["--run-id", lan.tag, *scenario]
            argv += ["--zenoh-config", str(deployment / f"robot{robot}.json5")]
            argv += ["--key-file", str(deployment / f"robot{robot}.keys")]
            agent = procs.start(
                f"agent {robot}", host.name, argv, out / "logs" / f"agent{robot}.log"
            )
            host.pids[f"agent {robot}"] = agent.pid
            agents.append((robot, agent))
    (out / "hosts.json").write_text(json.dumps(lan.as_dict(), indent=2) + "\n")
    print(f"fleet of {len(agents)} robots across {len(lan.hosts)} hosts, router at {endpoint}")
    for host in lan.hosts:
        print(f"  {host.name} ({host.address}): robots {', '.join(map(str, host.robots))}")
    code = wait_for(orchestrator, "the orchestrator", args.timeout)
    if code != 0:
        raise RuntimeError(f"the orchestrator exited with {code}: see {out}/logs/orchestrator.log")
    for robot, agent in agents:  # at the run's end each agent gets `control` stop
        code = wait_for(agent, f"agent {robot}", STOP_GRACE_S)
        if code != 0:
            raise RuntimeError(f"agent {robot} exited with {code}: see {out}/logs/agent{robot}.log")
    return run


def run_one_host(args: argparse.Namespace, lan: Lan, procs: Processes, out: Path) -> Path:
    """The same fleet with every process in the hub, over its loopback."""
    run = out / "one-host"
    launch = python("-m", "orchestrator", "launch", *scenario_argv(args), *launch_options(args))
    launch += ["--listen", f"tcp/127.0.0.1:{PORT}", "--run-id", f"{lan.tag}-one"]
    launch += ["--out", str(run), "--no-dashboard"]
    proc = procs.start("one-host orchestrator", lan.hub.name, launch, out / "logs" / "one-host.log")
    code = wait_for(proc, "the one-host run", args.timeout)
    if code != 0:
        raise RuntimeError(f"the one-host run exited with {code}: see {out}/logs/one-host.log")
    return run


def launch_options(args: argparse.Namespace) -> list[str]:
    argv = ["--controller", args.controller]
    if args.iterations is not None:
        argv += ["--iterations", str(args.iterations)]
    return argv


def phi(run: Path) -> list[float]:
    summary = json.loads((run / "summary.json").read_text())
    return [float(it["phi"]) for it in summary["iterations"]]


def compare(across: list[float], one: list[float]) -> bool:
    print(f"{'q':>3}  {'Φ across hosts':>16}  {'Φ on one host':>16}  {'rel. diff':>9}")
    worst = 0.0 if len(across) == len(one) else math.inf
    for q, (a, b) in enumerate(zip(across, one, strict=False)):
        diff = abs(a - b) / max(abs(a), abs(b), 1e-300)
        worst = max(worst, diff)
        print(f"{q:>3}  {a:>16.6f}  {b:>16.6f}  {diff:>9.1e}")
    same = worst <= SAME_PHI
    verdict = "the same Φ" if same else "DIFFERENT Φ"
    print(
        f"{verdict}: {len(across)} and {len(one)} iterations, worst relative difference "
        f"{worst:.1e} (allowed {SAME_PHI:g})"
    )
    return same


def parser() -> argparse.ArgumentParser:
    from fleetlink.options import add_scenario_options
    from orchestrator.cli import OneLineParser

    p = OneLineParser(
        prog="netns_fleet",
        description="Run a fleet across Linux network namespaces joined by veth pairs.",
    )
    add_scenario_options(p)  # and --out: a new directory for the runs
    p.add_argument("--hosts", type=int, default=3, help="robot hosts (default 3)")
    p.add_argument(
        "--tag",
        default=f"ildmpc{os.getpid()}",
        help="namespace prefix and run id (default: ildmpc<pid>)",
    )
    p.add_argument("--timeout", type=float, default=900.0, help="seconds per run (default 900)")
    p.add_argument("--no-compare", action="store_true", help="skip the one-host run")
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    if not re.fullmatch(r"[A-Za-z0-9]{1,32}", args.tag):
        fail(EXIT_BAD_INPUT, f"--tag: {args.tag!r} must be 1–32 of A–Z a–z 0–9")
    if not 1 <= args.hosts <= 200:
        fail(EXIT_BAD_INPUT, f"--hosts: {args.hosts} is not 1 … 200")
    if args.out is None:
        fail(EXIT_BAD_INPUT, "--out: give a new directory for the runs")
    args.out = Path(args.out)
    if args.out.exists():
        fail(EXIT_BAD_INPUT, f"--out: {args.out} exists; give a new directory")
    robots = check_scenario(args)
    if shutil.which("ip") is None:
        fail(EXIT_NO_NAMESPACES, "no `ip` (iproute2) on this machine: cannot make namespaces")
    if hasattr(os, "geteuid") and os.geteuid() != 0:
        fail(EXIT_NO_NAMESPACES, "network namespaces need root (CAP_NET_ADMIN, CAP_SYS_ADMIN)")

    def terminated(signum: int, _frame: object) -> NoReturn:
        raise Terminated(signal.Signals(signum).name)

    signal.signal(signal.SIGTERM, terminated)
    signal.signal(signal.SIGINT, terminated)
    lan = Lan.plan(args.tag, min(args.hosts, robots), robots)
    procs = Processes()
    out = args.out.resolve()
    out.mkdir(parents=True)
    try:
        try:
            lan.build()
        except Unavailable as exc:
            fail(EXIT_NO_NAMESPACES, f"cannot make network namespaces here: {exc}")
        across = run_across(args, lan, procs, out)
        if args.no_compare:
            print(f"done: {across}/summary.json")
            return EXIT_OK
        one = run_one_host(args, lan, procs, out)
        return EXIT_OK if compare(phi(across), phi(one)) else EXIT_DIFFERENT
    except (RuntimeError, TimeoutError, subprocess.CalledProcessError) as exc:
        detail = getattr(exc, "stderr", None) or ""
        print(f"netns_fleet: {exc} {detail.strip()}".rstrip(), file=sys.stderr)
        return EXIT_DIFFERENT
    except Terminated as exc:
        print(f"netns_fleet: {exc}: stopped every process, deleted the namespaces", file=sys.stderr)
        return 128 + signal.Signals[str(exc)].value
    finally:
        # A second Ctrl-C or SIGTERM must not cut the clean-up short.
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        procs.stop()
        lan.delete()


if __name__ == "__main__":
    sys.exit(main())
