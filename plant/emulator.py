"""The plant emulator: the fleet's true dynamics behind Zenoh, stepped in lockstep.

Per iteration (a `control` start message): reset every robot to its initial state and
publish the sample-0 states; then, per sample k, wait for every robot's command for k (a
bounded wait: a robot whose command is missing at the deadline keeps its last one),
apply them all at once with `ildmpc.model.Plant.step`, and publish the sample-(k+1)
states. `--realtime` steps at Δt of wall-clock time instead of as soon as every command
is in. With `--relay`, plans travel through the plant (the emulated radio, plant/radio.py).
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from collections.abc import Sequence

import numpy as np
import zenoh

from ildmpc.model import Plant
from ildmpc.scenario import Scenario
from ildmpc.wire import (
    CMD,
    PLAN,
    RANGE,
    STALE,
    START,
    Keys,
    Limits,
    Rejected,
    Rejections,
    decode_cmd,
    decode_control,
    decode_plan,
    encode_state,
    plan_receivers,
)
from orchestrator.zenoh_util import (
    EXIT_BAD_INPUT,
    EXIT_FAILURE,
    EXIT_OK,
    Deadline,
    EventQueue,
    OneLineParser,
    add_child_scenario_arguments,
    add_zenoh_arguments,
    child_scenario,
    run_main,
    zenoh_config,
)
from plant.radio import RadioRelay

log = logging.getLogger("plant")

_BLOCK = zenoh.CongestionControl.BLOCK


class PlantEmulator:
    """The plant's state machine; `handle` takes one event, `tick` runs due work."""

    def __init__(
        self,
        scenario: Scenario,
        keys: Keys,
        session: zenoh.Session,
        *,
        cmd_timeout: float,
        realtime: bool,
        relay: bool,
    ) -> None:
        self.scenario = scenario
        self.keys = keys
        self.limits = Limits.of(scenario)
        self.n, self.samples = scenario.n, scenario.samples
        self.cmd_timeout = cmd_timeout
        self.realtime = realtime
        self.plant = Plant(scenario)
        self.rejections = Rejections("plant", log)
        self.rejected = [0] * self.n  # per robot, since its last state message
        self.state_pubs = [
            session.declare_publisher(keys.state(i), congestion_control=_BLOCK)
            for i in range(self.n)
        ]
        self.relay: RadioRelay | None = None
        self.publishers: list[zenoh.Publisher] = list(self.state_pubs)
        if relay:
            radio_pubs = {
                (i, j): session.declare_publisher(keys.radio(i, j), congestion_control=_BLOCK)
                for j in range(self.n)
                for i in plan_receivers(scenario, j)
            }
            self.publishers += radio_pubs.values()
            self.relay = RadioRelay(
                [plan_receivers(scenario, j) for j in range(self.n)],
                lambda to, sender, payload: radio_pubs[(to, sender)].put(payload),
            )
        self.q = -1  # the iteration being run (or last run)
        self.k = 0
        self.active = False
        self.done = False
        self.inputs = np.zeros((self.n, 2))
        self.applied = np.zeros((self.n, 2))
        self.held = [False] * self.n
        self.got = [False] * self.n
        self.count = 0
        self.deadline: Deadline | None = None
        self.t0 = 0.0
        self.held_total = 0

    # ------------------------------------------------------------------ events

    def handle(self, event: tuple) -> None:
        tag = event[0]
        if tag == "cmd":
            self._on_cmd(event[1], event[2])
        elif tag == "plan":
            self._on_plan(event[1], event[2])
        elif tag == "control":
            self._on_control(event[1], event[2])
        elif tag == "alive" and not event[2]:
            log.error("the orchestrator is gone; stopping")
            self.done = True

    def _reject(self, key: str, exc: Rejected, robot: int | None = None) -> None:
        self.rejections.add(key, exc)
        if robot is not None:
            self.rejected[robot] += 1

    def _on_control(self, key: str, payload: bytes) -> None:
        try:
            msg = decode_control(payload)
            if msg.command == START and msg.q <= self.q:
                raise Rejected(STALE, f"start of iteration {msg.q}, already at {self.q}")
        except Rejected as exc:
            self._reject(key, exc)
            return
        if msg.command == START:
            self._start(msg.q)
        else:
            log.info("control: %s (%s)", msg.command, msg.reason)
            self.done = True

    def _on_cmd(self, key: str, payload: bytes) -> None:
        robot = None
        try:
            robot = self.keys.robot_of(key, self.n)
            msg = decode_cmd(payload, robot, self.limits)
            if not self.active or (msg.q, msg.k) != (self.q, self.k) or self.got[robot]:
                if (msg.q, msg.k) <= (self.q, self.k):
                    raise Rejected(STALE, f"command for ({msg.q}, {msg.k}) at ({self.q}, {self.k})")
                raise Rejected(RANGE, f"command for ({msg.q}, {msg.k}) ahead of the plant")
        except Rejected as exc:
            self._reject(key, exc, robot)
            return
        self.inputs[robot] = msg.u
        self.got[robot] = True
        self.count += 1
        if self.count == self.n and not self.realtime:
            self._step()

    def _on_plan(self, key: str, payload: bytes) -> None:
        robot = None
        try:
            robot = self.keys.robot_of(key, self.n)
            decode_plan(payload, robot, self.limits)
        except Rejected as exc:
            self._reject(key, exc, robot)
            return
        if self.relay is not None:
            self.relay.send(robot, payload, time.monotonic())

    # ------------------------------------------------------------------ stepping

    def timeout(self) -> float | None:
        """How long the main loop may wait for the next event."""
        waits = []
        if self.active and self.deadline is not None:
            waits.append(self.deadline.left())
        if self.relay is not None and (due := self.relay.next_due()) is not None:
            waits.append(max(0.0, due - time.monotonic()))
        return min(waits) if waits else None

    def tick(self) -> None:
        """Run what is due: delayed radio deliveries, a step whose wait is over."""
        if self.relay is not None:
            self.relay.flush(time.monotonic())
        if self.active and self.deadline is not None and self.deadline.passed():
            self._step()

    def _start(self, q: int) -> None:
        if self.active:
            log.warning("iteration %d starts before iteration %d finished", q, self.q)
        self.q, self.k, self.active = q, 0, True
        self.plant.reset()
        self.applied[:] = 0.0
        self.held = [False] * self.n
        if self.relay is not None:
            self.relay.clear()
        self.t0 = time.monotonic()
        self._publish_states(self.plant.x, self.plant.rho)

    def _publish_states(self, x: np.ndarray, rho: np.ndarray) -> None:
        q, k = self.q, self.k
        for i, pub in enumerate(self.state_pubs):
            rejected, self.rejected[i] = self.rejected[i], 0
            pub.put(
                encode_state(
                    i, q, k, x[i], rho[i], self.applied[i], held=self.held[i], rejected=rejected
                )
            )
        if k < self.samples:
            self.got = [False] * self.n
            self.count = 0
            if self.realtime:
                self.deadline = Deadline(self.t0 + (k + 1) * self.scenario.dt - time.monotonic())
            else:
                self.deadline = Deadline(self.cmd_timeout)
        else:
            self.active = False
            self.deadline = None

    def _step(self) -> None:
        """Apply every command for sample k (holding missing ones) and publish k+1."""
        for i in range(self.n):
            self.held[i] = not self.got[i]
            if self.held[i]:
                self.inputs[i] = self.applied[i]  # hold the last command ([0, 0] at k = 0)
                self.held_total += 1
                log.debug("iteration %d sample %d: holding robot %d", self.q, self.k, i + 1)
        x, rho = self.plant.step(self.k, self.inputs)
        self.applied[:] = self.inputs
        self.k += 1
        self._publish_states(x, rho)


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog="python -m plant", description="The plant emulator of the fleet.")
    add_zenoh_arguments(p)
    add_child_scenario_arguments(p)
    p.add_argument(
        "--cmd-timeout",
        type=float,
        default=2.0,
        help="lockstep: seconds to wait for a sample's commands before holding (default 2)",
    )
    p.add_argument("--realtime", action="store_true", help="step at Δt of wall-clock time")
    p.add_argument("--relay", action="store_true", help="carry plans over the radio relay")
    p.add_argument("-v", "--verbose", action="count", default=0)
    return p


def serve(args: argparse.Namespace) -> int:
    scenario = child_scenario(args)
    try:
        keys = Keys(args.run_id or "default")
    except ValueError as exc:
        print(f"python -m plant: error: --run-id: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    events = EventQueue()
    conf = zenoh_config(mode="client", connect=args.connect, base=args.zenoh_config)
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        log.error("cannot connect to %s: %s", args.connect, exc)
        return EXIT_FAILURE
    with session:
        emulator = PlantEmulator(
            scenario,
            keys,
            session,
            cmd_timeout=args.cmd_timeout,
            realtime=args.realtime,
            relay=args.relay,
        )
        subs = [
            session.declare_subscriber(keys.control, events.sample_handler("control")),
            session.declare_subscriber(keys.robots(CMD), events.sample_handler("cmd")),
            session.liveliness().declare_subscriber(
                keys.alive("orchestrator"), events.liveliness_handler(), history=True
            ),
        ]
        if args.relay:
            subs.append(
                session.declare_subscriber(keys.robots(PLAN), events.sample_handler("plan"))
            )
        token = session.liveliness().declare_token(keys.alive("plant"))
        try:
            while not emulator.done:
                event = events.get(emulator.timeout())
                if event is not None:
                    emulator.handle(event)
                emulator.tick()
        finally:
            token.undeclare()
            for entity in [*subs, *emulator.publishers]:
                entity.undeclare()
        if emulator.rejections.total:
            log.warning(
                "rejected %d messages: %s",
                emulator.rejections.total,
                dict(emulator.rejections.by_reason),
            )
    return EXIT_OK


def main(argv: Sequence[str] | None = None) -> int:
    return run_main("plant", build_parser(), serve, argv)
