"""Processes and their CPU time from Linux's /proc, for the fleet benchmarks (fleet,
pattern, scale): one parser of a `stat` file and one walk of a process tree."""

from __future__ import annotations

import os
from collections import defaultdict
from pathlib import Path

CLOCK = os.sysconf("SC_CLK_TCK")  # the ticks /proc counts CPU time in


def stat(path: str | Path) -> tuple[str, int, float]:
    """(state, parent pid, utime + stime in seconds) of a /proc/<pid>/stat or
    /proc/<pid>/task/<tid>/stat file; OSError once the process or thread is gone. The
    fields are counted after the command name's closing parenthesis (a name may hold
    spaces and parentheses)."""
    text = Path(path).read_text()
    fields = text[text.rindex(")") + 2 :].split()
    return fields[0], int(fields[1]), (int(fields[11]) + int(fields[12])) / CLOCK


def cpu_s(pid: int) -> float:
    """utime + stime of a process in seconds (OSError once it is gone)."""
    return stat(f"/proc/{pid}/stat")[2]


def descendants(root: int) -> list[int]:
    """`root` and every live process below it (by parent pid), `root` first."""
    children: dict[int, list[int]] = defaultdict(list)
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                children[stat(f"/proc/{entry}/stat")[1]].append(int(entry))
            except OSError:
                continue
    found, todo = [], [root]
    while todo:
        pid = todo.pop()
        found.append(pid)
        todo += children.get(pid, [])
    return found
