"""The opt-in trace marks (fleetlink/trace.py) of a real launch pair up into the breakdown of
benchmarks/fleet.py: every sample of a traced run, lockstep and over the radio relay, has
every mark of its critical path. No timing is asserted; the waits are generous bounds."""

from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path

import pytest
from netutil import PATIENT, group_members, launch_argv, running

from fleetlink.trace import ENV, read_traces

# benchmarks/ is not part of the installed package: it runs from the repository root.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.fleet import (
    LOCKSTEP_MESSAGES,
    RELAY_MESSAGES,
    RELAY_SEGMENTS,
    SEGMENTS,
    breakdown,
)

SAMPLES, ROBOTS = 15, 3
TIMEOUT = 300  # s: a bound for a broken run on a busy machine, never asserted on


@pytest.mark.parametrize("relay", [False, True], ids=["lockstep", "relay"])
def test_a_traced_run_pairs_every_sample(tmp_path: Path, relay: bool) -> None:
    out, traces = tmp_path / "run", tmp_path / "trace"
    extra = ["--relay"] if relay else []
    argv = launch_argv(
        out,
        *("--robots", str(ROBOTS), "--samples", str(SAMPLES), "--iterations", "1"),
        *extra,
        *PATIENT,
    )
    with running(argv, env={**os.environ, ENV: str(traces)}) as proc:
        _, stderr = proc.communicate(timeout=TIMEOUT)
        assert proc.returncode == 0, stderr
        assert group_members(proc.pid) == []
    # One trace per process that marks: the plant and every agent.
    assert len(list(traces.glob("*.json"))) == ROBOTS + 1
    iterations = len(json.loads((out / "summary.json").read_text())["iterations"])
    segments, messages = (
        (RELAY_SEGMENTS, RELAY_MESSAGES) if relay else (SEGMENTS, LOCKSTEP_MESSAGES)
    )
    result = breakdown(read_traces(traces), ROBOTS, segments, messages)
    # With waits of 30 s no slot closes on its deadline: every sample has its whole path.
    assert result["incomplete"] == 0
    assert result["samples"] == iterations * SAMPLES
    assert sum(result["closed_by"].values()) == result["samples"]
    for name, s in result["segments_ms"].items():
        assert s["count"] == result["samples"], name
        assert math.isfinite(s["p50"]) and math.isfinite(s["p99"]), name
    # The segments tile the sample period: their means add up to its mean.
    total = sum(s["mean"] for s in result["segments_ms"].values())
    assert total == pytest.approx(result["period_ms"]["mean"], rel=1e-9)
