"""The radio's impairments: the seeded link models converge to what they are configured
with, latency counts in whole samples in lockstep, every fate is a function of the seed
and the message alone, bad settings are one-line bad input — and, with real processes,
a lossy run completes with finite Φ and counts what it lost, the same seed gives the
same run bit for bit, and an impaired run is exactly the in-process `simulate_radio`."""

from __future__ import annotations

import itertools
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from netutil import PATIENT, assert_launch_refuses, launch_argv, running, short_scenario, summary

from ildmpc.model import nominal_model
from ildmpc.radio import (
    COMMANDS,
    PLANS,
    PLANT,
    STATES,
    LinkModel,
    LinkModelError,
    Medium,
    OwnState,
    RadioConfig,
    delay_sequence,
    link_draws,
    loss_sequence,
    parse_impair,
    radio_from_dict,
    simulate_radio,
)
from ildmpc.scenario import ScenarioError, load_scenario
from ildmpc.simulate import simulate
from ildmpc.summary import DEGRADATION
from orchestrator import cli

SCENARIO = load_scenario("lane-change")
LONG = 200_000  # messages: the loss rate is then within ±0.005 at 5σ for p ≤ 0.5


def bursts(lost: np.ndarray) -> np.ndarray:
    """The lengths of the runs of consecutive losses."""
    edges = np.diff(np.concatenate([[0], lost.astype(int), [0]]))
    return np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)


# --------------------------------------------------------------------------- loss models


@pytest.mark.parametrize("p", [0.05, 0.2, 0.4])
def test_bernoulli_loss_rate_and_its_bursts(p: float) -> None:
    lost = loss_sequence(LinkModel(loss=p), np.random.default_rng(11), LONG)
    assert lost.mean() == pytest.approx(p, abs=5 * math.sqrt(p * (1 - p) / LONG))
    # Independent losses: a burst goes on with probability p, so its mean is 1 / (1 − p).
    assert bursts(lost).mean() == pytest.approx(1 / (1 - p), rel=0.03)


@pytest.mark.parametrize(("p", "burst"), [(0.1, 3.0), (0.2, 5.0), (0.4, 2.0), (0.3, 1.0)])
def test_gilbert_elliott_loss_rate_and_mean_burst_length(p: float, burst: float) -> None:
    model = LinkModel(loss=p, burst=burst)
    lost = loss_sequence(model, np.random.default_rng(5), LONG)
    runs = bursts(lost)
    assert lost.mean() == pytest.approx(p, rel=0.05)
    assert runs.mean() == pytest.approx(burst, rel=0.05)
    if burst > 1:
        # Bursty indeed: longer runs than independent losses at the same rate would give.
        assert runs.mean() > 1 / (1 - p) * 1.2


def test_no_loss_loses_nothing_and_total_loss_everything() -> None:
    rng = np.random.default_rng(0)
    assert not loss_sequence(LinkModel(), rng, 1000).any()
    assert not loss_sequence(LinkModel(loss=0.0, burst=4.0), rng, 1000).any()
    assert loss_sequence(LinkModel(loss=1.0), rng, 1000).all()


@pytest.mark.parametrize(
    ("fields", "bad"),
    [
        ({"loss": 1.5}, "loss"),
        ({"loss": -0.1}, "loss"),
        ({"latency_ms": math.nan}, "latency_ms"),
        ({"jitter_ms": -1.0}, "jitter_ms"),
        ({"burst": 0.5, "loss": 0.1}, "burst"),
        ({"burst": 2.0, "loss": 0.9}, "loss"),  # a mean burst of 2 allows loss ≤ 2/3
        ({"burst": 3.0, "loss": 1.0}, "loss"),
    ],
)
def test_impossible_link_models_name_their_field(fields: dict, bad: str) -> None:
    with pytest.raises(LinkModelError) as err:
        LinkModel(**fields)
    assert err.value.field_name == bad


# --------------------------------------------------------------------------- latency


def test_latency_in_lockstep_is_a_whole_number_of_samples() -> None:
    dt = SCENARIO.dt  # 0.1 s
    assert LinkModel(latency_ms=0).delay_samples(dt) == (0, 0)
    assert LinkModel(latency_ms=1).delay_samples(dt) == (1, 0)  # ⌈1/100⌉: one sample late
    assert LinkModel(latency_ms=100).delay_samples(dt) == (1, 0)
    assert LinkModel(latency_ms=300).delay_samples(dt) == (3, 0)  # not 4 from 300/100.000…1
    assert LinkModel(latency_ms=301, jitter_ms=150).delay_samples(dt) == (4, 2)


def test_jitter_draws_every_whole_sample_from_latency_to_latency_plus_jitter() -> None:
    model = LinkModel(latency_ms=100, jitter_ms=200)
    samples, seconds = delay_sequence(model, np.random.default_rng(3), 30_000, 0.1)
    assert set(samples.tolist()) == {1, 2, 3}
    counts = np.bincount(samples)[1:] / len(samples)
    np.testing.assert_allclose(counts, 1 / 3, atol=0.02)  # uniform over 0 … 2 samples
    assert seconds.min() >= 0.1 and seconds.max() <= 0.3  # real time: 100 … 300 ms


def test_a_medium_delivers_in_slot_s_plus_delay() -> None:
    config = RadioConfig(impair=frozenset({STATES}), default=LinkModel(latency_ms=200))
    medium = Medium(config, SCENARIO)
    medium.start(0)
    medium.send(STATES, PLANT, 2, 5, b"state 5", now=5)
    assert medium.due(STATES, 6) == []
    (got,) = medium.due(STATES, 7)
    assert (got.receiver, got.index, got.payload) == (2, 5, b"state 5")
    assert medium.take_counts(2) == {"states_late": 1}


# --------------------------------------------------------------------------- determinism


def test_draws_depend_on_the_seed_the_link_and_the_iteration_only() -> None:
    model = LinkModel(latency_ms=50, jitter_ms=300, loss=0.3, burst=3.0)
    link = (PLANS, 1, 0)

    def draws(seed: int = 1, link: tuple = link, q: int = 0):  # type: ignore[type-arg]
        d = link_draws(model, seed, link, q, 500, 0.1)
        return np.concatenate([d.lost, d.samples, d.seconds])

    np.testing.assert_array_equal(draws(), draws())
    for other in (
        draws(seed=2),
        draws(link=(PLANS, 0, 1)),
        draws(link=(STATES, -1, 0)),
        draws(q=1),
    ):
        assert not np.array_equal(draws(), other)
    # Losses and delays are separate streams: the same messages are lost whatever the delay.
    lossy = link_draws(LinkModel(loss=0.3), 1, link, 0, 500, 0.1).lost
    np.testing.assert_array_equal(
        lossy,
        link_draws(LinkModel(loss=0.3, latency_ms=300, jitter_ms=100), 1, link, 0, 500, 0.1).lost,
    )


def test_a_message_fate_does_not_depend_on_the_order_links_are_served() -> None:
    config = RadioConfig(impair=frozenset({PLANS, COMMANDS}), default=LinkModel(loss=0.5))
    messages = [(PLANS, j, i, k) for k in range(30) for j, i in [(0, 1), (1, 0), (2, 1)]]
    messages += [(COMMANDS, i, PLANT, k) for k in range(30) for i in range(3)]

    def delivered(order: list) -> set:  # type: ignore[type-arg]
        medium = Medium(config, SCENARIO)
        medium.start(4)
        for kind, j, i, k in order:
            medium.send(kind, j, i, k, None, now=k)
        out = {(d.kind, d.sender, d.receiver, d.index) for d in medium.due(PLANS, 99)}
        return out | {(d.kind, d.sender, d.receiver, d.index) for d in medium.due(COMMANDS, 99)}

    forward = delivered(messages)
    assert forward == delivered(messages[::-1]) == delivered(sorted(messages, key=lambda m: m[3]))
    assert 0.35 < len(forward) / len(messages) < 0.65


# --------------------------------------------------------------------------- configuration


def test_a_radio_table_with_per_link_entries() -> None:
    table = {
        "seed": 4,
        "impair": ["plans", "commands"],
        "loss": 0.1,
        "burst": 2,
        "links": [
            {"from": 2, "to": 3, "loss": 0.3},
            {"from": "plant", "to": 1, "latency_ms": 100},
            {"from": 5, "to": "plant", "loss": 0.5, "burst": 0},
        ],
    }
    config = radio_from_dict(table, SCENARIO)
    assert config.seed == 4 and config.impair == {PLANS, COMMANDS}
    assert config.model((PLANS, 1, 2)) == LinkModel(loss=0.3, burst=2.0)  # inherits the burst
    assert config.model((PLANS, 0, 1)) == LinkModel(loss=0.1, burst=2.0)
    # The states are not impaired by default, so robot 1's entry starts from a perfect link.
    assert config.model((STATES, PLANT, 0)) == LinkModel(latency_ms=100)
    assert config.model((STATES, PLANT, 1)) == LinkModel()
    assert config.model((COMMANDS, 4, PLANT)) == LinkModel(loss=0.5)  # burst 0: Bernoulli
    assert radio_from_dict(config.as_dict(), SCENARIO) == config  # the record reads back
    assert config.active and not RadioConfig().active


@pytest.mark.parametrize(
    ("table", "field"),
    [
        ({"loss": 2}, "radio.loss"),
        ({"loss": "lots"}, "radio.loss"),
        ({"burst": 3, "loss": 0.8}, "radio.loss"),
        ({"seed": -1}, "radio.seed"),
        ({"impair": "everything"}, "radio.impair"),
        ({"speed": 1}, "radio.speed"),
        ({"links": [{"from": 3, "to": 5}]}, "radio.links[0].to"),  # 5 does not take 3's plans
        ({"links": [{"from": 9, "to": 1}]}, "radio.links[0].from"),
        ({"links": [{"to": 1}]}, "radio.links[0].from"),
        ({"links": [{"from": "plant", "to": "plant"}]}, "radio.links[0].to"),
        ({"links": [{"from": 2, "to": 1}, {"from": 2, "to": 1}]}, "radio.links[1].from"),
        ({"links": [{"from": 2, "to": 1, "loss": 1.2}]}, "radio.links[0].loss"),
        ({"links": [{"from": 2, "to": 1, "colour": 1}]}, "radio.links[0].colour"),
    ],
)
def test_a_bad_radio_table_names_its_field(table: dict, field: str) -> None:
    with pytest.raises(ScenarioError) as err:
        radio_from_dict(table, SCENARIO, source="x.toml")
    assert err.value.field_name == field and err.value.source == "x.toml"


def test_impair_names() -> None:
    assert parse_impair("all") == {PLANS, STATES, COMMANDS}
    assert parse_impair("plans,commands") == {PLANS, COMMANDS}
    assert parse_impair(["states"]) == {STATES}
    assert parse_impair("none") == frozenset()


@pytest.mark.parametrize(
    "args",
    [
        ["--loss", "1.5"],
        ["--loss", "x"],
        ["--latency", "-5"],
        ["--jitter", "inf"],
        ["--burst", "2", "--loss", "0.9"],
        ["--burst", "0.5"],
        ["--seed", "-1"],
        ["--impair", "radio"],
        ["--radio", "no-such-file.toml"],
    ],
)
def test_bad_impairment_options_are_one_line_and_status_2(
    tmp_path: Path, args: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    assert_launch_refuses(tmp_path / "r", args, lambda: capsys.readouterr().err)


def test_a_bad_radio_file_names_the_file_and_the_field(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    radio = tmp_path / "radio.toml"
    radio.write_text("[radio]\nloss = 0.1\n[[radio.links]]\nfrom = 1\nto = 4\n")
    assert cli.main(["launch", "--out", str(tmp_path / "r"), "--radio", str(radio)]) == 2
    err = capsys.readouterr().err.strip()
    assert f"{radio}: radio.links[0].to: robot 4 does not take robot 1's plans" in err


# --------------------------------------------------------------------------- own state


def test_own_state_rolls_the_newest_state_forward_with_the_commanded_inputs() -> None:
    robot = SCENARIO.robots[1]
    own = OwnState(SCENARIO, 1)
    x, rho = own.estimate(0)
    np.testing.assert_array_equal(x, robot.x0)
    assert rho == robot.rho0
    model = nominal_model(robot, SCENARIO.dt)
    inputs = [np.array([0.1 * k, -0.05 * k]) for k in range(6)]
    for k, u in enumerate(inputs):
        own.commanded(k, u)
    own.observe(2, [0.5, -0.2, 0.1], 3.0)
    own.observe(1, [9.0, 9.0, 9.0], 9.0)  # an older state changes nothing
    want_x, want_rho = np.array([0.5, -0.2, 0.1]), 3.0
    for k in (2, 3, 4):
        want_x, want_rho = model.step(want_x, want_rho, inputs[k])
    x, rho = own.estimate(5)
    np.testing.assert_allclose(x, want_x, rtol=0, atol=1e-15)
    assert rho == pytest.approx(want_rho, abs=1e-15)
    own.reset()
    np.testing.assert_array_equal(own.estimate(3)[0], own.estimate(3)[0])
    assert own.k == 0 and own.inputs == {}


def test_own_state_following_ildmpc_predicts_the_uncertain_disturbed_plant_exactly() -> None:
    """ILDMPC's identified model and learned one-step offsets reproduce the true plant
    (λ = (−0.3, 0.5) and the disturbance) along any inputs: a robot whose state is late
    predicts it right. The nominal model, which DMPC iterations use, does not."""
    from ildmpc.controllers import make_controller
    from ildmpc.iteration import IterationSpec
    from ildmpc.learning import RobotLearner
    from ildmpc.memory import LEARNING
    from ildmpc.model import Plant

    scenario = short_scenario("lane-change", 40)
    history = simulate(scenario, "ildmpc", 1)
    robot = 1
    learner = RobotLearner(scenario, robot)
    for it in history.iterations:
        learner.remember_iteration(it)
    spec = IterationSpec(len(history.iterations), LEARNING, "ildmpc")
    controller = make_controller(scenario, robot, spec, learner)
    following, nominal = OwnState(scenario, robot), OwnState(scenario, robot)
    following.follow(controller)
    plant = Plant(scenario)
    plant.reset()
    rng = np.random.default_rng(3)
    steps = 25
    for k in range(steps):  # inputs of no iteration: the offsets are not a replay
        u = rng.uniform(-0.5, 0.5, size=(scenario.n, 2)) * scenario.u_max
        following.commanded(k, u[robot])
        nominal.commanded(k, u[robot])
        plant.step(k, u)
    x, rho = following.estimate(steps)
    np.testing.assert_allclose(x, plant.x[robot], rtol=0, atol=1e-9)
    assert rho == pytest.approx(float(plant.rho[robot]), abs=1e-9)
    assert np.max(np.abs(nominal.estimate(steps)[0] - plant.x[robot])) > 1e-3


# --------------------------------------------------------------------------- command delay


@pytest.mark.parametrize("latency_ms", [100, 200])
def test_a_robot_that_plans_for_its_command_delay_keeps_learning(latency_ms: int) -> None:
    """Commands 1 or 2 samples late on every command link: each robot solves at k for
    k + d from its predicted state, so the plant applies what it planned — no command
    counts as held, and the learning iterations never raise Φ (before, 2 samples made them
    diverge, Φ ≈ 7000)."""
    config = radio_from_dict({"impair": "commands", "latency_ms": latency_ms}, SCENARIO)
    assert config.command_delays(SCENARIO.n, SCENARIO.dt) == (latency_ms // 100,) * SCENARIO.n
    run = simulate_radio(SCENARIO, "ildmpc", 3, config)
    phi = [it.phi for it in run.iterations]
    learning = phi[2:]
    assert learning[0] <= min(phi[:2]) * (1 + 1e-6), phi
    assert all(b <= a * (1 + 1e-6) for a, b in itertools.pairwise(learning)), phi
    assert all(
        r.held_commands == 0 and r.failed_solves == 0 for it in run.iterations for r in it.robots
    )


def test_the_whole_iteration_plan_keeps_the_inputs_before_the_first_command() -> None:
    """With a command delay d the plant applies its own inputs for the first d samples of
    every iteration: the reference a robot tracks keeps them (else the shifted candidate
    starts from a state the plant never reaches, and Φ rose at 2 and 3 samples of delay)."""
    from ildmpc.learning import RobotLearner

    d = 3
    config = radio_from_dict({"impair": "commands", "latency_ms": 100 * d}, SCENARIO)
    history = simulate_radio(SCENARIO, "ildmpc", 0, config)  # the two initial runs
    learner = RobotLearner(SCENARIO, 1)
    learner.delay = d
    for it in history.iterations:
        learner.remember_iteration(it)
    learned = learner.learn()
    best, reference = learned.safe_set[0], learned.reference
    assert reference.gain > 0
    np.testing.assert_array_equal(reference.u[:d], best.u[:d])
    assert np.abs(reference.u[d:] - best.u[d:]).max() > 1e-3


def test_a_delayed_decision_is_for_k_plus_d_and_its_plan_starts_at_k() -> None:
    from ildmpc.controllers import make_controller
    from ildmpc.controllers.base import IDLE
    from ildmpc.iteration import IterationSpec
    from ildmpc.learning import RobotLearner
    from ildmpc.memory import INITIAL
    from ildmpc.plans import NeighbourPlan
    from ildmpc.radio import decide
    from ildmpc.wire import Limits

    robot, d, samples = 1, 2, SCENARIO.samples
    spec = IterationSpec(0, INITIAL, "dmpc", {"input_weight": 0.5})
    controller = make_controller(SCENARIO, robot, spec, RobotLearner(SCENARIO, robot))
    own = OwnState(SCENARIO, robot)
    own.follow(controller)
    plans = {
        j: NeighbourPlan.initial(SCENARIO.robots[j].rho0, SCENARIO.robots[j].rho_rate)
        for j in controller.listens_to
    }
    x0, rho0 = own.estimate(0)
    first = decide(controller, own, 0, d, x0, rho0, plans, samples)
    limits = Limits.of(SCENARIO, [0, d, 0, 0, 0])
    assert len(first.rho_plan) == limits.plan_length(0, robot) == SCENARIO.horizon + d + 1
    # ρ over 0 … d−1 is its prediction with the zero inputs the plant holds meanwhile.
    want = [own.estimate(t)[1] for t in range(d)]
    np.testing.assert_array_equal(first.rho_plan[:d], want)
    assert first.result is not None and first.result.status == "solved"
    assert first.rho_plan[d] == pytest.approx(own.estimate(d)[1])  # the solve's ρ(k+d|k)
    # The last d samples: nothing to decide.
    k = samples - d
    late = decide(controller, own, k, d, *own.estimate(k), plans, samples)
    assert late.result is None and late.status == IDLE and not late.u.any()
    assert len(late.rho_plan) == limits.plan_length(k, robot) == d + 1


# --------------------------------------------------------------------------- real runs

TIMEOUT = 240  # bounds a broken run; never asserted
SHORT = ["--samples", "30", "--iterations", "1", *PATIENT]


def launched(out: Path, *args: str) -> dict:
    with running(launch_argv(out, *SHORT, *args)) as proc:
        _, stderr = proc.communicate(timeout=TIMEOUT)
    assert proc.returncode == 0, stderr
    s = summary(out)
    s["stderr"] = stderr
    return s


def phis(s: dict) -> list[float]:
    return [it["phi"] for it in s["iterations"]]


def test_a_run_at_20_percent_loss_on_the_plan_links_completes_and_counts_it(
    tmp_path: Path,
) -> None:
    a = launched(tmp_path / "a", "--loss", "0.2", "--seed", "7")
    assert all(math.isfinite(p) for p in phis(a))
    assert a["radio"]["loss"] == 0.2 and a["radio"]["impair"] == ["plans"]
    for it in a["iterations"]:
        assert it["plans_lost"] > 0 and it["stale_plans"] > 0 and it["messages_lost"] > 0
        assert it["held_commands"] == 0 and it["states_predicted"] == 0  # plans only
        assert sum(it["per_robot"]["plans_lost"]) == it["plans_lost"]
    # About a fifth of the plans that crossed the radio: T + 1 per link and iteration.
    links = sum(
        len(set(SCENARIO.neighbours(i)) | set(SCENARIO.out_neighbours(i))) for i in range(5)
    )
    crossed = len(a["iterations"]) * links * 31
    assert 0.12 < a["degradation"]["plans_lost"] / crossed < 0.28
    assert (tmp_path / "a" / "radio.json").is_file()

    # The same seed: the same run, bit for bit. Another seed: another run.
    b = launched(tmp_path / "b", "--loss", "0.2", "--seed", "7")
    assert phis(b) == phis(a)
    assert b["degradation"] == a["degradation"]
    c = launched(tmp_path / "c", "--loss", "0.2", "--seed", "8")
    assert phis(c) != phis(a)


def test_a_run_with_every_link_lossy_and_late_is_the_in_process_radio_run_to_the_bit(
    tmp_path: Path,
) -> None:
    """Bounded waits everywhere: a run with lost and late plans, states and commands
    terminates with finite Φ — and it is exactly `simulate_radio` with the same radio:
    the same Φ to the last bit and the same counts of everything lost, late, stale, held
    and predicted."""
    radio = tmp_path / "radio.toml"
    radio.write_text(
        "[radio]\nimpair = 'all'\nloss = 0.2\nburst = 2\njitter_ms = 150\nseed = 5\n"
        "[[radio.links]]\nfrom = 'plant'\nto = 2\nlatency_ms = 100\njitter_ms = 100\n"
        "[[radio.links]]\nfrom = 4\nto = 'plant'\nlatency_ms = 150\n"
        "[[radio.links]]\nfrom = 2\nto = 1\nlatency_ms = 300\nloss = 0\n"
    )
    s = launched(tmp_path / "run", "--radio", str(radio))
    assert all(math.isfinite(p) for p in phis(s))
    # Robot 4's commands take 150 ms, 2 samples: its agent plans for them (the jitter of
    # every link comes on top, unplanned).
    assert s["command_delays"] == [0, 0, 0, 2, 0]
    d = s["degradation"]
    for name in DEGRADATION:
        assert d[name] > 0, name

    scenario = short_scenario("lane-change", 30)
    config = radio_from_dict(tomllib.loads(radio.read_text())["radio"], scenario)
    expected = simulate_radio(scenario, "ildmpc", 1, config)
    assert phis(s) == [it.phi for it in expected.iterations]
    assert_counts_equal(s, expected.iterations)
    assert s["messages_rejected"]["fleet"] == 0  # no late plan is mistaken for a stale one


def assert_counts_equal(s: dict, expected: list) -> None:
    """Every count of the networked run — by the plant (in its states) and by the agents
    (in their commands, which the orchestrator waits for even when the plant held them) —
    is the in-process run's, per iteration and robot."""
    for entry, it in zip(s["iterations"], expected, strict=True):
        assert entry["commands_missing"] == 0, entry["q"]
        for name in DEGRADATION:
            want = [getattr(r, name) for r in it.robots]
            assert entry["per_robot"][name] == want, (entry["q"], name, s.get("restarts"))


def test_counts_at_40_percent_loss_on_every_link_are_the_in_process_radio_runs(
    tmp_path: Path,
) -> None:
    """Many commands are held here (their plant copy lost): their direct copies reach the
    orchestrator after the state that says so, and still count (issue 9, case 6)."""
    s = launched(tmp_path / "run", "--loss", "0.4", "--impair", "all", "--seed", "3")
    scenario = short_scenario("lane-change", 30)
    config = radio_from_dict({"loss": 0.4, "impair": "all", "seed": 3}, scenario)
    expected = simulate_radio(scenario, "ildmpc", 1, config)
    assert phis(s) == [it.phi for it in expected.iterations]
    assert s["degradation"]["held_commands"] > 0
    assert_counts_equal(s, expected.iterations)


def test_the_in_process_radio_run_without_impairment_is_simulate() -> None:
    scenario = short_scenario("lane-change", 30)
    plain = simulate(scenario, "ildmpc", 1)
    radio = simulate_radio(scenario, "ildmpc", 1, RadioConfig())
    assert [it.phi for it in radio.iterations] == [it.phi for it in plain.iterations]
    assert all(r.messages_lost == 0 for it in radio.iterations for r in it.robots)


def test_a_real_time_run_with_every_link_impaired_completes(tmp_path: Path) -> None:
    """--realtime: the links delay in seconds and the plant steps on the clock; the run
    still ends, with finite Φ. A state 30–50 ms late misses the start of its sample (the
    robot predicts it); a command that late still makes its step (only lost ones are held)."""
    radio = tmp_path / "radio.toml"
    radio.write_text("[radio]\nimpair = 'all'\nloss = 0.2\nlatency_ms = 30\njitter_ms = 20\n")
    argv = launch_argv(tmp_path / "run", "--samples", "12", "--iterations", "1", "--realtime")
    with running([*argv, *PATIENT, "--radio", str(radio)]) as proc:
        _, stderr = proc.communicate(timeout=TIMEOUT)
    assert proc.returncode == 0, stderr
    s = summary(tmp_path / "run")
    assert all(math.isfinite(p) for p in phis(s))
    d = s["degradation"]
    assert d["plans_late"] > 0 and d["states_late"] > 0 and d["commands_late"] > 0
    assert d["states_predicted"] > 0 and d["held_commands"] > 0
