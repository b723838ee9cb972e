"""Opt-in timestamps of a lockstep sample's path through the fleet (benchmarks/fleet.py).

With `ILDMPC_TRACE=DIR` in its environment (children inherit it from `launch`), a process
keeps `(mark, robot, q, k, monotonic ns)` records in memory and writes them to
`DIR/<role>-<pid>.json` when it exits. CLOCK_MONOTONIC is one clock for every process of
the machine, so marks of different processes can be subtracted. Without the variable the
process has no Trace (None) and each mark point costs one `is not None` test.

Marks: the plant's `states_out` (before its first state put of
sample k), `cmd_cb` (a command's callback ran), `cmd_ok` (decoded and authenticated),
`step` (the step starts); with the radio relay also `plan_cb`/`plan_ok` (a plan of the
open slot), `relay_begin`/`relay_end` (the slot close). An agent's `state_cb`, `state_deq`
(its main thread took the event), `state_ok` — of the plant's state, or with the relay of
its radio copy — then with the relay `tick_ok` (its tick accepted), `solve_begin` (its
plans are in), `solve_end`, `cmd_put` (before the command's put), `plan_put` (before the
plan's).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

ENV = "ILDMPC_TRACE"


class Trace:
    """One process's marks, written once at the end."""

    def __init__(self, directory: Path, role: str) -> None:
        self.path = directory / f"{role}-{os.getpid()}.json"
        self.records: list[tuple[str, int, int, int, int]] = []

    def mark(self, name: str, robot: int, q: int, k: int, t_ns: int | None = None) -> None:
        self.records.append((name, robot, q, k, time.monotonic_ns() if t_ns is None else t_ns))

    def write(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.path.write_text(json.dumps(self.records))


def trace_from_env(role: str) -> Trace | None:
    directory = os.environ.get(ENV)
    return None if not directory else Trace(Path(directory), role)


def read_traces(directory: Path) -> list[tuple[str, int, int, int, int]]:
    """Every process's records in `directory`."""
    records: list[tuple[str, int, int, int, int]] = []
    for path in sorted(directory.glob("*.json")):
        records.extend(tuple(r) for r in json.loads(path.read_text()))
    return records
