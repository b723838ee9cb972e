"""The emulated wireless medium: plans travel agent → plant → neighbour, link by link.

Each directed link (sender j → receiver i) has a `Link` that decides, per message, when
it is delivered or that it is lost. This issue's link is perfect (delivered at once);
latency, jitter and loss models plug in as other `Link`s without touching the relay.
The relay forwards the sender's bytes unchanged, so a receiver validates (and later
authenticates) exactly what the sender wrote.
"""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Callable
from typing import Protocol


class Link(Protocol):
    def transmit(self, now: float) -> float | None:
        """The delivery time of a message sent now, or None if it is lost."""
        ...


class PerfectLink:
    """No latency, no loss."""

    def transmit(self, now: float) -> float | None:
        return now


Publish = Callable[[int, int, bytes], None]  # (receiver, sender, payload)


class RadioRelay:
    """Forwards each plan of robot j to every robot i that listens to j, over link (j → i)."""

    def __init__(
        self,
        receivers: list[tuple[int, ...]],
        publish: Publish,
        link: Callable[[int, int], Link] = lambda sender, to: PerfectLink(),
    ) -> None:
        self._out = receivers
        self._publish = publish
        self._links = {(j, i): link(j, i) for j, to in enumerate(receivers) for i in to}
        self._pending: list[tuple[float, int, int, int, bytes]] = []
        self._seq = itertools.count()
        self.forwarded = 0
        self.lost = 0

    def send(self, sender: int, payload: bytes, now: float) -> None:
        """Robot `sender` broadcast `payload` at `now`: deliver now, later or never."""
        for to in self._out[sender]:
            due = self._links[(sender, to)].transmit(now)
            if due is None:
                self.lost += 1
            elif due <= now:
                self._deliver(to, sender, payload)
            else:
                heapq.heappush(self._pending, (due, next(self._seq), to, sender, payload))

    def next_due(self) -> float | None:
        return self._pending[0][0] if self._pending else None

    def flush(self, now: float) -> None:
        """Deliver every delayed message whose time has come, in order of due time."""
        while self._pending and self._pending[0][0] <= now:
            _, _, to, sender, payload = heapq.heappop(self._pending)
            self._deliver(to, sender, payload)

    def clear(self) -> None:
        """Drop what is in flight (a new iteration starts from a quiet medium)."""
        self._pending.clear()

    def _deliver(self, to: int, sender: int, payload: bytes) -> None:
        self.forwarded += 1
        self._publish(to, sender, payload)
