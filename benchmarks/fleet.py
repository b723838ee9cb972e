"""The networked run against the in-process one (`python -m benchmarks.fleet`).

Runs `python -m orchestrator launch --robots 5` (lane change, ILDMPC, the scenario's 10
learning iterations after its initial runs) and `python -m orchestrator simulate` of the
same run, each as a fresh process timed from the outside (start-up included), and
reports:

- the wall time of both (and `launch`'s own `wall_s`, router open → last iteration stored);
- the lockstep sample period, median and p99: from the first state of sample k to the
  last state of sample k+1 reaching the orchestrator — one whole round of states out,
  solves, plans and commands, and the plant's step;
- the largest relative difference of Φ per iteration between the two (0 means bit for bit).

Writes benchmarks/fleet_results.json. Run from the repository root on a quiet machine.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def timed(argv: list[str]) -> float:
    start = time.perf_counter()
    subprocess.run(argv, cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - start


def one_round(robots: int, extra: list[str]) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        net, sim = Path(tmp) / "launch", Path(tmp) / "simulate"
        base = [sys.executable, "-m", "orchestrator"]
        launch_s = timed([*base, "launch", "--robots", str(robots), "--out", str(net), *extra])
        simulate_s = timed([*base, "simulate", "--robots", str(robots), "--out", str(sim), *extra])
        a = json.loads((net / "summary.json").read_text())
        b = json.loads((sim / "summary.json").read_text())
    phi_a = [it["phi"] for it in a["iterations"]]
    phi_b = [it["phi"] for it in b["iterations"]]
    diff = max(abs(x - y) / max(abs(x), abs(y), 1e-300) for x, y in zip(phi_a, phi_b, strict=True))
    return {
        "launch_process_s": launch_s,
        "launch_wall_s": a["wall_s"],
        "simulate_process_s": simulate_s,
        "simulate_wall_s": b["wall_s"],
        "sample_ms_p50": a["sample_ms_p50"],
        "sample_ms_p99": a["sample_ms_p99"],
        "iterations": len(phi_a),
        "same_iterations": len(phi_a) == len(phi_b),
        "phi_max_relative_difference": diff,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.fleet", description=__doc__)
    parser.add_argument("--robots", type=int, default=5)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--json", type=Path, default=ROOT / "benchmarks" / "fleet_results.json")
    parser.add_argument("extra", nargs="*", help="more options for both commands")
    args = parser.parse_args(argv)
    rounds = [one_round(args.robots, args.extra) for _ in range(args.repeat)]
    keys = [k for k in rounds[0] if isinstance(rounds[0][k], float)]
    result = {
        "robots": args.robots,
        "repeat": args.repeat,
        "median": {k: statistics.median(r[k] for r in rounds) for k in keys},
        "rounds": rounds,
    }
    args.json.write_text(json.dumps(result, indent=2) + "\n")
    med = result["median"]
    print(f"{args.robots} robots, {rounds[0]['iterations']} iterations, median of {args.repeat}:")
    print(
        f"  launch    {med['launch_process_s']:6.2f} s (process), {med['launch_wall_s']:6.2f} s run"
    )
    print(
        f"  simulate  {med['simulate_process_s']:6.2f} s (process), "
        f"{med['simulate_wall_s']:6.2f} s run"
    )
    print(
        f"  lockstep sample  p50 {med['sample_ms_p50']:.2f} ms  p99 {med['sample_ms_p99']:.2f} ms"
    )
    print(
        f"  Φ max relative difference {max(r['phi_max_relative_difference'] for r in rounds):.1e}"
    )
    print(f"written: {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
