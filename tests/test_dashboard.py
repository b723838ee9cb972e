"""The dashboard: a scripted sequence of real wire messages folded by `FleetMonitor`, and
what `render` shows of it on a recording console.

The messages are the bytes the fleet would send (`ildmpc.wire.encode_*`), made from the
trajectories of a real in-process run (`ildmpc.simulate`) of a short lane-change
scenario, so the Φ the dashboard computes from the states can be held against the one
the simulator computed on its own.
"""

from __future__ import annotations

import signal
import threading
from dataclasses import replace

import numpy as np
import pytest
from rich.console import Console

from fleetlink.session import Terminated, install_signal_handlers
from fleetview.dashboard import (
    ABORTED,
    DEAD,
    FINISHED,
    LEFT,
    LOST,
    RUNNING,
    UP,
    Dashboard,
    FleetMonitor,
    FleetSnapshot,
    render,
)
from ildmpc.formation import scale_formation
from ildmpc.iteration import IterationSpec, Schedule
from ildmpc.memory import Iteration
from ildmpc.scenario import Scenario, load_scenario
from ildmpc.simulate import simulate
from ildmpc.wire import (
    ABORT,
    START,
    STOP,
    Keys,
    encode_cmd,
    encode_control,
    encode_state,
)

SAMPLES = 12
RUN = "test-run"
KEYS = Keys(RUN)


class Clock:
    def __init__(self) -> None:
        self.t = 1_700_000_000.0

    def __call__(self) -> float:
        return self.t

    def advance(self, seconds: float) -> None:
        self.t += seconds


def short(n: int = 5) -> Scenario:
    scenario = load_scenario("lane-change")
    if n != scenario.n:
        scenario = scale_formation(scenario, n)
    return replace(scenario, samples=SAMPLES)


@pytest.fixture(scope="module")
def run5() -> tuple[Scenario, list[Iteration]]:
    scenario = short()
    return scenario, simulate(scenario, "ildmpc", 1).iterations


def monitor_for(scenario: Scenario, clock: Clock | None = None, **kw) -> FleetMonitor:
    return FleetMonitor(
        scenario, run_id=RUN, controller="ildmpc", iterations=1, clock=clock or Clock(), **kw
    )


def text(
    snapshot: FleetSnapshot, *, width: int = 100, height: int | None = None, footer: str = ""
) -> str:
    console = Console(record=True, width=width, color_system=None)
    console.print(render(snapshot, height=height, footer=footer))
    return console.export_text()


def row_of(screen: str, robot: int) -> list[str]:
    """The cells of robot `robot`'s table row."""
    for line in screen.splitlines():
        cells = line.split()
        if len(cells) >= 11 and cells[0] == str(robot) and cells[1] in ("up", "DEAD", "left", "?"):
            return cells
    raise AssertionError(f"no row for robot {robot} in:\n{screen}")


def fleet_up(m: FleetMonitor) -> None:
    m.feed(("alive", KEYS.alive("orchestrator"), True))
    m.feed(("alive", KEYS.alive("plant"), True))
    for i in range(m.n):
        m.feed(("alive", KEYS.alive("agent", i), True))


def start(m: FleetMonitor, it: Iteration) -> None:
    spec = IterationSpec(it.q, it.kind, it.controller, {})
    m.feed(("control", KEYS.control, encode_control(it.q, START, spec=spec)))


def state_msg(it: Iteration, i: int, k: int, **kw) -> tuple:
    r = it.robots[i]
    u = r.u[k - 1] if k else np.zeros(2)
    return ("state", KEYS.state(i), encode_state(i, it.q, k, r.x[k], r.rho[k], u, **kw))


def cmd_msg(it: Iteration, i: int, k: int, **kw) -> tuple:
    r = it.robots[i]
    kw.setdefault("status", "solved")
    return (
        "cmd",
        KEYS.cmd(i),
        encode_cmd(i, it.q, k, r.u[k], solve_ms=float(r.solve_ms[k]), residual=0.0, **kw),
    )


def play(m: FleetMonitor, it: Iteration, upto: int | None = None) -> None:
    """Iteration `it` as the fleet says it: start, then per sample states and commands."""
    start(m, it)
    last = SAMPLES if upto is None else upto
    for k in range(last + 1):
        for i in range(m.n):
            m.feed(state_msg(it, i, k))
        if k < SAMPLES:
            for i in range(m.n):
                m.feed(cmd_msg(it, i, k))


# --------------------------------------------------------------------------- the monitor


def test_phi_from_the_states_is_the_simulators(run5):
    scenario, iterations = run5
    m = monitor_for(scenario)
    fleet_up(m)
    for it in iterations:
        play(m, it)
    snap = m.snapshot()
    assert [p.q for p in snap.phi] == [it.q for it in iterations]
    for point, it in zip(snap.phi, iterations, strict=True):
        assert point.kind == it.kind and point.controller == it.controller
        assert point.phi == pytest.approx(it.phi, rel=1e-12)
    best_initial = min(it.phi for it in iterations if it.kind == "initial")
    assert snap.learning_gain() == pytest.approx(iterations[-1].phi / best_initial - 1)
    assert snap.iterations_total == len(iterations) == 3
    assert snap.k == SAMPLES and snap.status == RUNNING


def test_rows_show_the_last_state_solve_times_and_coupling(run5):
    scenario, iterations = run5
    m = monitor_for(scenario)
    fleet_up(m)
    it = iterations[0]
    play(m, it, upto=7)
    screen = text(m.snapshot())
    assert "iteration 1/3 (q=0, initial, dmpc) · sample 7/12" in screen
    for i in range(scenario.n):
        cells = row_of(screen, i + 1)
        assert cells[1] == "up" and cells[2] == "7"
        assert cells[3] == f"{np.linalg.norm(it.robots[i].x[7]):.3f}"
        rho = it.robots[i].rho[7]
        coupling = sum(
            abs(rho - iterations[0].robots[j].rho[7] - scenario.rho_ref[i, j])
            for j in scenario.neighbours(i)
        )
        assert cells[4] == f"{coupling:.3f}"
        solves = it.robots[i].solve_ms[:8]  # commands for k = 0 … 7
        assert cells[5] == f"{solves[-1]:.2f}"
        assert cells[6] == f"{np.percentile(solves, 99):.2f}"
        assert cells[7:] == ["0", "0", "0", "0"]


def test_a_death_shows_in_the_row_and_the_events_and_a_restart_is_counted(run5):
    scenario, iterations = run5
    clock = Clock()
    m = monitor_for(scenario, clock)
    fleet_up(m)
    play(m, iterations[0], upto=4)
    clock.advance(1)
    m.feed(("alive", KEYS.alive("agent", 2), False))
    screen = text(m.snapshot())
    assert row_of(screen, 3)[1] == "DEAD"
    assert all(row_of(screen, r)[1] == "up" for r in (1, 2, 4, 5))
    assert "agent 3 died (liveliness lost)" in screen
    assert m.snapshot().rows[2].link == DEAD

    m.feed(("alive", KEYS.alive("agent", 2), True))
    screen = text(m.snapshot())
    assert row_of(screen, 3)[1] == "up" and row_of(screen, 3)[10] == "1"  # restarts
    assert "agent 3 is back (restarted)" in screen


def test_lost_rejected_and_failed_are_counted_per_robot(run5):
    scenario, iterations = run5
    m = monitor_for(scenario)
    fleet_up(m)
    it = iterations[0]
    start(m, it)
    for i in range(m.n):
        m.feed(state_msg(it, i, 0))
    m.feed(cmd_msg(it, 1, 0, stale=2, rejected=3))
    m.feed(cmd_msg(it, 3, 0, status="primal infeasible"))
    m.feed(state_msg(it, 1, 1, held=True, rejected=1))
    screen = text(m.snapshot())
    assert row_of(screen, 2)[7:10] == ["3", "4", "0"]  # lost = 2 stale + 1 held; rejected 3 + 1
    assert row_of(screen, 4)[7:10] == ["0", "0", "1"]
    assert "agent 2 rejected 3 messages" in screen
    assert "plant (robot 2) rejected 1 message" in screen
    assert "robot 4: q0 k=0: solver primal infeasible" in screen


def test_a_message_that_does_not_decode_is_counted_and_ignored(run5):
    scenario, iterations = run5
    m = monitor_for(scenario)
    fleet_up(m)
    play(m, iterations[0], upto=2)
    before = m.snapshot().rows
    m.feed(("state", KEYS.state(0), b"\xc1 not msgpack"))
    m.feed(("state", KEYS.state(0), b"\xc1 not msgpack"))
    nan = encode_state(0, 0, 3, np.array([np.nan, 0, 0]), 1.0, np.zeros(2))
    m.feed(("state", KEYS.state(0), nan))
    snap = m.snapshot()
    assert snap.unreadable == 3
    assert snap.rows == before
    screen = text(snap)
    assert "3 unreadable" in screen
    assert screen.count("unreadable state on robot/1/state") == 2  # once per reason


def test_start_overtaking_the_last_states_still_gives_phi(run5):
    """Zenoh orders one publisher's messages, not the orchestrator's control against the
    plant's states: the next start can come before the last states of an iteration."""
    scenario, iterations = run5
    m = monitor_for(scenario)
    fleet_up(m)
    first, second = iterations[0], iterations[1]
    play(m, first, upto=SAMPLES - 2)
    start(m, second)
    for i in range(m.n):
        m.feed(state_msg(second, i, 0))
    assert m.snapshot().q == 1
    for k in (SAMPLES - 1, SAMPLES):
        for i in range(m.n):
            m.feed(state_msg(first, i, k))
    snap = m.snapshot()
    assert [p.q for p in snap.phi] == [0]
    assert snap.phi[0].phi == pytest.approx(first.phi, rel=1e-12)
    assert snap.q == 1 and snap.kind == "initial" and snap.k == 0


def test_a_state_before_its_start_begins_the_iteration(run5):
    scenario, iterations = run5
    m = monitor_for(scenario)
    fleet_up(m)
    it = iterations[0]
    m.feed(state_msg(it, 0, 0))
    snap = m.snapshot()
    assert snap.q == 0 and snap.kind == "" and snap.status == RUNNING
    start(m, it)
    assert m.snapshot().kind == "initial"
    assert "q0 started: initial, dmpc" in text(m.snapshot())


def test_the_run_ends_after_the_stop_and_its_last_states(run5):
    scenario, iterations = run5
    clock = Clock()
    m = monitor_for(scenario, clock, grace=2.0)
    fleet_up(m)
    for it in iterations[:-1]:
        play(m, it)
    last = iterations[-1]
    play(m, last, upto=SAMPLES - 1)
    m.feed(("control", KEYS.control, encode_control(0, STOP, reason="run finished")))
    assert m.status == FINISHED and not m.ended  # the last states are still on their way
    for i in range(m.n):
        m.feed(state_msg(last, i, SAMPLES))
    assert m.ended
    # After the stop, processes leave: that is not a death.
    m.feed(("alive", KEYS.alive("agent", 0), False))
    m.feed(("alive", KEYS.alive("plant"), False))
    snap = m.snapshot()
    assert snap.rows[0].link == LEFT and snap.plant == LEFT
    screen = text(snap)
    assert "died" not in screen
    assert "stop: run finished" in screen and "finished" in screen.splitlines()[0]
    assert f"Φ{'₂'} = {last.phi:.4f}" in screen
    assert "100%" in screen.splitlines()[1]


def test_tokens_lost_just_before_the_stop_was_folded_are_leaving_not_dying(run5):
    """In launch's own session the stop can reach the dashboard after the liveliness
    losses of the processes it stopped; a real death long before the stop stays one."""
    scenario, iterations = run5
    clock = Clock()
    m = monitor_for(scenario, clock)
    fleet_up(m)
    for it in iterations:
        play(m, it)
    m.feed(("alive", KEYS.alive("agent", 0), False))  # a real death ...
    m.feed(("alive", KEYS.alive("agent", 0), True))  # ... and its restart
    clock.advance(5.0)
    for i in (1, 2):
        m.feed(("alive", KEYS.alive("agent", i), False))
    m.feed(("alive", KEYS.alive("plant"), False))
    clock.advance(0.01)
    m.feed(("control", KEYS.control, encode_control(0, STOP, reason="run finished")))
    snap = m.snapshot()
    assert [r.link for r in snap.rows] == [UP, LEFT, LEFT, UP, UP]
    assert snap.plant == LEFT and snap.rows[0].restarts == 1
    died = [e.text for e in snap.events if "died" in e.text]
    assert died == ["agent 1 died (liveliness lost)"]


def test_a_stop_without_the_last_states_ends_after_the_grace(run5):
    scenario, iterations = run5
    clock = Clock()
    m = monitor_for(scenario, clock, grace=2.0)
    fleet_up(m)
    play(m, iterations[0], upto=5)
    m.feed(("control", KEYS.control, encode_control(0, STOP, reason="run finished")))
    assert not m.ended
    clock.advance(2.5)
    assert m.ended
    m.finish()
    snap = m.snapshot()
    assert snap.phi[0].phi is None
    assert snap.missed == (SAMPLES - 5) * m.n
    assert "Φ unknown" in text(snap)


def test_abort_and_a_vanished_orchestrator_are_failures(run5):
    scenario, iterations = run5
    clock = Clock()
    m = monitor_for(scenario, clock, grace=2.0)
    fleet_up(m)
    play(m, iterations[0], upto=3)
    m.feed(("alive", KEYS.alive("agent", 2), False))
    m.feed(("control", KEYS.control, encode_control(0, ABORT, reason="agent 3 died")))
    assert m.status == ABORTED
    assert not m.ended  # the others are still leaving: their rows should say so
    for i in (0, 1, 3, 4):
        m.feed(("alive", KEYS.alive("agent", i), False))
    m.feed(("alive", KEYS.alive("plant"), False))
    assert m.ended
    m.finish()
    snap = m.snapshot()
    assert [r.link for r in snap.rows] == [LEFT, LEFT, DEAD, LEFT, LEFT]
    assert snap.phi == () and snap.missed == 0  # cut short: no Φ, nothing "missed"
    screen = text(snap)
    assert "aborted" in screen.splitlines()[0] and "abort: agent 3 died" in screen
    assert "sample 3/12" in screen and "q0 cut short at sample 3" in screen

    m = monitor_for(scenario, clock, grace=2.0)
    fleet_up(m)
    play(m, iterations[0], upto=3)
    m.feed(("alive", KEYS.alive("orchestrator"), False))
    assert m.status == LOST and not m.ended
    clock.advance(2.0)
    assert m.ended


def test_the_orchestrators_phi_is_authoritative(run5):
    scenario, iterations = run5
    m = monitor_for(scenario)
    fleet_up(m)
    it = iterations[0]
    play(m, it, upto=4)  # this dashboard missed the rest of the states
    m.iteration_finished(it.q, it.kind, it.controller, it.phi)
    snap = m.snapshot()
    assert snap.phi[0].phi == it.phi
    assert f"q0 done: Φ {it.phi:.4f}" in text(snap)


# --------------------------------------------------------------------------- the picture


@pytest.fixture(scope="module")
def run12() -> tuple[Scenario, list[Iteration]]:
    scenario = short(12)
    return scenario, simulate(scenario, "ildmpc", 1).iterations


def busy_twelve(run12) -> FleetMonitor:
    """Twelve robots mid-iteration, robot 7 dead, robot 9 losing plans, many events."""
    scenario, iterations = run12
    m = monitor_for(scenario)
    fleet_up(m)
    for it in iterations[:2]:
        play(m, it)
    it = iterations[2]
    start(m, it)
    for k in range(6):
        for i in range(m.n):
            m.feed(state_msg(it, i, k))
            m.feed(cmd_msg(it, i, k, stale=1 if i == 8 else 0))
    m.feed(("alive", KEYS.alive("agent", 6), False))
    return m


@pytest.mark.parametrize("height", [24, 20, 14])
def test_twelve_robots_fit_an_80_by_24_terminal(run12, height):
    m = busy_twelve(run12)
    screen = text(m.snapshot(), width=80, height=height, footer="Ctrl-C detaches")
    lines = screen.rstrip("\n").splitlines()
    assert len(lines) <= height
    assert lines[-1].strip() == "Ctrl-C detaches"
    assert max(len(line) for line in lines) <= 80
    assert row_of(screen, 7)[1] == "DEAD"  # the worst robots are never the hidden ones
    assert row_of(screen, 9)[7] == "6"
    shown = sum(1 for r in range(1, 13) if _has_row(screen, r))
    if shown < 12:
        assert f"+{12 - shown} more robots" in screen
    if height == 24:
        assert shown == 12
        assert "Φ per iteration" in screen and "agent 7 died" in screen


def _has_row(screen: str, robot: int) -> bool:
    try:
        row_of(screen, robot)
    except AssertionError:
        return False
    return True


def test_a_larger_fleet_collapses_to_its_worst_robots(run12):
    m = busy_twelve(run12)
    screen = text(m.snapshot(), width=80, height=16)
    lines = screen.rstrip("\n").splitlines()
    assert len(lines) <= 16
    shown = [r for r in range(1, 13) if _has_row(screen, r)]
    assert 7 in shown and 9 in shown
    assert f"+{12 - len(shown)} more robots (the best): all up" in screen


def test_phi_chart_shows_each_iteration_and_the_relative_change(run5):
    scenario, iterations = run5
    m = monitor_for(scenario)
    fleet_up(m)
    for it in iterations:
        play(m, it)
    screen = text(m.snapshot())
    axis = next(line for line in screen.splitlines() if line.strip().startswith("q "))
    assert axis.split()[1:4] == ["0", "1", "2"]
    phi = [it.phi for it in iterations]
    assert phi[0] > phi[1] > phi[2]  # the two DMPC runs, then one learning iteration
    change = phi[2] / phi[1] - 1
    assert f"{change:+.2%}".replace("-", "−") + " vs q1 (best initial)" in screen
    # Once learning has begun the chart's top is the best initial Φ (what learning must
    # beat); the worse initial run above it reaches the top with ↑↑.
    chart = [line for line in screen.splitlines() if "┤" in line]
    assert len(chart) == 3
    top, bottom = chart[0].split("┤")[0].strip(), chart[-1].split("┤")[0].strip()
    assert top == f"{phi[1]:.5g}" and float(bottom) < phi[2]
    top_row = [chart[0].split("┤")[1][3 * c : 3 * c + 2] for c in range(3)]
    bottom_row = [chart[-1].split("┤")[1][3 * c : 3 * c + 2] for c in range(3)]
    assert top_row == ["↑↑", "██", "  "]
    # The smallest Φ sits a fifth of the way up: round(24 levels / 5) = 5 eighths of a row.
    assert bottom_row == ["██", "██", "▅▅"]


def test_an_empty_dashboard_renders(run5):
    scenario, _ = run5
    snap = monitor_for(scenario).snapshot()
    screen = text(snap, width=80, height=24)
    assert "waiting" in screen and "no iteration finished yet" in screen
    assert row_of(screen, 1)[1] == "?"


# --------------------------------------------------------------------------- live


def test_the_live_dashboard_folds_events_from_other_threads(run5):
    scenario, iterations = run5
    console = Console(record=True, width=100, color_system=None)  # not a terminal
    dash = Dashboard(monitor_for(scenario, grace=0.0), console, refresh_per_second=20)
    events: list[tuple] = [
        ("alive", KEYS.alive("orchestrator"), True),
        ("alive", KEYS.alive("plant"), True),
    ]
    events += [("alive", KEYS.alive("agent", i), True) for i in range(scenario.n)]
    for it in iterations:
        events.append(("control", KEYS.control, encode_control(it.q, START, spec=spec_of(it))))
        for k in range(SAMPLES + 1):
            events += [state_msg(it, i, k) for i in range(scenario.n)]
            if k < SAMPLES:
                events += [cmd_msg(it, i, k) for i in range(scenario.n)]
    events.append(("control", KEYS.control, encode_control(0, STOP, reason="run finished")))

    def publish() -> None:
        for event in events:
            dash.put(*event)

    with dash:
        sender = threading.Thread(target=publish)
        sender.start()
        assert dash.wait(30.0)
        sender.join()
    dash.iteration_finished(iterations[-1])  # after stop: folded once more, harmless
    assert dash.snapshot().status == FINISHED
    final = console.export_text()  # the last frame, printed when the display stopped
    assert final.endswith("\n") and not final.endswith("\n\n\n")
    assert "finished" in final
    assert f"Φ₂ = {iterations[-1].phi:.4f}" in final
    assert all(row_of(final, i + 1)[1] == "up" for i in range(scenario.n))
    assert dash.snapshot().rows[0].link == UP


def spec_of(it: Iteration) -> IterationSpec:
    return IterationSpec(it.q, it.kind, it.controller, {})


def test_iterations_total_follows_the_schedule():
    scenario = short()
    m = FleetMonitor(scenario, controller="ildmpc", iterations=4)
    assert m.iterations_total == len(Schedule(scenario, "ildmpc", 4).initial_runs()) + 4
    assert FleetMonitor(scenario, controller="dmpc", iterations=4).iterations_total == 1


def test_a_signal_while_folding_reaches_the_caller_and_a_fold_bug_does_not(run5, monkeypatch):
    """SIGTERM's handler raises Terminated in whatever the main thread is doing, folding
    included: the dashboard must let it through; a bug in folding one event it logs."""
    scenario, iterations = run5
    m = monitor_for(scenario)
    dash = Dashboard(m, Console(record=True, width=100, color_system=None))
    fold = m.feed

    def feed(event: tuple) -> None:
        if event[0] == "bug":
            raise IndexError("a bug in folding")
        if event[0] == "signal":
            signal.raise_signal(signal.SIGTERM)
        fold(event)

    monkeypatch.setattr(m, "feed", feed)
    previous = signal.getsignal(signal.SIGTERM)
    install_signal_handlers()
    try:
        dash.put("bug")
        dash.put(*state_msg(iterations[0], 0, 0))
        assert not dash.wait(0.01)
        assert dash.snapshot().q == 0  # the event after the bug was folded
        dash.put("signal")
        with pytest.raises(Terminated):
            dash.wait(1.0)
    finally:
        signal.signal(signal.SIGTERM, previous)
        signal.signal(signal.SIGINT, signal.default_int_handler)
