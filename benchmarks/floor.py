"""Zenoh's round-trip floor here: Python client → router → client → router → client.

`measure()` opens a router in this process (as the orchestrator does: Python, router mode,
loopback), starts an echo client and a ping client as processes of their own, and returns
the ping's round-trip times of a 200-byte message, back to back. Both clients receive as
the fleet's processes do — the Zenoh callback only enqueues, the main thread waits on the
queue and answers. (Paced at 1 ms between pings, the p50 was 3–4× higher here: the wake-up
of idle threads, which a busy lockstep pays less of.)

`python -m benchmarks.floor` prints p50/p99; `ping` and `echo` are the two client roles.
"""

from __future__ import annotations

import argparse
import json
import queue
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import zenoh

from fleetlink.session import free_endpoint, zenoh_config

ROOT = Path(__file__).resolve().parents[1]
PAYLOAD = 200


def _client(connect: str, role: str, count: int, prefix: str) -> int:
    conf = zenoh_config(mode="client", connect=connect)
    inbox: queue.SimpleQueue[bytes] = queue.SimpleQueue()
    listen, answer = (f"{prefix}/ping", f"{prefix}/pong")
    if role == "ping":
        listen, answer = answer, listen
    with zenoh.open(conf) as session:
        sub = session.declare_subscriber(listen, lambda s: inbox.put(s.payload.to_bytes()))
        pub = session.declare_publisher(answer, congestion_control=zenoh.CongestionControl.BLOCK)
        if role == "echo":
            token = session.liveliness().declare_token(f"{prefix}/echo")
            while (msg := inbox.get()) != b"stop":
                pub.put(msg)
            token.undeclare()
        else:
            for _ in range(60):  # bounded: a loaded machine may start the echo late
                replies = session.liveliness().get(f"{prefix}/echo", timeout=2.0)
                if any(r.ok is not None for r in replies):
                    break
                time.sleep(0.5)
            else:
                print("no echo", file=sys.stderr)
                return 1
            payload = bytes(PAYLOAD)
            times = []
            for i in range(count + 50):  # the first 50 warm the links up
                start = time.perf_counter_ns()
                pub.put(payload)
                inbox.get(timeout=60.0)
                if i >= 50:
                    times.append((time.perf_counter_ns() - start) / 1e6)
            pub.put(b"stop")
            print(json.dumps(times))
        sub.undeclare()
        pub.undeclare()
    return 0


def measure(count: int = 2000) -> dict[str, float]:
    """p50/p99 (ms) of `count` round trips through a router of this process."""
    endpoint = free_endpoint()
    prefix = "floor"
    with zenoh.open(zenoh_config(mode="router", listen=endpoint)):
        base = [sys.executable, "-m", "benchmarks.floor"]
        echo = subprocess.Popen([*base, "echo", endpoint, "--prefix", prefix], cwd=ROOT)
        try:
            out = subprocess.run(
                [*base, "ping", endpoint, "--count", str(count), "--prefix", prefix],
                cwd=ROOT,
                check=True,
                capture_output=True,
                text=True,
                timeout=300,
            ).stdout
        finally:
            try:
                echo.wait(timeout=10)
            except subprocess.TimeoutExpired:
                echo.kill()
                echo.wait()
    times = json.loads(out)
    return {
        "count": len(times),
        "payload_bytes": PAYLOAD,
        "p50_ms": float(np.percentile(times, 50)),
        "p99_ms": float(np.percentile(times, 99)),
        "mean_ms": statistics.fmean(times),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.floor", description=__doc__)
    p.add_argument("role", nargs="?", choices=("ping", "echo"))
    p.add_argument("connect", nargs="?")
    p.add_argument("--count", type=int, default=2000)
    p.add_argument("--prefix", default="floor")
    args = p.parse_args(argv)
    if args.role is not None:
        return _client(args.connect, args.role, args.count, args.prefix)
    print(json.dumps(measure(args.count), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
