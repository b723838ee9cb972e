"""The emulated wireless medium inside the plant emulator: plans travel agent → plant →
neighbour, states plant → agent and commands agent → plant, each over its own link of the
core's `ildmpc.radio.Medium` (seeded latency, jitter, Bernoulli or Gilbert–Elliott loss).

The relay forwards a sender's bytes unchanged, so a receiver validates (and authenticates)
exactly what the sender wrote. Its clock is the plant's: in lockstep a sample *slot* —
slot k runs from the states of sample k to the plant's step to k+1, slot −1 is the start
of an iteration, when the agents' initial plans go out — and in real time seconds.

Per slot k (lockstep):

- *open*: the states of sample k go out on the state links; every state due by slot k is
  delivered (on `radio/<i>/state`), then each robot gets its **tick** (`radio/<i>/tick`),
  which names the newest state and, per source robot, the newest plan delivered to it. An
  agent decides on what its tick names and waits for nothing else, so a lost or late
  message never costs a timeout and the run is reproducible.
- *during*: each plan and command of slot k enters its links as it reaches the plant.
- *close* (every plan and command of slot k is in, or the bounded wait is over): every plan
  and command due by slot k is delivered — plans to their receivers, commands to the plant,
  which then applies, per robot, the newest command it has (the last one held if none).

So a message sent in slot s with a delay of d samples is delivered in slot s + d: a plan
made at k is used at k + 1 + d instead of k + 1, a command for k is applied at step k + d.
In real time, deliveries happen when they are due and the tick of sample k goes out with
its states: a robot decides at the start of its sample with what has arrived.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from ildmpc.radio import COMMANDS, PLANS, PLANT, STATES, Medium

PublishPlan = Callable[[int, int, bytes], None]  # (receiver, sender, payload)
PublishState = Callable[[int, bytes], None]  # (receiver, payload)
PublishTick = Callable[[int, int, dict[int, int]], None]  # (receiver, state k, {j: s})


class RadioRelay:
    """The plant's side of the medium for one run (see the module's docstring)."""

    def __init__(
        self,
        medium: Medium,
        sources: Sequence[tuple[int, ...]],  # per robot i: the robots whose plans it takes
        *,
        publish_plan: PublishPlan,
        publish_state: PublishState,
        publish_tick: PublishTick,
        command_delays: Sequence[int] = (),
    ) -> None:
        self.medium = medium
        self.n = len(sources)
        self.sources = [tuple(s) for s in sources]
        self.receivers = [
            tuple(i for i in range(self.n) if j in self.sources[i]) for j in range(self.n)
        ]
        self._publish_plan = publish_plan
        self._publish_state = publish_state
        self._publish_tick = publish_tick
        self.commands = np.zeros((self.n, 2))  # the newest command delivered, per robot
        self.command_k = [-1] * self.n  # and the sample it was sent at
        # Per robot, the delay d its agent plans for: the command sent at k is for k + d.
        self.delays = tuple(command_delays) or (0,) * self.n
        self.forwarded = 0

    def start(self, q: int) -> None:
        self.medium.start(q)
        self.commands[:] = 0.0
        self.command_k = [-1] * self.n

    # ------------------------------------------------------------------ messages in

    def plan(self, sender: int, k: int, initial: bool, payload: bytes, now: float) -> None:
        """Robot `sender` broadcast its plan (made at k; `initial`: its initial plan)."""
        index = 0 if initial else k + 1
        for to in self.receivers[sender]:
            self.medium.send(PLANS, sender, to, index, payload, now)

    def command(self, robot: int, k: int, u: Sequence[float], now: float) -> None:
        self.medium.send(COMMANDS, robot, PLANT, k, np.asarray(u, dtype=float), now)

    # ------------------------------------------------------------------ the slot clock

    def open(self, k: int, states: Sequence[bytes], now: float, *, tick: bool = True) -> None:
        """Sample k's states enter the state links; what is due is delivered; then the
        ticks (not after the iteration's last state, when nothing is decided)."""
        for i, payload in enumerate(states):
            self.medium.send(STATES, PLANT, i, k, payload, now)
        self._deliver_states(now)
        if tick:
            for i in range(self.n):
                self._publish_tick(i, self.newest_state(i), self.announced(i))

    def close(self, now: float, *, plans: bool = True) -> None:
        """The end of a slot: deliver the commands and (unless `plans` is false: after the
        last slot, when nobody decides again) the plans due by `now`."""
        if plans:
            self._deliver_plans(now)
        self._deliver_commands(now)

    def flush(self, now: float) -> None:
        """Real time: deliver whatever is due by now, on every link."""
        self._deliver_states(now)
        self._deliver_plans(now)
        self._deliver_commands(now)

    def next_due(self) -> float | None:
        return self.medium.next_due()

    # ------------------------------------------------------------------ what a tick names

    def newest_state(self, robot: int) -> int:
        newest = self.medium.newest(STATES, PLANT, robot)
        return -1 if newest is None else newest

    def announced(self, robot: int) -> dict[int, int]:
        """Per source robot j: s of the newest plan of j delivered to `robot` (−1: initial)."""
        out = {}
        for j in self.sources[robot]:
            newest = self.medium.newest(PLANS, j, robot)
            if newest is not None:
                out[j] = newest - 1
        return out

    def fresh_command(self, robot: int, k: int) -> bool:
        """The command applied at step k is robot's command for k (not held or late): the
        one it sent at k − d. Before sample d it sent none for those steps, by design."""
        d = self.delays[robot]
        return k < d or self.command_k[robot] == k - d

    # ------------------------------------------------------------------ deliveries

    def _deliver_states(self, now: float) -> None:
        for d in self.medium.due(STATES, now):
            self._publish_state(d.receiver, d.payload)

    def _deliver_plans(self, now: float) -> None:
        for d in self.medium.due(PLANS, now):
            self.forwarded += 1
            self._publish_plan(d.receiver, d.sender, d.payload)

    def _deliver_commands(self, now: float) -> None:
        for d in self.medium.due(COMMANDS, now):
            self.commands[d.sender] = d.payload
            self.command_k[d.sender] = d.index
