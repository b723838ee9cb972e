"""The iteration memory in SQLite: exact round trips, one transaction per iteration, and a
file that stays consistent when its writer dies mid-iteration."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from netutil import hold_write_lock_argv

from ildmpc.memory import INITIAL, LEARNING, Iteration, RobotTrajectory
from ildmpc.scenario import load_scenario
from runstore.store import SCHEMA_VERSION, IterationStore, StoreError, pack, unpack

SAMPLES = 12
ROBOTS = 3


def make_iteration(q: int, seed: int | None = None, *, n: int = ROBOTS) -> Iteration:
    """An evaluated iteration with awkward float64 values (bit patterns must survive)."""
    rng = np.random.default_rng(q if seed is None else seed)
    robots = []
    for i in range(n):
        tr = RobotTrajectory(
            x=rng.normal(size=(SAMPLES + 1, 3)),
            rho=np.cumsum(rng.uniform(size=SAMPLES + 1)) + 10 * i,
            u=rng.normal(size=(SAMPLES, 2)),
            solve_ms=rng.exponential(size=SAMPLES),
            terminal_residual=np.abs(rng.normal(size=SAMPLES)) * 1e-9,
            failed_solves=i,
            stale_plans=2 * i + q,
            held_commands=3,
            messages_rejected=q + 7,
        )
        tr.x[0, 0] = -0.0
        tr.x[1, 1] = 5e-324  # the smallest subnormal
        tr.x[2, 2] = np.nextafter(1.0, 2.0)
        tr.solve_ms[0] = np.inf
        robots.append(tr)
    it = Iteration(
        q=q,
        kind=INITIAL if q < 2 else LEARNING,
        controller="dmpc" if q < 2 else "ildmpc",
        robots=robots,
        params={"input_weight": 0.5} if q < 2 else {},
    )
    it.phi_per_robot = rng.uniform(size=n) * 10
    it.cost_to_go = rng.uniform(size=(n, SAMPLES + 1))
    return it


def same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    return (
        a.dtype == np.float64
        and a.shape == b.shape
        and np.asarray(a, "<f8").tobytes() == np.asarray(b, "<f8").tobytes()
    )


def assert_same_iteration(got: Iteration, want: Iteration) -> None:
    assert (got.q, got.kind, got.controller, got.params) == (
        want.q,
        want.kind,
        want.controller,
        want.params,
    )
    assert same_bits(got.phi_per_robot, want.phi_per_robot)
    assert same_bits(got.cost_to_go, want.cost_to_go)
    assert len(got.robots) == len(want.robots)
    for g, w in zip(got.robots, want.robots, strict=True):
        for name in ("x", "rho", "u", "solve_ms", "terminal_residual"):
            assert same_bits(getattr(g, name), getattr(w, name)), name
        for name in ("failed_solves", "stale_plans", "held_commands", "messages_rejected"):
            assert getattr(g, name) == getattr(w, name), name


def test_pack_round_trip_is_bit_exact() -> None:
    values = np.array([0.0, -0.0, 5e-324, np.inf, -np.inf, np.pi, 1e308]).reshape(7, 1)
    data, shape = pack(values)
    assert shape == "7,1" and len(data) == 7 * 8
    back = unpack(data, shape)
    assert same_bits(back, values) and back.flags.writeable
    nan = unpack(*pack(np.array([np.nan])))
    assert np.isnan(nan[0])
    assert float(unpack(*pack(np.float64(2.5)))) == 2.5


def test_iterations_round_trip(tmp_path: Path) -> None:
    saved = [make_iteration(q) for q in range(4)]
    with IterationStore(tmp_path / "memory.sqlite") as store:
        for it in saved:
            store.save_iteration(it)
        assert store.finished() == [0, 1, 2, 3] and len(store) == 4
    with IterationStore(tmp_path / "memory.sqlite", readonly=True) as store:
        loaded = store.iterations()
    assert [it.q for it in loaded] == [0, 1, 2, 3]
    for got, want in zip(loaded, saved, strict=True):
        assert_same_iteration(got, want)


def test_saved_in_any_order_read_in_q_order(tmp_path: Path) -> None:
    with IterationStore(tmp_path / "m.sqlite") as store:
        for q in (2, 0, 1):
            store.save_iteration(make_iteration(q))
        assert [it.q for it in store.iterations()] == [0, 1, 2]


def test_stored_iteration_matches_robot_memory(tmp_path: Path) -> None:
    it = make_iteration(2)
    with IterationStore(tmp_path / "m.sqlite") as store:
        store.save_iteration(it)
        assert store.stored_iteration(0, 3) is None
        assert store.stored_iteration(ROBOTS, 2) is None
        for i in range(ROBOTS):
            got, want = store.stored_iteration(i, 2), it.robot_memory(i)
            assert got is not None
            assert got.q == want.q == 2
            assert got.phi == want.phi
            assert got.fleet_phi == want.fleet_phi == it.phi
            for name in ("x", "rho", "u", "cost_to_go"):
                assert same_bits(getattr(got, name), getattr(want, name)), name


def test_real_evaluated_iteration_round_trip(tmp_path: Path) -> None:
    """An iteration evaluated with the real cost (Φ, cost-to-go) of a real scenario."""
    scenario = load_scenario("lane-change")
    it = make_iteration(0, n=scenario.n)
    for r in it.robots:
        r.x[0, 0] = 0.1  # keep Φ finite and ordinary
        r.solve_ms[0] = 1.0
    it.evaluate(scenario)
    with IterationStore(tmp_path / "m.sqlite") as store:
        store.save_iteration(it)
        (back,) = store.iterations()
    assert_same_iteration(back, it)
    assert back.phi == it.phi


def test_meta_round_trip_and_update(tmp_path: Path) -> None:
    with IterationStore(tmp_path / "m.sqlite") as store:
        store.set_meta(scenario="lane-change", robots=5, seed=None, source=tmp_path / "s.toml")
        store.set_meta(robots=np.int64(12), impairments={"loss": 0.1, "latency_ms": [5, 2]})
    with IterationStore(tmp_path / "m.sqlite") as store:
        assert store.meta() == {
            "scenario": "lane-change",
            "robots": 12,
            "seed": None,
            "source": str(tmp_path / "s.toml"),
            "impairments": {"loss": 0.1, "latency_ms": [5, 2]},
        }
        with pytest.raises(TypeError):
            store.set_meta(bad=object())
        assert "bad" not in store.meta()


def test_a_finished_iteration_is_final(tmp_path: Path) -> None:
    with IterationStore(tmp_path / "m.sqlite") as store:
        store.save_iteration(make_iteration(0))
        with pytest.raises(StoreError, match="already stored"):
            store.save_iteration(make_iteration(0, seed=99))
        (it,) = store.iterations()
        assert_same_iteration(it, make_iteration(0))


def test_unevaluated_iteration_is_refused(tmp_path: Path) -> None:
    it = make_iteration(0)
    it.phi_per_robot = np.zeros(0)
    with IterationStore(tmp_path / "m.sqlite") as store:
        with pytest.raises(StoreError, match="evaluated"):
            store.save_iteration(it)
        assert store.iterations() == []


def test_wal_and_schema(tmp_path: Path) -> None:
    path = tmp_path / "m.sqlite"
    with IterationStore(path) as store:
        store.save_iteration(make_iteration(0))
    conn = sqlite3.connect(path)
    try:
        assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert conn.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
        assert conn.execute("SELECT COUNT(*) FROM trajectories").fetchone()[0] == ROBOTS
        row = conn.execute("SELECT kind, controller, robots, samples, params FROM iterations")
        assert row.fetchone() == (
            "initial",
            "dmpc",
            ROBOTS,
            SAMPLES,
            json.dumps({"input_weight": 0.5}),
        )
    finally:
        conn.close()


def test_failure_inside_a_transaction_rolls_the_whole_iteration_back(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    store = IterationStore(tmp_path / "m.sqlite")
    store.save_iteration(make_iteration(0))
    real = IterationStore._insert_trajectory

    def fail_on_second_robot(self, conn, it, i, robot):  # type: ignore[no-untyped-def]
        if i == 1:
            raise OSError("disk pulled out")
        real(self, conn, it, i, robot)

    monkeypatch.setattr(IterationStore, "_insert_trajectory", fail_on_second_robot)
    with pytest.raises(OSError):
        store.save_iteration(make_iteration(1))
    monkeypatch.undo()
    assert store.finished() == [0]
    store.save_iteration(make_iteration(1))  # the store is still usable, q=1 still free
    store.close()
    with IterationStore(tmp_path / "m.sqlite") as again:
        assert again.finished() == [0, 1]


def test_closing_without_commit_keeps_only_finished_iterations(tmp_path: Path) -> None:
    path = tmp_path / "m.sqlite"
    with IterationStore(path) as store:
        store.save_iteration(make_iteration(0))
    # A writer that began an iteration and went away before committing it.
    conn = sqlite3.connect(path, isolation_level=None)
    conn.execute("BEGIN IMMEDIATE")
    conn.execute(
        "INSERT INTO iterations (q, kind, controller, robots, samples, phi, params, saved_at)"
        " VALUES (1, 'learning', 'ildmpc', 3, 12, 1.0, '{}', 0)"
    )
    conn.close()
    with IterationStore(path) as store:
        assert store.finished() == [0]
        assert_same_iteration(store.iterations()[0], make_iteration(0))


def test_reader_sees_only_committed_iterations(tmp_path: Path) -> None:
    path = tmp_path / "m.sqlite"
    writer = IterationStore(path)
    writer.save_iteration(make_iteration(0))
    reader = IterationStore(path, readonly=True)
    try:
        with pytest.raises(KeyboardInterrupt), writer._transaction() as conn:
            conn.execute(
                "INSERT INTO iterations (q, kind, controller, robots, samples, phi, params,"
                " saved_at) VALUES (1, 'learning', 'ildmpc', 3, 12, 1.0, '{}', 0)"
            )
            assert reader.finished() == [0]  # WAL: not blocked, and sees q=0 only
            raise KeyboardInterrupt  # the writer is interrupted before it commits
        assert reader.finished() == writer.finished() == [0]
        with pytest.raises(StoreError, match="read-only"):
            reader.set_meta(x=1)
    finally:
        reader.close()
        writer.close()


WRITER = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    sys.path.insert(0, sys.argv[2])
    from test_store import make_iteration
    from runstore.store import IterationStore

    real = IterationStore._insert_trajectory

    def slow(self, conn, it, i, robot):
        real(self, conn, it, i, robot)
        if it.q == 3 and i == 1:
            print("mid-iteration", flush=True)
            time.sleep(60)

    IterationStore._insert_trajectory = slow
    store = IterationStore(Path(sys.argv[1]))
    store.set_meta(scenario="lane-change")
    for q in range(5):
        store.save_iteration(make_iteration(q))
        print(f"saved {q}", flush=True)
    """
)


def test_kill_9_mid_iteration_leaves_every_finished_iteration(tmp_path: Path) -> None:
    path = tmp_path / "memory.sqlite"
    child = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(path), str(Path(__file__).parent)],
        stdout=subprocess.PIPE,
        text=True,
    )
    lines = []
    try:
        assert child.stdout is not None
        for line in child.stdout:
            lines.append(line.strip())
            if line.startswith("mid-iteration"):
                break
        os.kill(child.pid, signal.SIGKILL)
        child.wait(timeout=10)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    assert lines == ["saved 0", "saved 1", "saved 2", "mid-iteration"]
    assert child.returncode == -signal.SIGKILL
    with IterationStore(path) as store:
        assert store.meta() == {"scenario": "lane-change"}
        loaded = store.iterations()
        assert [it.q for it in loaded] == [0, 1, 2]
        for it in loaded:
            assert_same_iteration(it, make_iteration(it.q))
        assert store.stored_iteration(0, 3) is None
        store.save_iteration(make_iteration(3))  # the run can go on where it stopped
        assert store.finished() == [0, 1, 2, 3]


def test_not_a_store(tmp_path: Path) -> None:
    junk = tmp_path / "memory.sqlite"
    junk.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(StoreError, match="not an iteration memory"):
        IterationStore(junk)
    with pytest.raises(StoreError, match="no iteration memory"):
        IterationStore(tmp_path / "absent.sqlite", readonly=True)


def test_a_diverged_iteration_keeps_its_infinite_phi(tmp_path: Path) -> None:
    it = make_iteration(0)
    it.phi_per_robot[1] = np.inf
    with IterationStore(tmp_path / "m.sqlite") as store:
        store.save_iteration(it)
        memory = store.stored_iteration(0, 0)
        assert (
            memory is not None and memory.fleet_phi == np.inf and memory.phi == it.phi_per_robot[0]
        )
        assert store.iterations()[0].phi == np.inf


# --------------------------------------------------------------------------- issue 9


def test_an_empty_file_is_refused_and_left_empty(tmp_path: Path) -> None:
    empty = tmp_path / "memory.sqlite"
    empty.write_bytes(b"")
    for readonly in (False, True):
        with pytest.raises(StoreError, match="0 bytes"):
            IterationStore(empty, readonly=readonly)
    assert empty.read_bytes() == b"" and sorted(tmp_path.iterdir()) == [empty]


def test_a_new_store_appears_whole_and_checks_clean(tmp_path: Path) -> None:
    path = tmp_path / "memory.sqlite"
    with IterationStore(path) as store:
        assert sorted(
            p.name for p in tmp_path.iterdir() if not p.name.endswith(("-wal", "-shm"))
        ) == ["memory.sqlite"]  # no temporary file left
        for q in range(3):
            store.save_iteration(make_iteration(q))
        assert store.check() == []
    assert (tmp_path / "memory.sqlite.committed").read_text() == "3\n"


@pytest.mark.parametrize(("hold_s", "wait_s", "stored"), [(2.0, 60.0, True), (600.0, 1.0, False)])
def test_a_foreign_write_lock_is_waited_for_then_one_line(
    tmp_path: Path, hold_s: float, wait_s: float, stored: bool
) -> None:
    path = tmp_path / "memory.sqlite"
    IterationStore(path).close()
    holder = subprocess.Popen(hold_write_lock_argv(path, hold_s), stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout is not None and holder.stdout.readline() == "locked\n"
        with IterationStore(path, busy_timeout=wait_s) as store:
            if stored:
                store.save_iteration(make_iteration(0))
                assert store.finished() == [0]
            else:
                with pytest.raises(StoreError, match="another process has held its lock") as exc:
                    store.save_iteration(make_iteration(0))
                assert "\n" not in str(exc.value)
    finally:
        holder.kill()
        holder.wait(timeout=10)
    with IterationStore(path, readonly=True) as store:
        assert store.finished() == ([0] if stored else [])


def test_check_names_a_bad_blob_and_a_missing_row(tmp_path: Path) -> None:
    path = tmp_path / "memory.sqlite"
    with IterationStore(path) as store:
        for q in range(2):
            store.save_iteration(make_iteration(q))
    conn = sqlite3.connect(path)
    conn.execute("UPDATE trajectories SET u_shape = '12,3' WHERE q = 0 AND robot = 1")
    conn.execute("DELETE FROM trajectories WHERE q = 1 AND robot = 0")
    conn.commit()
    conn.close()
    with IterationStore(path) as store:
        problems = store.check()
    assert problems == [
        "iteration 0, robot 2, u: shape (12, 3), expected (12, 2)",
        "iteration 1: trajectories of robots [1] missing (expected 3 robots)",
    ]


def test_sessions_are_recorded_with_each_iteration(tmp_path: Path) -> None:
    path = tmp_path / "memory.sqlite"
    seen: list[int] = []
    with IterationStore(path) as store:
        store.begin_session("launch", run_id="a")
        store.session_state = lambda: {"restarts": list(seen)}
        store.save_iteration(make_iteration(0))
        seen.append(7)  # after q 0 was stored: in the store with q 1, not before
        store.save_iteration(make_iteration(1))
    with IterationStore(path) as store:
        store.begin_session("resume", run_id="b")
        store.update_session(outcome="done")
        sessions = store.sessions()
    assert [(s["n"], s["mode"], s["run_id"]) for s in sessions] == [
        (0, "launch", "a"),
        (1, "resume", "b"),
    ]
    assert sessions[0]["restarts"] == [7] and sessions[1]["outcome"] == "done"


def test_scenario_change_names_the_field() -> None:
    from runstore.store import scenario_change

    text = Path(load_scenario("lane-change").source).read_text()
    assert scenario_change(text, text + "\n# a comment\n") is None
    edited = text.replace("u_max = 2.0", "u_max = 1.5")
    assert edited != text and scenario_change(text, edited) == "u_max"
    assert scenario_change(text, "not toml [").startswith("the whole file")


def test_a_run_lock_has_one_holder_and_dies_with_it(tmp_path: Path) -> None:
    from runstore.rundir import RunDirError, RunLock

    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; sys.path.insert(0, sys.argv[2]);"
            "from pathlib import Path; from runstore.rundir import RunLock;"
            "RunLock(Path(sys.argv[1]), 'launch').acquire(); print('held', flush=True);"
            "time.sleep(600)",
            str(tmp_path / "run"),
            str(Path(__file__).resolve().parents[1]),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline() == "held\n"
        with pytest.raises(RunDirError, match=f"in use by pid {holder.pid} \\(a launch since"):
            RunLock(tmp_path / "run", "resume").acquire()
    finally:
        holder.kill()
        holder.wait(timeout=10)
    with RunLock(tmp_path / "run", "resume") as lock:  # the kernel dropped the dead one's lock
        assert lock.held


def test_atomic_json_is_strict_and_whole_even_on_a_full_disk(tmp_path: Path) -> None:
    from runstore.rundir import RunDirError, strict_json, write_json

    assert json.loads(strict_json({"p": float("nan"), "q": [float("inf"), 1.5]})) == {
        "p": None,
        "q": [None, 1.5],
    }
    disk = tmp_path / "disk"
    disk.mkdir()
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(disk)], capture_output=True
    )
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {mounted.stderr.decode().strip()}")
    try:
        target = write_json(disk / "summary.json", {"old": True})
        with pytest.raises(RunDirError, match="disk is full"):
            write_json(target, {"big": "x" * 200_000})
        assert json.loads(target.read_text()) == {"old": True}  # the old file, whole
        assert sorted(p.name for p in disk.iterdir()) == ["summary.json"]  # no temporary
    finally:
        subprocess.run(["umount", str(disk)], capture_output=True)
