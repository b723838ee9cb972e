"""The orchestrator's side of the networked run: the embedded router, the child processes,
supervision, and the iteration loop over the `control` key.

`Fleet.run()` opens a Zenoh session in router mode on loopback, spawns the plant emulator
and one agent per robot (subprocess: never a fork after Zenoh has started), waits until
each has declared its liveliness token, then runs the Schedule: per iteration it publishes
`control` start, collects the states (from the plant) and the commands (from the agents),
builds the `Iteration`, evaluates Φ, stores it (one transaction) and serves it on the
`memory/<i>/<q>` queryable. A child that exits or loses its liveliness fails the run at
once; every child is gone when `run` returns or raises, whatever the reason.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from ildmpc.iteration import IterationSpec, Schedule
from ildmpc.memory import Iteration, RobotTrajectory
from ildmpc.radio import COUNTERS
from ildmpc.scenario import Scenario
from ildmpc.simulate import RunResult
from ildmpc.wire import (
    ABORT,
    CMD,
    RANGE,
    STALE,
    START,
    STATE,
    STOP,
    Keys,
    Limits,
    Rejected,
    Rejections,
    decode_cmd,
    decode_state,
    encode_control,
    encode_memory,
)
from orchestrator.store import IterationStore
from orchestrator.zenoh_util import Deadline, EventQueue, free_endpoint, zenoh_config

log = logging.getLogger("orchestrator.fleet")

_BLOCK = zenoh.CongestionControl.BLOCK
# Single-threaded numerics in the children: n + 1 processes already share the cores.
_CHILD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


class FleetFailure(RuntimeError):
    """The networked run cannot go on (a child died, hung or never came up)."""


class ListenError(FleetFailure):
    """The router could not listen on the endpoint it was given."""


@dataclass
class FleetConfig:
    scenario: Scenario
    scenario_argv: list[str]  # makes a child build exactly `scenario`
    controller: str
    iterations: int
    run_id: str
    listen: str | None = None  # None: tcp/127.0.0.1:<a free port>
    zenoh_config: Path | None = None
    realtime: bool = False
    relay: bool = False
    radio: Path | None = None  # the radio's impairments for the plant (implies the relay)
    plan_timeout: float = 2.0
    cmd_timeout: float = 2.0
    startup_timeout: float = 60.0
    stall_timeout: float = 30.0  # no new state for this long: the run is hung
    cmd_grace: float = 2.0  # after the last state, wait this long for missing commands
    verbose: int = 0


@dataclass
class Child:
    name: str  # "plant", "agent 3"
    token: str  # its liveliness key
    proc: subprocess.Popen
    returncode: int | None = None


@dataclass
class _Collector:
    """One iteration's trajectories as they come in."""

    n: int
    samples: int
    x: np.ndarray = field(init=False)
    rho: np.ndarray = field(init=False)
    u: np.ndarray = field(init=False)
    held: np.ndarray = field(init=False)
    solve_ms: np.ndarray = field(init=False)
    residual: np.ndarray = field(init=False)
    got_state: np.ndarray = field(init=False)
    got_cmd: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        n, t = self.n, self.samples
        self.x = np.zeros((n, t + 1, 3))
        self.rho = np.zeros((n, t + 1))
        self.u = np.zeros((n, t, 2))
        self.held = np.zeros((n, t), dtype=bool)
        self.solve_ms = np.zeros((n, t))
        self.residual = np.zeros((n, t))
        self.got_state = np.zeros((n, t + 1), dtype=bool)
        self.got_cmd = np.zeros((n, t), dtype=bool)
        self.failed = [0] * n
        self.stale = [0] * n
        self.predicted = [0] * n
        self.radio: list[Counter[str]] = [Counter() for _ in range(n)]
        self.rejected = [0] * n
        self.states_left = n * (t + 1)
        self.cmds_left = n * t

    def trajectories(self) -> list[RobotTrajectory]:
        return [
            RobotTrajectory(
                x=self.x[i].copy(),
                rho=self.rho[i].copy(),
                u=self.u[i].copy(),
                solve_ms=self.solve_ms[i].copy(),
                terminal_residual=self.residual[i].copy(),
                failed_solves=self.failed[i],
                stale_plans=self.stale[i],
                states_predicted=self.predicted[i],
                **{name: self.radio[i][name] for name in COUNTERS},
                held_commands=int(self.held[i].sum()),
                messages_rejected=self.rejected[i],
            )
            for i in range(self.n)
        ]


class Fleet:
    """One networked run. Use `run()` once."""

    def __init__(self, config: FleetConfig, store: IterationStore) -> None:
        self.config = config
        self.store = store
        self.scenario = config.scenario
        self.n = config.scenario.n
        self.limits = Limits.of(config.scenario)
        self.keys = Keys(config.run_id)
        self.events = EventQueue()
        self.rejections = Rejections("orchestrator", log)
        self.children: list[Child] = []
        self.endpoint = ""
        self.session: zenoh.Session | None = None
        self._declared: list = []
        self._control: zenoh.Publisher | None = None
        self._phase = "start-up"
        self._sample_ms: list[float] = []

    # ------------------------------------------------------------------ the run

    def run(
        self,
        *,
        on_ready: Callable[[str], None] = lambda endpoint: None,
        on_iteration: Callable[[Iteration], None] = lambda it: None,
    ) -> RunResult:
        start = time.perf_counter()
        cfg = self.config
        result = RunResult(self.scenario, cfg.controller)
        try:
            self._open()
            on_ready(self.endpoint)
            self._spawn()
            self._wait_until_alive()
            schedule = Schedule(self.scenario, cfg.controller, cfg.iterations)
            while (spec := schedule.next(result.iterations)) is not None:
                it = self._run_iteration(spec)
                self.store.save_iteration(it)
                result.iterations.append(it)
                on_iteration(it)
            result.converged = schedule.converged(result.iterations)
            self._stop()
        finally:
            with _signals_deferred():
                self._shutdown()
        result.wall_s = time.perf_counter() - start
        return result

    @property
    def sample_ms(self) -> list[float]:
        """Wall time of each lockstep sample: plant's states for k in → every state k+1 in
        at the orchestrator (which includes every command for k reaching the plant)."""
        return self._sample_ms

    # ------------------------------------------------------------------ set-up

    def _open(self) -> None:
        cfg = self.config
        attempts = 1 if cfg.listen else 3
        for attempt in range(attempts):
            endpoint = cfg.listen or free_endpoint()
            conf = zenoh_config(mode="router", listen=endpoint, base=cfg.zenoh_config)
            try:
                self.session = zenoh.open(conf)
            except zenoh.ZError as exc:
                if cfg.listen or attempt == attempts - 1:
                    raise ListenError(f"cannot listen on {endpoint}: {exc}") from None
                continue
            self.endpoint = endpoint
            break
        s, keys, ev = self.session, self.keys, self.events
        assert s is not None
        self._declared = [
            s.liveliness().declare_subscriber(
                f"{keys.prefix}/alive/**", ev.liveliness_handler(), history=True
            ),
            s.declare_queryable(f"{keys.prefix}/memory/*/*", lambda query: ev.put("query", query)),
        ]
        # Every state and command of every sample passes here: through channels drained
        # by threads of ours, not callbacks, which would hold up the router's routing.
        for tag in (STATE, CMD):
            sub = s.declare_subscriber(keys.robots(tag), zenoh.handlers.FifoChannel(1 << 16))
            self._declared.append(sub)
            ev.drain(tag, sub)
        self._control = s.declare_publisher(keys.control, congestion_control=_BLOCK)
        self._declared.append(self._control)
        self._declared.append(s.liveliness().declare_token(keys.alive("orchestrator")))
        log.info("router listening on %s, keys under %s/", self.endpoint, keys.prefix)

    def _child_argv(self, module: str, *extra: str) -> list[str]:
        cfg = self.config
        argv = [sys.executable, "-m", module, *extra, "--connect", self.endpoint]
        argv += ["--run-id", cfg.run_id, *cfg.scenario_argv]
        if cfg.relay or cfg.radio is not None:
            argv.append("--relay")
        if cfg.verbose:
            argv.append("-" + "v" * cfg.verbose)
        return argv

    def _spawn(self) -> None:
        cfg = self.config
        env = {**os.environ, **_CHILD_ENV}
        plant = self._child_argv("plant", "--cmd-timeout", str(cfg.cmd_timeout))
        if cfg.radio is not None:
            plant += ["--radio", str(cfg.radio)]
        if cfg.realtime:
            plant.append("--realtime")
        todo = [("plant", self.keys.alive("plant"), plant)]
        for i in range(self.n):
            argv = self._child_argv(
                "agents", "--robot", str(i + 1), "--plan-timeout", str(cfg.plan_timeout)
            )
            todo.append((f"agent {i + 1}", self.keys.alive("agent", i), argv))
        for name, token, argv in todo:
            proc = subprocess.Popen(
                argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, env=env
            )
            child = Child(name, token, proc)
            self.children.append(child)
            threading.Thread(
                target=self._watch, args=(child,), name=f"watch {name}", daemon=True
            ).start()
            log.debug("started %s (pid %d)", name, proc.pid)

    def _watch(self, child: Child) -> None:
        self.events.put("exit", child.name, child.proc.wait())

    def _wait_until_alive(self) -> None:
        waiting = {c.token: c.name for c in self.children}
        deadline = Deadline(self.config.startup_timeout)
        while waiting:
            event = self.events.get(deadline.left())
            if event is None:
                names = ", ".join(sorted(waiting.values()))
                raise FleetFailure(f"not alive after {self.config.startup_timeout:g} s: {names}")
            if event[0] == "alive" and event[2]:
                waiting.pop(event[1], None)
            else:
                self._common(event)
        self._phase = "running"
        log.info(
            "fleet alive after %.2f s: plant and %d agents",
            self.config.startup_timeout - deadline.left(),
            self.n,
        )

    # ------------------------------------------------------------------ events

    def _common(self, event: tuple) -> None:
        """Events that mean the same in every phase: queries, deaths, stray messages."""
        tag = event[0]
        if tag == "query":
            self._answer(event[1])
        elif tag == "exit":
            self._died(event[1], event[2])
        elif tag == "alive" and not event[2]:
            child = next((c for c in self.children if c.token == event[1]), None)
            if child is not None:
                # Its exit status, if it has one, says more than the token's loss.
                with suppress(subprocess.TimeoutExpired):
                    self._died(child.name, child.proc.wait(timeout=1.0))
                raise FleetFailure(
                    f"{child.name} lost its liveliness during {self._phase} (hung or cut off)"
                )
        elif tag in ("state", "cmd"):
            self.rejections.add(event[1], Rejected(STALE, f"a {tag} between iterations"))

    def _died(self, name: str, code: int) -> None:
        for c in self.children:
            if c.name == name:
                c.returncode = code
        how = (
            f"was killed by {signal.Signals(-code).name}"
            if code < 0 and -code in signal.valid_signals()
            else f"exited with status {code}"
        )
        raise FleetFailure(f"{name} {how} during {self._phase}")

    def _answer(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        try:
            try:
                robot, q = self.keys.memory_of(key, self.n)
            except Rejected as exc:
                query.reply_err(str(exc).encode())
                return
            stored = self.store.stored_iteration(robot, q)
            if stored is None:
                query.reply_err(f"no finished iteration {q} for robot {robot + 1}".encode())
            else:
                query.reply(key, encode_memory(stored))
        finally:
            query.drop()

    # ------------------------------------------------------------------ one iteration

    def _run_iteration(self, spec: IterationSpec) -> Iteration:
        cfg = self.config
        n, samples, q = self.n, self.limits.samples, spec.q
        col = _Collector(n, samples)
        states_at = np.zeros(samples + 1, dtype=int)  # states of sample k received so far
        first_at = np.zeros(samples + 1)
        assert self._control is not None
        self._phase = f"iteration {q}"
        started = time.perf_counter()
        self._control.put(encode_control(q, START, spec=spec))
        stall = Deadline(cfg.stall_timeout)
        grace: Deadline | None = None
        while col.states_left or col.cmds_left:
            wait = stall.left() if grace is None else min(stall.left(), grace.left())
            event = self.events.get(wait)
            if event is None:
                if grace is not None and grace.passed():
                    log.warning(
                        "iteration %d: %d commands never reached the orchestrator",
                        q,
                        col.cmds_left,
                    )
                    break
                k_done = int(np.argmin(states_at == n)) if (states_at < n).any() else samples
                raise FleetFailure(
                    f"iteration {q}: no progress for {cfg.stall_timeout:g} s at sample {k_done}"
                )
            tag = event[0]
            if tag == "state":
                k = self._on_state(col, q, event[1], event[2])
                if k is not None:
                    stall = Deadline(cfg.stall_timeout)
                    states_at[k] += 1
                    if states_at[k] == 1:
                        first_at[k] = time.perf_counter()
                    if states_at[k] == n and k > 0:
                        self._sample_ms.append((time.perf_counter() - first_at[k - 1]) * 1e3)
            elif tag == "cmd":
                self._on_cmd(col, q, event[1], event[2])
            else:
                self._common(event)
            if not col.states_left and col.cmds_left and grace is None:
                grace = Deadline(cfg.cmd_grace)
        it = Iteration(q, spec.kind, spec.controller, col.trajectories(), params=dict(spec.params))
        log.info("iteration %d collected in %.2f s", q, time.perf_counter() - started)
        return it.evaluate(self.scenario)

    def _on_state(self, col: _Collector, q: int, key: str, payload: bytes) -> int | None:
        try:
            i = self.keys.robot_of(key, self.n)
            msg = decode_state(payload, i, self.limits)
            if msg.q != q or col.got_state[i, msg.k]:
                reason = RANGE if msg.q > q else STALE
                raise Rejected(reason, f"state ({msg.q}, {msg.k}) during iteration {q}")
        except Rejected as exc:
            self.rejections.add(key, exc)
            return None
        k = msg.k
        col.got_state[i, k] = True
        col.states_left -= 1
        col.x[i, k] = msg.x
        col.rho[i, k] = msg.rho
        if k > 0:
            col.u[i, k - 1] = msg.u
            col.held[i, k - 1] = msg.held
        col.rejected[i] += msg.rejected
        col.radio[i].update({name: v for name, v in msg.radio.items() if name in COUNTERS})
        return k

    def _on_cmd(self, col: _Collector, q: int, key: str, payload: bytes) -> None:
        try:
            i = self.keys.robot_of(key, self.n)
            msg = decode_cmd(payload, i, self.limits)
            if msg.q != q or col.got_cmd[i, msg.k]:
                reason = RANGE if msg.q > q else STALE
                raise Rejected(reason, f"command ({msg.q}, {msg.k}) during iteration {q}")
        except Rejected as exc:
            self.rejections.add(key, exc)
            return
        k = msg.k
        col.got_cmd[i, k] = True
        col.cmds_left -= 1
        col.solve_ms[i, k] = msg.solve_ms
        col.residual[i, k] = msg.residual
        col.failed[i] += msg.status != "solved"
        col.stale[i] += msg.stale
        col.predicted[i] += msg.predicted
        col.rejected[i] += msg.rejected

    # ------------------------------------------------------------------ the end

    def _stop(self) -> None:
        """Tell every child the run is over and wait for them to leave."""
        assert self._control is not None
        self._phase = "stop"
        self._control.put(encode_control(0, STOP, reason="run finished"))
        deadline = Deadline(10.0)
        while any(c.returncode is None for c in self.children):
            event = self.events.get(deadline.left())
            if event is None:
                log.warning("children still running 10 s after stop; terminating them")
                return
            if event[0] == "exit":
                for c in self.children:
                    if c.name == event[1]:
                        c.returncode = event[2]
                        if event[2] != 0:
                            log.warning("%s exited with status %d after stop", c.name, event[2])
            elif event[0] == "query":
                self._answer(event[1])

    def _shutdown(self) -> None:
        """Every child gone, every declaration undone, the session closed. Idempotent."""
        if self._control is not None and any(c.proc.poll() is None for c in self.children):
            with suppress(zenoh.ZError):
                self._control.put(encode_control(0, ABORT, reason="orchestrator stopping"))
        _reap(self.children)
        for entity in reversed(self._declared):
            with suppress(zenoh.ZError):
                entity.undeclare()
        self._declared = []
        self._control = None
        if self.session is not None:
            self.session.close()
            self.session = None


def _reap(children: list[Child], grace: float = 3.0) -> None:
    """Wait a moment for children to exit by themselves, then SIGTERM, then SIGKILL."""
    deadline = Deadline(grace / 2)
    for c in children:
        with suppress(subprocess.TimeoutExpired):
            c.proc.wait(timeout=deadline.left())
    running = [c for c in children if c.proc.poll() is None]
    for c in running:
        c.proc.terminate()
    deadline = Deadline(grace / 2)
    for c in running:
        try:
            c.proc.wait(timeout=deadline.left())
        except subprocess.TimeoutExpired:
            log.warning("%s (pid %d) ignored SIGTERM; killing it", c.name, c.proc.pid)
            c.proc.kill()
            c.proc.wait()


@contextmanager
def _signals_deferred() -> Iterator[None]:
    """SIGINT and SIGTERM wait until the block is done (so clean-up cannot be cut short)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: list[int] = []
    previous = {
        sig: signal.signal(sig, lambda signum, frame: pending.append(signum))
        for sig in (signal.SIGINT, signal.SIGTERM)
    }
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if pending:
            signal.raise_signal(pending[0])
