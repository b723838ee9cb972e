"""The plant's radio relay: a perfect link delivers at once; a link with latency or loss
(the next issue's impairments) plugs in without touching the relay."""

from __future__ import annotations

import pytest

from plant.radio import PerfectLink, RadioRelay


class FixedDelay:
    """A link that delivers after `delay` seconds and loses every `lose_every`-th message."""

    def __init__(self, delay: float, lose_every: int = 0) -> None:
        self.delay = delay
        self.lose_every = lose_every
        self.sent = 0

    def transmit(self, now: float) -> float | None:
        self.sent += 1
        if self.lose_every and self.sent % self.lose_every == 0:
            return None
        return now + self.delay


def test_a_perfect_link_forwards_the_same_bytes_to_every_receiver_at_once() -> None:
    got: list[tuple[int, int, bytes]] = []
    relay = RadioRelay([(1, 2), (0,), ()], lambda to, sender, p: got.append((to, sender, p)))
    relay.send(0, b"plan of robot 1", now=5.0)
    relay.send(1, b"plan of robot 2", now=5.0)
    relay.send(2, b"nobody listens", now=5.0)
    assert got == [
        (1, 0, b"plan of robot 1"),
        (2, 0, b"plan of robot 1"),
        (0, 1, b"plan of robot 2"),
    ]
    assert relay.next_due() is None
    assert (relay.forwarded, relay.lost) == (3, 0)
    assert PerfectLink().transmit(3.0) == 3.0


def test_delayed_and_lost_messages() -> None:
    got: list[tuple[int, int, bytes]] = []
    links = {(0, 1): FixedDelay(0.5, lose_every=2), (1, 0): FixedDelay(0.1)}
    relay = RadioRelay(
        [(1,), (0,)], lambda to, sender, p: got.append((to, sender, p)), lambda j, i: links[(j, i)]
    )
    relay.send(0, b"a", now=0.0)  # due 0.5
    relay.send(0, b"b", now=0.1)  # lost
    relay.send(1, b"c", now=0.2)  # due 0.3
    assert got == [] and relay.lost == 1
    assert relay.next_due() == pytest.approx(0.3)
    relay.flush(0.4)
    assert got == [(0, 1, b"c")]
    relay.flush(1.0)
    assert got == [(0, 1, b"c"), (1, 0, b"a")]
    relay.send(0, b"d", now=2.0)
    relay.clear()
    relay.flush(10.0)
    assert len(got) == 2 and relay.next_due() is None
