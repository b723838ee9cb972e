"""The orchestrator's drains (fleetlink.session.EventQueue.drain) and the null fleet of
benchmarks/pattern.py, on real Zenoh over loopback. No timing is asserted."""

from __future__ import annotations

import sys
from collections import deque
from pathlib import Path

import pytest
import zenoh

# benchmarks/ is not part of the installed package: it runs from the repository root.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.pattern import VARIANTS, Shape, run_variant
from fleetlink.session import BATCH, EventQueue, free_endpoint, unbatch, zenoh_config


def test_drain_hands_over_every_sample_once_in_order() -> None:
    endpoint = free_endpoint()
    count = 2000
    with zenoh.open(zenoh_config(mode="router", listen=endpoint)) as router:
        events = EventQueue()
        sub = router.declare_subscriber("t/robot/*/state", zenoh.handlers.FifoChannel(1 << 16))
        thread = events.drain("state", sub)
        with zenoh.open(zenoh_config(mode="client", connect=endpoint)) as client:
            pubs = [
                client.declare_publisher(
                    f"t/robot/{i}/state", congestion_control=zenoh.CongestionControl.BLOCK
                )
                for i in range(5)
            ]
            # Bursts of five, as the plant sends a sample's states: batches of several.
            for k in range(count // 5):
                for i, pub in enumerate(pubs):
                    pub.put(f"{k}:{i}".encode())
            got: list[tuple[str, str, bytes]] = []
            pending: deque = deque()
            while len(got) < count:
                if pending:
                    got.append(pending.popleft())
                    continue
                event = events.get(30.0)
                assert event is not None, f"only {len(got)} of {count} samples"
                assert event[0] == BATCH and event[1] == "state"
                got.append(unbatch(event, pending))
            assert not pending and events.get(0) is None  # nothing more than was sent
            for pub in pubs:
                pub.undeclare()
        expected = [
            ("state", f"t/robot/{i}/state", f"{k}:{i}".encode())
            for k in range(count // 5)
            for i in range(5)
        ]
        assert got == expected
        sub.undeclare()
        thread.join(timeout=10.0)
        assert not thread.is_alive()  # the undeclared subscriber ends its drain


def test_unbatch_leaves_other_events_alone() -> None:
    pending: deque = deque()
    assert unbatch(("exit", "child", 0), pending) == ("exit", "child", 0) and not pending
    assert unbatch((BATCH, "cmd", [("a", b"1"), ("b", b"2")]), pending) == ("cmd", "a", b"1")
    assert list(pending) == [("cmd", "b", b"2")]


@pytest.fixture(scope="module")
def shape() -> Shape:
    return Shape.of_lane_change()


@pytest.mark.parametrize("variant", VARIANTS, ids=[v.name for v in VARIANTS])
def test_null_fleet_runs_every_sample_of_each_variant(variant, shape: Shape) -> None:
    run = run_variant(variant, shape, warm=5, count=30)
    assert len(run["periods"]) == 30 and all(t > 0 for t in run["periods"])
    names = set(run["cpu_s"])
    assert {"router", *(f"agent {i + 1}" for i in range(5))} <= names
    assert ("plant" in names) == (not variant.plant_in_router)
    assert all(s >= 0 for s in run["cpu_s"].values())
