"""Where a networked sample's time goes, against Zenoh's floor (`python -m benchmarks.fleet`).

In one run, on this machine, with its load average before and after:

1. **the floor**: a 200-byte round trip Python client → router → client → router → client
   (benchmarks/floor.py), p50/p99, and against it the **null fleet** (benchmarks/pattern.py:
   the same processes and messages per sample with no work, per variant of the message
   pattern; `--pattern-count 0` skips it);
2. **the breakdown** of a 5-robot lockstep sample (`launch --robots 5 --iterations 2`,
   lane change, ILDMPC) from the opt-in timestamps of fleetlink/trace.py (`ILDMPC_TRACE`):
   per sample k, the path that decided it — the plant's states out, the state of the robot
   whose command reached the plant last, its queue hop, decode and authentication, the wait
   for its neighbours' plans, its solve, encoding its command (and, before the plan moved
   after the command, publishing its plan), the command's delivery, the plant's queue hop
   and decode, the plant's step until the states of k+1 go out. The segments add up to the
   sample period exactly; p50/p99 of each. Then the same with `--relay`: its path takes
   the relay's copy of the state and the agent's tick, and runs through the robot whose
   later message of command and plan reached the plant last (the slot closes once every
   command and plan is in), then the relay's slot close;
3. **launch vs simulate** at defaults (`--robots 5`, the scenario's 10 learning iterations
   after its initial runs), untraced: both `wall_s`, their ratio, the lockstep sample
   p50/p99 (summary.json: first state of k → every state of k+1 at the orchestrator) and
   its ratio to the floor, Φ per iteration against simulate (0: bit for bit), and the CPU
   per sample of each process and of the orchestrator's threads (`CpuWatch`);
4. **start-up** to the first sample (`first_sample_s`: `Fleet.run()` called → the first
   state of sample 0 at the orchestrator) for 5 and more robots (`--robots-list`), the cost
   per further robot, and each run's per-robot sample cost (sample p50 / N).

Writes benchmarks/fleet_results.json and fleet_results.md. Run from the repository root;
`--tree DIR` runs another checkout's code (e.g. a `git worktree` of an older commit) with
this file's method, for before/after in one sitting.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from contextlib import closing
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks import floor, pattern, procstat
from fleetlink.options import ScenarioChoice
from fleetlink.trace import ENV, read_traces

ROOT = Path(__file__).resolve().parents[1]

# The critical path of one sample, mark to mark (fleetlink/trace.py): through the robot
# whose command reached the plant last, the one the plant's step waited for.
SEGMENTS = (
    ("state delivery", "states_out", "state_cb"),
    ("agent queue hop", "state_cb", "state_deq"),
    ("state decode and authentication", "state_deq", "state_ok"),
    ("waiting for neighbours' plans", "state_ok", "solve_begin"),
    ("solve", "solve_begin", "solve_end"),
    ("command encode", "solve_end", "cmd_put"),
    ("command delivery", "cmd_put", "cmd_cb"),
    ("plant queue hop, decode and authentication", "cmd_cb", "cmd_ok"),
    ("plant's step and state encode", "cmd_ok", "states_out+1"),
)
# With the radio relay the plant closes a slot once every command *and* every plan of it is
# in, so the path runs through the robot whose later message of the two reached the plant
# last: `last_cb`/`last_ok` are that message's marks, its command's or its plan's (an agent
# puts its command first, but at the plant the plan's callback often runs first). The
# agent's state is the relay's copy, and it decides on its tick (sent after the states).
RELAY_SEGMENTS = (
    ("state delivery (plant's states, relay's copies)", "states_out", "state_cb"),
    ("agent queue hop", "state_cb", "state_deq"),
    ("state decode and authentication", "state_deq", "state_ok"),
    ("the tick (delivery, queue hop, decode)", "state_ok", "tick_ok"),
    ("waiting for neighbours' plans", "tick_ok", "solve_begin"),
    ("solve", "solve_begin", "solve_end"),
    ("command encode", "solve_end", "cmd_put"),
    ("command put and plan encode", "cmd_put", "plan_put"),
    ("delivery of the later of command and plan", "plan_put", "last_cb"),
    ("plant queue hop, decode and authentication", "last_cb", "last_ok"),
    ("the relay's slot close", "last_ok", "relay_end"),
    ("plant's step and state encode", "relay_end", "states_out+1"),
)
# The messages of a robot the plant waits for, as (callback mark, accepted mark).
LOCKSTEP_MESSAGES = (("cmd_cb", "cmd_ok"),)
RELAY_MESSAGES = (("cmd_cb", "cmd_ok"), ("plan_cb", "plan_ok"))


def stats(values: list[float]) -> dict[str, float]:
    if not values:
        return {"p50": float("nan"), "p99": float("nan"), "count": 0}
    return {
        "p50": float(np.percentile(values, 50)),
        "p99": float(np.percentile(values, 99)),
        "mean": float(np.mean(values)),
        "count": len(values),
    }


def orchestrator(tree: Path, *argv: str, env: dict[str, str] | None = None) -> float:
    """Run `python -m orchestrator …` in `tree`; its process wall time in s."""
    start = time.perf_counter()
    subprocess.run(
        [sys.executable, "-m", "orchestrator", *argv],
        cwd=tree,
        check=True,
        stdout=subprocess.DEVNULL,
        env={**os.environ, **(env or {})},
        timeout=1800,
    )
    return time.perf_counter() - start


def summary(out: Path) -> dict[str, Any]:
    return json.loads((out / "summary.json").read_text())


Records = list[tuple[str, int, int, int, int]]


def breakdown(
    records: Records,
    n: int,
    segments: tuple[tuple[str, str, str], ...] = SEGMENTS,
    messages: tuple[tuple[str, str], ...] = LOCKSTEP_MESSAGES,
) -> dict[str, Any]:
    """Per sample, the segments of the path through the robot whose last message the plant
    waited for (of `messages`) was the last one in. A sample counts once every robot's
    messages and every mark of that path are there (a slot the deadline closed does not)."""
    at: dict[tuple[str, int, int, int], int] = {}
    for name, robot, q, k, t in records:
        at.setdefault((name, robot, q, k), t)  # the first mark of a kind counts
    samples = sorted({(q, k) for name, _, q, k, _ in records if name == "states_out"})
    by_segment: dict[str, list[float]] = defaultdict(list)
    periods: list[float] = []
    incomplete = 0
    closed_by: dict[str, int] = defaultdict(int)  # the kind of the sample's last message
    for q, k in samples:
        nxt = at.get(("states_out", -1, q, k + 1))
        if nxt is None:
            continue  # the iteration's last state: no sample follows
        # Per robot, its last message in: (accepted at, robot, its marks).
        lasts = [
            max((at[(ok, i, q, k)], i, (cb, ok)) for cb, ok in messages)
            for i in range(n)
            if all((ok, i, q, k) in at for _, ok in messages)
        ]
        if len(lasts) < n:
            incomplete += 1
            continue
        _, last, (last_cb, last_ok) = max(lasts)

        def t(
            mark: str,
            q: int = q,
            k: int = k,
            last: int = last,
            kind: tuple[str, str] = (last_cb, last_ok),
        ) -> int | None:
            if mark == "states_out":
                return at.get(("states_out", -1, q, k))
            if mark == "states_out+1":
                return at.get(("states_out", -1, q, k + 1))
            if mark.startswith("relay_"):
                return at.get((mark, -1, q, k))
            mark = {"last_cb": kind[0], "last_ok": kind[1]}.get(mark, mark)
            return at.get((mark, last, q, k))

        marks = {m: t(m) for seg in segments for m in seg[1:]}
        if any(v is None for v in marks.values()):
            incomplete += 1
            continue
        closed_by[last_ok] += 1
        for name, a, b in segments:
            by_segment[name].append((marks[b] - marks[a]) / 1e6)
        periods.append((nxt - at[("states_out", -1, q, k)]) / 1e6)
    return {
        "samples": len(periods),
        "incomplete": incomplete,  # samples with a message or a mark of the path missing
        "closed_by": dict(closed_by),  # samples whose last message was of this kind
        "period_ms": stats(periods),
        "segments_ms": {name: stats(by_segment[name]) for name, _, _ in segments},
    }


def relay_close(records: Records) -> dict[str, float]:
    begin = {(q, k): t for name, _, q, k, t in records if name == "relay_begin"}
    ends = [(t - begin[(q, k)]) / 1e6 for n, _, q, k, t in records if n == "relay_end"]
    return stats(ends)


def command_delivery(records: Records) -> dict[str, float]:
    """cmd_put → cmd_cb of every robot and sample: with the relay, off the sample's path."""
    put = {(i, q, k): t for name, i, q, k, t in records if name == "cmd_put"}
    return stats(
        [
            (t - put[(i, q, k)]) / 1e6
            for n, i, q, k, t in records
            if n == "cmd_cb" and (i, q, k) in put
        ]
    )


def traced_run(tree: Path, tmp: Path, name: str, n: int, extra: list[str]) -> dict[str, Any]:
    traces, out = tmp / f"{name}-trace", tmp / name
    argv = ["launch", "--robots", str(n), "--no-dashboard", "--out", str(out), *extra]
    orchestrator(tree, *argv, env={ENV: str(traces)})
    records = read_traces(traces)
    s = summary(out)
    if "--relay" in extra:
        result = breakdown(records, n, RELAY_SEGMENTS, RELAY_MESSAGES)
        result["relay_close_ms"] = relay_close(records)
        result["command_delivery_ms"] = command_delivery(records)
    else:
        result = breakdown(records, n)
    result["summary_sample_ms"] = {"p50": s["sample_ms_p50"], "p99": s["sample_ms_p99"]}
    return result


def _cpu_of(pid: int) -> tuple[str, float, dict[str, float]] | None:
    """(name, CPU s, CPU s per thread name with its digits stripped) of a live process."""
    try:
        name = Path(f"/proc/{pid}/comm").read_text().strip()
        total = procstat.cpu_s(pid)
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:  # it has just exited
        return None
    threads: dict[str, float] = defaultdict(float)
    for tid in tids:
        try:
            cpu = procstat.stat(f"/proc/{pid}/task/{tid}/stat")[2]
            kind = Path(f"/proc/{pid}/task/{tid}/comm").read_text().strip().rstrip("0123456789-")
        except OSError:  # a thread that has just ended
            continue
        # Python threads are all named after the process: the main one is the pid's.
        if kind == "python":
            kind = "other Python threads"  # the drains, the children's watchers
        threads["main thread" if int(tid) == pid else kind] += cpu
    return name, total, dict(threads)


class CpuWatch:
    """CPU per sample of each process of a running launch, from /proc/<pid>/stat: between
    the moment its first iteration is in the store and the moment its last one is (polled
    every 50 ms, so the window's ends are known to ±50 ms of a run of ~10 s; the last
    iteration stored while every process is alive ends it). The launching
    process is the orchestrator (with its threads: main, drains, Zenoh's); its forked
    children name themselves in /proc/<pid>/comm ("plant", "agent 3"); the zygote is idle."""

    def __init__(self, proc: subprocess.Popen[bytes], store: Path, samples: int) -> None:
        self.proc, self.store, self.samples = proc, store, samples
        self.marks: list[tuple[int, dict[int, tuple[str, float, dict[str, float]]]]] = []
        self.thread = threading.Thread(target=self._poll, daemon=True)
        self.thread.start()

    def _stored(self) -> int:
        if not self.store.exists():
            return 0
        try:
            with closing(sqlite3.connect(f"file:{self.store}?mode=ro", uri=True)) as db:
                return int(db.execute("SELECT count(*) FROM iterations").fetchone()[0])
        except sqlite3.Error:  # not created yet, or busy: the next poll
            return 0

    def _poll(self) -> None:
        seen = 0
        while self.proc.poll() is None:
            stored = self._stored()
            if stored > seen:
                seen = stored
                snap = {}
                for pid in procstat.descendants(self.proc.pid):
                    if (cpu := _cpu_of(pid)) is not None:
                        snap[pid] = cpu
                self.marks.append((stored, snap))
            time.sleep(0.05)

    def result(self) -> dict[str, Any]:
        self.thread.join()
        if len(self.marks) < 2:
            return {"failed": "fewer than two iterations seen in the store"}
        # The end: the last iteration stored while every process was still there (after
        # the run's last one, the children are gone before the next poll).
        (q0, a) = self.marks[0]
        q1, b = next((q, m) for q, m in reversed(self.marks) if m.keys() >= a.keys())
        if q1 == q0:
            return {"failed": "the processes were gone after the first iteration"}
        samples = (q1 - q0) * self.samples
        per: dict[str, float] = defaultdict(float)
        threads: dict[str, float] = defaultdict(float)
        for pid, (name, cpu, by_thread) in b.items():
            if pid not in a:
                continue
            role = "orchestrator" if pid == self.proc.pid else name
            if role == "python":
                role = "zygote"  # the children's parent, idle while they run
            per[role] += (cpu - a[pid][1]) * 1e3 / samples
            if pid == self.proc.pid:
                for kind, t in by_thread.items():
                    threads[kind] += (t - a[pid][2].get(kind, 0.0)) * 1e3 / samples
        agents = sum(v for k, v in per.items() if k.startswith("agent"))
        return {
            "samples": samples,
            "iterations": q1 - q0,
            "ms_per_sample": dict(sorted(per.items())),
            "agents_ms_per_sample": agents,
            "total_ms_per_sample": sum(per.values()),
            "orchestrator_threads_ms_per_sample": {
                k: v for k, v in sorted(threads.items(), key=lambda kv: -kv[1]) if v > 0
            },
        }


def watched_launch(tree: Path, out: Path, n: int, *extra: str) -> tuple[float, dict[str, Any]]:
    """`launch --robots n` of `tree` into `out`, watched: (its process wall time, CpuWatch's)."""
    start = time.perf_counter()
    proc = subprocess.Popen(
        [
            *(sys.executable, "-m", "orchestrator", "launch", "--robots", str(n)),
            *("--no-dashboard", "--out", str(out), *extra),
        ],
        cwd=tree,
        stdout=subprocess.DEVNULL,
    )
    watch = CpuWatch(proc, out / "memory.sqlite", ScenarioChoice(robots=n).load().samples)
    try:
        if proc.wait(timeout=1800) != 0:
            raise subprocess.CalledProcessError(proc.returncode, proc.args)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return time.perf_counter() - start, watch.result()


def side_by_side(trees: list[Path], rounds: int, iterations: int, tmp: Path) -> dict[str, Any]:
    """The same launch of each tree in turn, `rounds` times (the load drifts): per tree the
    sample p50/p99 of each run, CPU per sample per process and of the orchestrator's
    threads (means over its runs), and Φ of each run against the first tree's first run."""
    runs: dict[str, list[dict[str, Any]]] = {str(t): [] for t in trees}
    reference: list[float] | None = None
    for r in range(rounds):
        for t in trees:
            out = tmp / f"side-{r}-{len(runs[str(t)])}-{t.name}"
            _, cpu = watched_launch(t, out, 5, "--iterations", str(iterations))
            s = summary(out)
            phi = [it["phi"] for it in s["iterations"]]
            reference = phi if reference is None else reference
            runs[str(t)].append(
                {
                    "sample_ms_p50": s["sample_ms_p50"],
                    "sample_ms_p99": s["sample_ms_p99"],
                    "phi_equal_to_first_run": phi == reference,
                    "cpu": cpu,
                    "load": os.getloadavg()[0],
                }
            )
    result: dict[str, Any] = {"rounds": rounds, "iterations": iterations, "trees": {}}
    for t, rs in runs.items():
        ok = [r["cpu"] for r in rs if "failed" not in r["cpu"]]
        mean: dict[str, float] = defaultdict(float)
        threads: dict[str, float] = defaultdict(float)
        for c in ok:
            for name, ms in c["ms_per_sample"].items():
                mean[name] += ms / len(ok)
            for name, ms in c["orchestrator_threads_ms_per_sample"].items():
                threads[name] += ms / len(ok)
        result["trees"][t] = {
            "runs": rs,
            "ms_per_sample": dict(mean),
            "orchestrator_threads_ms_per_sample": dict(threads),
            "total_ms_per_sample": float(np.mean([c["total_ms_per_sample"] for c in ok])),
            "sample_ms_p50": [r["sample_ms_p50"] for r in rs],
            "sample_ms_p99": [r["sample_ms_p99"] for r in rs],
            "phi_equal": all(r["phi_equal_to_first_run"] for r in rs),
        }
    return result


def side_by_side_markdown(result: dict[str, Any]) -> str:
    lines = [
        f"# benchmarks/fleet --side-by-side: {result['when']} ({result['rounds']} rounds of "
        f"`launch --robots 5 --iterations {result['iterations']}`, trees in turn)",
        "",
        f"Load average before {result['load_before']}, after {result['load_after']}.",
        "",
        "| tree | sample p50 ms per run | p99 ms per run | orchestrator ms/sample (threads) "
        "| plant | agents | all | Φ = first run |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for t, r in result["trees"].items():
        m = r["ms_per_sample"]
        agents = sum(v for k, v in m.items() if k.startswith("agent"))
        threads = ", ".join(
            f"{k} {v:.2f}"
            for k, v in sorted(r["orchestrator_threads_ms_per_sample"].items(), key=lambda x: -x[1])
        )
        lines.append(
            f"| `{t}` | {', '.join(f'{x:.2f}' for x in r['sample_ms_p50'])} | "
            f"{', '.join(f'{x:.1f}' for x in r['sample_ms_p99'])} | "
            f"**{m.get('orchestrator', float('nan')):.3f}** ({threads}) | "
            f"{m.get('plant', float('nan')):.3f} | {agents:.3f} | "
            f"{r['total_ms_per_sample']:.3f} | {r['phi_equal']} |"
        )
    return "\n".join(lines) + "\n"


def launch_vs_simulate(tree: Path, tmp: Path, n: int) -> dict[str, Any]:
    net, sim = tmp / "launch", tmp / "simulate"
    launch_process_s, cpu = watched_launch(tree, net, n)
    simulate_process_s = orchestrator(tree, "simulate", "--robots", str(n), "--out", str(sim))
    a, b = summary(net), summary(sim)
    phi_a = [it["phi"] for it in a["iterations"]]
    phi_b = [it["phi"] for it in b["iterations"]]
    diff = max(abs(x - y) / max(abs(x), abs(y), 1e-300) for x, y in zip(phi_a, phi_b, strict=True))
    return {
        "launch_wall_s": a["wall_s"],
        "simulate_wall_s": b["wall_s"],
        "launch_over_simulate": a["wall_s"] / b["wall_s"],
        "launch_process_s": launch_process_s,
        "simulate_process_s": simulate_process_s,
        "startup_s": a.get("startup_s"),
        "first_sample_s": a.get("first_sample_s"),
        "sample_ms_p50": a["sample_ms_p50"],
        "sample_ms_p99": a["sample_ms_p99"],
        "iterations": len(phi_a),
        "phi_max_relative_difference": diff,
        "cpu": cpu,
    }


def startup(tree: Path, tmp: Path, robots: list[int]) -> dict[str, Any]:
    rows = []
    for n in robots:
        out = tmp / f"startup-{n}"
        try:
            process_s = orchestrator(
                tree,
                *("launch", "--robots", str(n), "--no-dashboard", "--out", str(out)),
                *("--iterations", "1", "--samples", "30", "--controller", "dmpc"),
            )
        except subprocess.CalledProcessError as exc:  # recorded, not hidden
            rows.append({"robots": n, "failed": f"exit status {exc.returncode}"})
            continue
        s = summary(out)
        first = s.get("first_sample_s", s.get("startup_s"))
        rows.append(
            {
                "robots": n,
                "first_sample_s": first,
                "startup_s": s.get("startup_s"),
                "process_s": process_s,
                "sample_ms_p50": s["sample_ms_p50"],
                "sample_ms_p99": s["sample_ms_p99"],
                "sample_ms_p50_per_robot": s["sample_ms_p50"] / n,
            }
        )
    ok = [row for row in rows if "failed" not in row]
    if not ok:
        return {"rows": rows}
    base = ok[0]
    for row in ok[1:]:
        row["s_per_further_robot"] = (row["first_sample_s"] - base["first_sample_s"]) / (
            row["robots"] - base["robots"]
        )
        row["per_robot_sample_cost_vs_first"] = (
            row["sample_ms_p50_per_robot"] / base["sample_ms_p50_per_robot"]
        )
    return {"rows": rows}


def cpu_lines(cpu: dict[str, Any] | None) -> list[str]:
    if cpu is None:
        return []
    if "failed" in cpu:
        return [f"CPU per sample: not measured ({cpu['failed']})", ""]
    lines = [
        f"CPU per sample of each process ({cpu['iterations']} iterations, {cpu['samples']} "
        "samples, /proc/<pid>/stat): "
        + ", ".join(f"{name} {ms:.3f} ms" for name, ms in cpu["ms_per_sample"].items())
        + f"; agents together {cpu['agents_ms_per_sample']:.3f} ms, all "
        f"**{cpu['total_ms_per_sample']:.3f} ms**. The orchestrator's threads: "
        + ", ".join(
            f"{kind or '(unnamed)'} {ms:.3f}"
            for kind, ms in cpu["orchestrator_threads_ms_per_sample"].items()
        )
        + " ms.",
        "",
    ]
    return lines


def markdown(result: dict[str, Any]) -> str:
    f, lines = result["floor"], []
    lines += [
        f"# benchmarks/fleet: {result['when']} on {result['machine']}",
        "",
        f"Tree: `{result['tree']}` ({result['commit']}). Load average before "
        f"{result['load_before']}, after {result['load_after']} ({os.cpu_count()} cores).",
        "",
        f"Floor (200 B, client → router → client → router → client): p50 {f['p50_ms']:.3f} ms, "
        f"p99 {f['p99_ms']:.3f} ms.",
        "",
    ]
    if "pattern" in result:
        lines += pattern.markdown(result["pattern"])
    for title, key in (("5 robots, lockstep", "lockstep"), ("5 robots, --relay", "relay")):
        b = result.get(key)
        if b is None:
            continue
        p = b["period_ms"]
        lines += [
            f"## Breakdown: {title} ({b['samples']} samples, traced)",
            "",
            "| segment | p50 ms | p99 ms |",
            "|---|---|---|",
        ]
        for name, s in b["segments_ms"].items():
            lines.append(f"| {name} | {s['p50']:.3f} | {s['p99']:.3f} |")
        lines.append(
            f"| **sample period (plant's states out → out)** | {p['p50']:.3f} | {p['p99']:.3f} |"
        )
        if "relay_close_ms" in b:
            r, c = b["relay_close_ms"], b["command_delivery_ms"]
            lines += [
                f"| (the relay's close alone: relay_begin → relay_end) | {r['p50']:.3f} | "
                f"{r['p99']:.3f} |",
                f"| (command delivery, every robot, off the path) | {c['p50']:.3f} | "
                f"{c['p99']:.3f} |",
                "",
                "The slot closes once every command and every plan of it is in: the path runs "
                "through the robot whose later message of the two came last — a command in "
                f"{b['closed_by'].get('cmd_ok', 0)} samples, a plan in "
                f"{b['closed_by'].get('plan_ok', 0)}.",
            ]
        if b.get("incomplete"):
            lines += ["", f"Samples left out for a missing mark: {b['incomplete']}."]
        lines.append("")
    d = result["defaults"]
    lines += [
        "## launch --robots 5 at defaults, untraced",
        "",
        f"- wall_s: launch {d['launch_wall_s']:.2f} s, simulate {d['simulate_wall_s']:.2f} s: "
        f"**{d['launch_over_simulate']:.2f}×** (goal ≤ 2×, and ≤ 6 s)",
        f"- lockstep sample p50 {d['sample_ms_p50']:.3f} ms = **{result['ratios']['p50']:.1f}×** "
        f"the floor (goal ≤ 4×); p99 {d['sample_ms_p99']:.3f} ms = "
        f"**{result['ratios']['p99']:.1f}×** (goal ≤ 12×)",
        f"- Φ max relative difference to simulate: {d['phi_max_relative_difference']:.1e} "
        f"over {d['iterations']} iterations",
        "",
        *cpu_lines(d.get("cpu")),
        "## Start-up to the first sample (DMPC, 30 samples, 1 iteration)",
        "",
        "| robots | first sample s | per further robot s | sample p50 ms | per robot ms "
        "| vs first |",
        "|---|---|---|---|---|---|",
    ]
    for row in result["startup"]["rows"]:
        if "failed" in row:
            lines.append(f"| {row['robots']} | failed: {row['failed']} | | | | |")
            continue
        lines.append(
            f"| {row['robots']} | {row['first_sample_s']:.2f} | "
            f"{row.get('s_per_further_robot', float('nan')):.3f} | {row['sample_ms_p50']:.2f} | "
            f"{row['sample_ms_p50_per_robot']:.3f} | "
            f"{row.get('per_robot_sample_cost_vs_first', 1.0):.2f}× |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.fleet", description=__doc__)
    parser.add_argument("--tree", type=Path, default=ROOT, help="the checkout whose code runs")
    parser.add_argument("--robots-list", default="5,10,20", help="start-up runs (first: base)")
    parser.add_argument("--floor-count", type=int, default=2000)
    parser.add_argument(
        "--pattern-count", type=int, default=1000, help="null-fleet samples per variant (0: none)"
    )
    parser.add_argument("--no-trace", action="store_true", help="a tree without fleetlink/trace")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "fleet_results")
    parser.add_argument(
        "--side-by-side",
        type=Path,
        metavar="OLD",
        help="only compare launches of OLD and --tree, in turn (fleet_side_by_side.*)",
    )
    parser.add_argument("--rounds", type=int, default=3, help="--side-by-side rounds")
    parser.add_argument("--iterations", type=int, default=6, help="--side-by-side launches'")
    args = parser.parse_args(argv)
    if args.side_by_side is not None:
        load_before = [round(x, 2) for x in os.getloadavg()]
        with tempfile.TemporaryDirectory() as tmp_name:
            trees = [args.side_by_side.resolve(), args.tree.resolve()]
            result = side_by_side(trees, args.rounds, args.iterations, Path(tmp_name))
        result["when"] = datetime.now(UTC).isoformat(timespec="seconds")
        result["load_before"] = load_before
        result["load_after"] = [round(x, 2) for x in os.getloadavg()]
        out = ROOT / "benchmarks" / "fleet_side_by_side"
        out.with_suffix(".json").write_text(json.dumps(result, indent=2) + "\n")
        text = side_by_side_markdown(result)
        out.with_suffix(".md").write_text(text)
        print(text)
        return 0
    tree = args.tree.resolve()
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], cwd=tree, capture_output=True, text=True
    ).stdout.strip()
    result: dict[str, Any] = {
        "when": datetime.now(UTC).isoformat(timespec="seconds"),
        "machine": f"{platform.node()} ({platform.processor() or platform.machine()})",
        "tree": str(tree),
        "commit": commit,
        "load_before": [round(x, 2) for x in os.getloadavg()],
    }
    result["floor"] = floor.measure(args.floor_count)
    print(f"floor p50 {result['floor']['p50_ms']:.3f} ms p99 {result['floor']['p99_ms']:.3f} ms")
    if args.pattern_count:
        result["pattern"] = pattern.measure(args.pattern_count, floor_result=result["floor"])
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        if not args.no_trace:
            result["lockstep"] = traced_run(tree, tmp, "lockstep", 5, ["--iterations", "2"])
            print("lockstep breakdown:", json.dumps(result["lockstep"]["period_ms"]))
            result["relay"] = traced_run(tree, tmp, "relay", 5, ["--iterations", "1", "--relay"])
        result["defaults"] = launch_vs_simulate(tree, tmp, 5)
        print("defaults:", json.dumps(result["defaults"]))
        robots = [int(x) for x in args.robots_list.split(",")]
        result["startup"] = startup(tree, tmp, robots)
    d, fl = result["defaults"], result["floor"]
    result["ratios"] = {
        "p50": d["sample_ms_p50"] / fl["p50_ms"],
        "p99": d["sample_ms_p99"] / fl["p99_ms"],
        "launch_over_simulate": d["launch_over_simulate"],
    }
    result["load_after"] = [round(x, 2) for x in os.getloadavg()]
    args.out.with_suffix(".json").write_text(json.dumps(result, indent=2) + "\n")
    text = markdown(result)
    args.out.with_suffix(".md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
