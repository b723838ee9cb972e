"""The plant's radio relay in one process: the slot clock of docs/protocol.md §6 — what a
plan, a state or a command sent in slot s with a delay of d samples does (it is delivered
in slot s + d), what the ticks announce, and that a link forwards the sender's bytes
unchanged."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ildmpc.radio import PLANS, LinkModel, Medium, RadioConfig
from ildmpc.scenario import load_scenario
from plant.radio import RadioRelay

SCENARIO = dataclasses.replace(load_scenario("lane-change"), samples=20)
# Three robots' worth of graph: 0 takes 1's plans, 1 takes 0's and 2's, 2 takes nobody's.
SOURCES = [(1,), (0, 2), ()]


class Wire:
    """What the relay published, in order."""

    def __init__(self) -> None:
        self.plans: list[tuple[int, int, bytes]] = []
        self.states: list[tuple[int, bytes]] = []
        self.ticks: list[tuple[int, int, dict[int, int]]] = []


def relay_with(config: RadioConfig, *, realtime: bool = False) -> tuple[RadioRelay, Wire]:
    wire = Wire()
    relay = RadioRelay(
        Medium(config, SCENARIO, realtime=realtime),
        SOURCES,
        publish_plan=lambda to, sender, p: wire.plans.append((to, sender, p)),
        publish_state=lambda to, p: wire.states.append((to, p)),
        publish_tick=lambda to, state, plans: wire.ticks.append((to, state, dict(plans))),
    )
    relay.start(0)
    return relay, wire


def test_a_perfect_radio_delivers_every_plan_at_the_end_of_its_slot_unchanged() -> None:
    relay, wire = relay_with(RadioConfig())
    relay.plan(0, 0, True, b"initial plan of robot 1", now=-1)
    relay.plan(2, 0, True, b"initial plan of robot 3", now=-1)
    assert wire.plans == []  # nothing before the slot closes
    relay.close(now=-1)
    assert wire.plans == [(1, 0, b"initial plan of robot 1"), (1, 2, b"initial plan of robot 3")]
    relay.open(0, [b"s1", b"s2", b"s3"], now=0)
    assert wire.states == [(0, b"s1"), (1, b"s2"), (2, b"s3")]
    assert wire.ticks == [(0, 0, {}), (1, 0, {0: -1, 2: -1}), (2, 0, {})]
    relay.plan(1, 0, False, b"plan of robot 2 at 0", now=0)
    relay.command(1, 0, [0.5, -0.5], now=0)
    relay.close(now=0)
    assert wire.plans[-1] == (0, 1, b"plan of robot 2 at 0")
    assert relay.fresh_command(1, 0) and not relay.fresh_command(0, 0)
    np.testing.assert_array_equal(relay.commands[1], [0.5, -0.5])
    assert relay.announced(0) == {1: 0}


def test_a_plan_made_at_k_with_a_delay_of_d_samples_is_delivered_in_slot_k_plus_d() -> None:
    relay, wire = relay_with(RadioConfig(default=LinkModel(latency_ms=200)))  # Δt = 100 ms
    relay.plan(1, 3, False, b"made at 3", now=3)
    for slot in (3, 4):
        relay.close(now=slot)
        assert wire.plans == []
        assert relay.medium.newest(PLANS, 1, 0) is None
    relay.close(now=5)
    assert wire.plans == [(0, 1, b"made at 3")]
    assert relay.announced(0) == {1: 3}
    assert relay.medium.take_counts(0) == {"plans_late": 1}


def test_states_and_commands_are_impaired_only_when_asked() -> None:
    slow = LinkModel(latency_ms=100)
    relay, wire = relay_with(RadioConfig(default=slow))  # plans only (the default)
    relay.open(0, [b"a", b"b", b"c"], now=0)
    relay.command(0, 0, [1.0, 0.0], now=0)
    relay.close(now=0)
    assert len(wire.states) == 3 and relay.fresh_command(0, 0)

    relay, wire = relay_with(RadioConfig(impair=frozenset({"states", "commands"}), default=slow))
    relay.open(0, [b"a", b"b", b"c"], now=0)
    assert wire.states == [] and [t[1] for t in wire.ticks] == [-1, -1, -1]
    relay.command(0, 0, [1.0, 0.0], now=0)
    relay.close(now=0)
    assert not relay.fresh_command(0, 0)  # the plant holds: the command for 0 is late
    relay.open(1, [b"a1", b"b1", b"c1"], now=1)
    assert wire.states == [(0, b"a"), (1, b"b"), (2, b"c")]  # sample 0's, one slot late
    assert [t[1] for t in wire.ticks[3:]] == [0, 0, 0]
    relay.command(0, 1, [0.0, 1.0], now=1)
    relay.close(now=1)
    assert relay.command_k[0] == 0  # at step 1 the plant applies the command for 0
    np.testing.assert_array_equal(relay.commands[0], [1.0, 0.0])


def test_lost_messages_are_never_delivered_and_counted_per_robot() -> None:
    relay, wire = relay_with(
        RadioConfig(impair=frozenset({"plans", "commands"}), default=LinkModel(loss=1.0))
    )
    relay.plan(1, 0, False, b"lost", now=0)
    relay.command(2, 0, [1.0, 1.0], now=0)
    relay.close(now=10)
    assert wire.plans == [] and relay.command_k == [-1, -1, -1]
    assert relay.medium.take_counts(0) == {"plans_lost": 1}
    assert relay.medium.take_counts(2) == {"commands_lost": 1}
    assert relay.medium.take_counts(2) == {}  # counts are taken once


def test_an_overtaken_plan_is_not_delivered() -> None:
    """Under jitter a later plan can arrive first; the older one would be stale."""
    relay, _ = relay_with(RadioConfig())
    medium = relay.medium
    medium.send(PLANS, 1, 0, 2, b"old", now=0.0)
    medium.send(PLANS, 1, 0, 3, b"new", now=-1.0)
    assert [d.payload for d in medium.due(PLANS, 0.0)] == [b"new"]
    assert medium.newest(PLANS, 1, 0) == 3


def test_real_time_delays_are_in_seconds() -> None:
    relay, wire = relay_with(RadioConfig(default=LinkModel(latency_ms=30)), realtime=True)
    relay.plan(1, 0, False, b"p", now=10.0)
    relay.flush(10.029)
    assert wire.plans == []
    assert relay.next_due() == pytest.approx(10.030)
    relay.flush(10.031)
    assert wire.plans == [(0, 1, b"p")]
