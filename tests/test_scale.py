"""A fleet of twenty robots as real processes (the plant, twenty agents and the
orchestrator's router) over Zenoh on loopback, run to completion: it reproduces `simulate`
of the same generated formation and leaves no process behind. Short iterations keep it
within CI time; speed figures come from `python -m benchmarks.scale`, not from here."""

from __future__ import annotations

from pathlib import Path

from netutil import (
    PATIENT,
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
from orchestrator.store import IterationStore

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
