"""A fleet of twenty robots as real processes (the plant, twenty agents and the
orchestrator's router) over Zenoh on loopback, run to completion: it reproduces `simulate`
of the same generated formation and leaves no process behind. Short iterations keep it
within CI time; speed figures come from `python -m benchmarks.scale`, not from here."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from netutil import (
    PATIENT,
    REPO,
    group_members,
    launch_argv,
    relative_difference,
    running,
    short_scenario,
    summary,
)

from ildmpc.formation import scale_formation
from ildmpc.simulate import simulate
from ildmpc.wire import plan_sources
from runstore.store import IterationStore

TIMEOUT = 300  # seconds: bounds a broken run; never asserted
ROBOTS, SAMPLES, ITERATIONS = 20, 20, 1


def test_twenty_robots_over_zenoh_reproduce_simulate(tmp_path: Path) -> None:
    out = tmp_path / "run"
    argv = launch_argv(
        out,
        "--robots",
        str(ROBOTS),
        "--samples",
        str(SAMPLES),
        "--iterations",
        str(ITERATIONS),
        "--startup-timeout",
        "120",
        *PATIENT,
    )
    with running(argv) as proc:
        _, stderr = proc.communicate(timeout=TIMEOUT)
        assert proc.returncode == 0, stderr
        assert group_members(proc.pid) == []  # every child is gone with the orchestrator

    scenario = scale_formation(short_scenario("lane-change", SAMPLES), ROBOTS)
    # The generated graph is a ring with chords, and no agent listens to everyone.
    assert max(len(plan_sources(scenario, i)) for i in range(ROBOTS)) < ROBOTS - 1
    expected = simulate(scenario, "ildmpc", ITERATIONS)
    s = summary(out)
    assert s["mode"] == "launch" and s["robots"] == ROBOTS
    got = [it["phi"] for it in s["iterations"]]
    want = [it.phi for it in expected.iterations]
    assert [it["kind"] for it in s["iterations"]] == [it.kind for it in expected.iterations]
    assert len(got) == len(want) > 1  # the initial runs and at least one learning iteration
    for q, (a, b) in enumerate(zip(got, want, strict=True)):
        assert relative_difference(a, b) <= 1e-9, f"iteration {q}: launch Φ {a!r}, simulate {b!r}"
    assert all(len(it["phi_per_robot"]) == ROBOTS for it in s["iterations"])
    assert all(it["messages_lost"] == 0 for it in s["iterations"])
    assert s["restarts"] == []
    assert s["startup_s"] > 0
    with IterationStore(out / "memory.sqlite", readonly=True) as store:
        assert [it.phi for it in store.iterations()] == got


def test_the_scale_benchmark_runs_and_writes_its_results(tmp_path: Path) -> None:
    """benchmarks/scale.py's machinery on a tiny fleet: every figure is there and finite
    (no figure is asserted: speed comes from running the benchmark itself)."""
    sys.path.insert(0, str(REPO))
    from benchmarks import scale

    assert scale.main(["--robots", "3", "--samples", "10", "--out", str(tmp_path)]) == 0
    result = json.loads((tmp_path / "scale_results.json").read_text())
    (run,) = result["runs"]
    assert run["ok"] and run["robots"] == 3 and run["agents_seen"] == 3
    assert run["iterations_run"] > 1 and run["degradation"] == {}
    for name in ("startup_s", "sample_ms_p50", "sample_ms_p99", "cpu_ms_per_robot_sample_all"):
        assert math.isfinite(run[name]) and run[name] > 0, name
    assert run["run_cpu_ms_per_robot_sample"]["agent"] > 0
    assert run["agent_rss_mb_median"] > 0 and run["orchestrator_rss_mb"] > 0
    scenario = scale_formation(short_scenario("lane-change", 10), 3)
    assert run["messages_per_sample"]["published"] == 9
    assert run["messages_per_sample"]["delivered"] == 12 + sum(
        len(plan_sources(scenario, i)) for i in range(3)
    )
    assert (tmp_path / "scale.png").stat().st_size > 0
    assert "| 3 |" in (tmp_path / "scale_results.md").read_text()
