"""The iteration memory on disk: one SQLite file per run (`DIR/memory.sqlite`).

Every finished iteration is written in one transaction — its row and every robot's
trajectory together — so that a crash between iterations, or in the middle of writing one,
leaves the file holding exactly the iterations that had finished. The journal is WAL (a
reader, such as `report` or an agent's memory query, never blocks the writer) with
`synchronous=FULL` (a committed iteration survives a power cut, not only a crash).

Arrays are stored as raw little-endian float64 bytes beside their shape, so what comes
back is bit for bit what went in (−0.0, subnormals, inf and NaN included).

Tables (schema version 1, in `PRAGMA user_version`):

- `meta(key, value)`: JSON values describing the run (scenario, controller, robots, …).
- `iterations(q, kind, controller, robots, samples, phi, params, saved_at)`: one row per
  finished iteration; `phi` = Σ_i Φ_i for SQL readers (the exact values are per robot).
- `trajectories(q, robot, x, rho, u, solve_ms, terminal_residual, cost_to_go, phi,
  failed_solves, stale_plans, held_commands, messages_rejected, states_predicted,
  plans_lost, plans_late, states_lost, states_late, commands_lost, commands_late)`: one row
  per robot and iteration; every array column has a `<name>_shape` companion (e.g. "201,3").
"""

from __future__ import annotations

import json
import logging
import math
import sqlite3
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from ildmpc.formation import scale_formation
from ildmpc.memory import FloatArray, Iteration, RobotTrajectory, StoredIteration
from ildmpc.radio import COUNTERS as RADIO_COUNTERS
from ildmpc.scenario import Scenario, ScenarioError, load_scenario, resolve_scenario_path

log = logging.getLogger(__name__)

SCHEMA_VERSION = 1
FILENAME = "memory.sqlite"

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (
    key   TEXT PRIMARY KEY,
    value TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS iterations (
    q          INTEGER PRIMARY KEY,
    kind       TEXT    NOT NULL,
    controller TEXT    NOT NULL,
    robots     INTEGER NOT NULL,
    samples    INTEGER NOT NULL,
    phi        REAL,
    params     TEXT    NOT NULL,
    saved_at   REAL    NOT NULL
);
CREATE TABLE IF NOT EXISTS trajectories (
    q                       INTEGER NOT NULL REFERENCES iterations(q) ON DELETE CASCADE,
    robot                   INTEGER NOT NULL,
    x                       BLOB NOT NULL, x_shape                 TEXT NOT NULL,
    rho                     BLOB NOT NULL, rho_shape               TEXT NOT NULL,
    u                       BLOB NOT NULL, u_shape                 TEXT NOT NULL,
    solve_ms                BLOB NOT NULL, solve_ms_shape          TEXT NOT NULL,
    terminal_residual       BLOB NOT NULL, terminal_residual_shape TEXT NOT NULL,
    cost_to_go              BLOB NOT NULL, cost_to_go_shape        TEXT NOT NULL,
    phi                     BLOB NOT NULL,
    failed_solves           INTEGER NOT NULL,
    stale_plans             INTEGER NOT NULL,
    held_commands           INTEGER NOT NULL,
    messages_rejected       INTEGER NOT NULL,
    states_predicted        INTEGER NOT NULL DEFAULT 0,
    plans_lost              INTEGER NOT NULL DEFAULT 0,
    plans_late              INTEGER NOT NULL DEFAULT 0,
    states_lost             INTEGER NOT NULL DEFAULT 0,
    states_late             INTEGER NOT NULL DEFAULT 0,
    commands_lost           INTEGER NOT NULL DEFAULT 0,
    commands_late           INTEGER NOT NULL DEFAULT 0,
    PRIMARY KEY (q, robot)
);
"""

_ARRAYS = ("x", "rho", "u", "solve_ms", "terminal_residual", "cost_to_go")
_COUNTERS = (
    "failed_solves",
    "stale_plans",
    "held_commands",
    "messages_rejected",
    "states_predicted",
    *RADIO_COUNTERS,  # what the emulated radio did
)


class StoreError(ValueError):
    """The store cannot do what was asked: names the file and the problem."""


# --------------------------------------------------------------------------- arrays


def pack(array: FloatArray) -> tuple[bytes, str]:
    """An array as raw little-endian float64 bytes and its shape ("201,3"; "" for a scalar)."""
    a = np.asarray(array, dtype="<f8")
    return a.tobytes(order="C"), ",".join(str(d) for d in a.shape)


def unpack(data: bytes, shape: str) -> FloatArray:
    """The inverse of `pack`: a fresh, writable native float64 array."""
    dims = tuple(int(d) for d in shape.split(",")) if shape else ()
    return np.frombuffer(data, dtype="<f8").reshape(dims).astype(np.float64, copy=True)


def _json_default(value: Any) -> Any:
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"meta values must be JSON-able, got {type(value).__name__}")


# --------------------------------------------------------------------------- the store


class IterationStore:
    """A run's iteration memory in SQLite. Thread-safe; usable as a context manager.

    `IterationStore(path)` creates the file (and its directory) if needed;
    `IterationStore(path, readonly=True)` opens an existing one for reading only and fails
    with StoreError if there is none.
    """

    def __init__(self, path: Path, *, readonly: bool = False) -> None:
        self.path = Path(path)
        self.readonly = readonly
        self._lock = threading.RLock()
        try:
            if readonly:
                if not self.path.is_file():
                    raise StoreError(f"{self.path}: no iteration memory here")
                uri = f"{self.path.resolve().as_uri()}?mode=ro"
                self._conn = sqlite3.connect(
                    uri, uri=True, isolation_level=None, check_same_thread=False
                )
            else:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self._conn = sqlite3.connect(
                    self.path, isolation_level=None, check_same_thread=False
                )
        except sqlite3.Error as exc:
            raise StoreError(f"{self.path}: cannot open ({exc})") from None
        try:
            self._prepare()
        except sqlite3.DatabaseError as exc:
            self._conn.close()
            raise StoreError(f"{self.path}: not an iteration memory ({exc})") from None

    def _prepare(self) -> None:
        conn = self._conn
        conn.execute("PRAGMA foreign_keys = ON")
        version = conn.execute("PRAGMA user_version").fetchone()[0]
        if self.readonly:
            if version != SCHEMA_VERSION:
                raise StoreError(
                    f"{self.path}: schema version {version}, expected {SCHEMA_VERSION}"
                )
            return
        if version not in (0, SCHEMA_VERSION):
            raise StoreError(f"{self.path}: schema version {version}, expected {SCHEMA_VERSION}")
        conn.execute("PRAGMA journal_mode = WAL")
        conn.execute("PRAGMA synchronous = FULL")
        if version == 0:
            with self._transaction():
                for statement in _SCHEMA.split(";"):
                    if statement.strip():
                        conn.execute(statement)
                conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")

    # ------------------------------------------------------------------ life cycle

    def close(self) -> None:
        with self._lock:
            self._conn.close()

    def __enter__(self) -> IterationStore:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    @contextmanager
    def _transaction(self) -> Iterator[sqlite3.Connection]:
        """BEGIN IMMEDIATE … COMMIT, or ROLLBACK on any exception."""
        with self._lock:
            if self.readonly:
                raise StoreError(f"{self.path}: opened read-only")
            self._conn.execute("BEGIN IMMEDIATE")
            try:
                yield self._conn
            except BaseException:
                self._conn.execute("ROLLBACK")
                raise
            self._conn.execute("COMMIT")

    # ------------------------------------------------------------------ writing

    def save_iteration(self, it: Iteration) -> None:
        """Store a finished, evaluated iteration in one transaction.

        Raises StoreError if iteration q is already stored (a finished iteration is final)
        or if the iteration has not been evaluated (Φ per robot and cost-to-go missing).
        """
        n = len(it.robots)
        if n == 0:
            raise StoreError(f"{self.path}: iteration {it.q} has no robots")
        samples = len(it.robots[0].u)
        if np.shape(it.phi_per_robot) != (n,) or np.shape(it.cost_to_go)[:1] != (n,):
            raise StoreError(
                f"{self.path}: iteration {it.q} has not been evaluated (call .evaluate first)"
            )
        phi = float(np.sum(it.phi_per_robot))
        with self._transaction() as conn:
            try:
                conn.execute(
                    "INSERT INTO iterations (q, kind, controller, robots, samples, phi, params,"
                    " saved_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                    (
                        int(it.q),
                        it.kind,
                        it.controller,
                        n,
                        samples,
                        phi if math.isfinite(phi) else None,
                        json.dumps(dict(it.params), default=_json_default),
                        time.time(),
                    ),
                )
            except sqlite3.IntegrityError:
                raise StoreError(f"{self.path}: iteration {it.q} is already stored") from None
            for i, robot in enumerate(it.robots):
                self._insert_trajectory(conn, it, i, robot)
        log.debug("stored iteration %d (%d robots) in %s", it.q, n, self.path)

    def _insert_trajectory(
        self, conn: sqlite3.Connection, it: Iteration, i: int, robot: RobotTrajectory
    ) -> None:
        arrays = {
            "x": robot.x,
            "rho": robot.rho,
            "u": robot.u,
            "solve_ms": robot.solve_ms,
            "terminal_residual": robot.terminal_residual,
            "cost_to_go": it.cost_to_go[i],
        }
        columns = ["q", "robot"]
        values: list[Any] = [int(it.q), i]
        for name in _ARRAYS:
            data, shape = pack(arrays[name])
            columns += [name, f"{name}_shape"]
            values += [data, shape]
        columns.append("phi")
        values.append(pack(np.float64(it.phi_per_robot[i]))[0])
        for name in _COUNTERS:
            columns.append(name)
            values.append(int(getattr(robot, name)))
        marks = ", ".join("?" for _ in columns)
        conn.execute(f"INSERT INTO trajectories ({', '.join(columns)}) VALUES ({marks})", values)

    def set_meta(self, **kv: Any) -> None:
        """Set run metadata (JSON-able values; Paths and numpy scalars are converted)."""
        rows = [(key, json.dumps(value, default=_json_default)) for key, value in kv.items()]
        with self._transaction() as conn:
            conn.executemany(
                "INSERT INTO meta (key, value) VALUES (?, ?) "
                "ON CONFLICT(key) DO UPDATE SET value = excluded.value",
                rows,
            )

    # ------------------------------------------------------------------ reading

    def meta(self) -> dict[str, Any]:
        with self._lock:
            rows = self._conn.execute("SELECT key, value FROM meta ORDER BY key").fetchall()
        return {key: json.loads(value) for key, value in rows}

    def finished(self) -> list[int]:
        """The q of every stored iteration, in order."""
        with self._lock:
            return [q for (q,) in self._conn.execute("SELECT q FROM iterations ORDER BY q")]

    def __len__(self) -> int:
        with self._lock:
            return int(self._conn.execute("SELECT COUNT(*) FROM iterations").fetchone()[0])

    def iterations(self) -> list[Iteration]:
        """Every finished iteration in q order, arrays bit-exact as saved."""
        with self._lock:
            heads = self._conn.execute(
                "SELECT q, kind, controller, robots, params FROM iterations ORDER BY q"
            ).fetchall()
            rows = self._conn.execute(
                f"SELECT q, robot, {self._array_columns()}, phi, {', '.join(_COUNTERS)} "
                "FROM trajectories ORDER BY q, robot"
            ).fetchall()
        by_q: dict[int, list[tuple]] = {}
        for row in rows:
            by_q.setdefault(row[0], []).append(row)
        result = []
        for q, kind, controller, n, params in heads:
            robots_rows = by_q.get(q, [])
            if [r[1] for r in robots_rows] != list(range(n)):
                raise StoreError(f"{self.path}: iteration {q} is missing robot trajectories")
            robots, ctg, phi = [], [], []
            for row in robots_rows:
                arrays, robot_phi, counters = self._decode(row[2:])
                robots.append(
                    RobotTrajectory(
                        x=arrays["x"],
                        rho=arrays["rho"],
                        u=arrays["u"],
                        solve_ms=arrays["solve_ms"],
                        terminal_residual=arrays["terminal_residual"],
                        **counters,
                    )
                )
                ctg.append(arrays["cost_to_go"])
                phi.append(robot_phi)
            result.append(
                Iteration(
                    q=q,
                    kind=kind,
                    controller=controller,
                    robots=robots,
                    phi_per_robot=np.array(phi, dtype=np.float64),
                    cost_to_go=np.stack(ctg),
                    params=json.loads(params),
                )
            )
        return result

    def stored_iteration(self, robot: int, q: int) -> StoredIteration | None:
        """Robot `robot`'s memory of iteration q, or None if q has not finished."""
        with self._lock:
            row = self._conn.execute(
                f"SELECT {self._array_columns()}, phi, {', '.join(_COUNTERS)} "
                "FROM trajectories WHERE q = ? AND robot = ?",
                (int(q), int(robot)),
            ).fetchone()
            # Φ^q from the exact per-robot values, summed as Iteration.phi sums them (the
            # iterations.phi column is only for SQL readers: NULL when not finite).
            shares = self._conn.execute(
                "SELECT phi FROM trajectories WHERE q = ? ORDER BY robot", (int(q),)
            ).fetchall()
        if row is None:
            return None
        arrays, phi, _ = self._decode(row)
        fleet_phi = float(np.sum(np.array([unpack(b, "") for (b,) in shares])))
        return StoredIteration(
            q=int(q),
            x=arrays["x"],
            rho=arrays["rho"],
            u=arrays["u"],
            cost_to_go=arrays["cost_to_go"],
            phi=phi,
            fleet_phi=fleet_phi,
        )

    @staticmethod
    def _array_columns() -> str:
        return ", ".join(f"{name}, {name}_shape" for name in _ARRAYS)

    @staticmethod
    def _decode(row: tuple) -> tuple[dict[str, FloatArray], float, dict[str, int]]:
        arrays = {name: unpack(row[2 * k], row[2 * k + 1]) for k, name in enumerate(_ARRAYS)}
        rest = row[2 * len(_ARRAYS) :]
        phi = float(unpack(rest[0], ""))
        counters = {name: int(v) for name, v in zip(_COUNTERS, rest[1:], strict=True)}
        return arrays, phi, counters


def open_run_store(run_dir: Path, *, readonly: bool = False) -> IterationStore:
    """The store of a run directory (`run_dir/memory.sqlite`)."""
    return IterationStore(Path(run_dir) / FILENAME, readonly=readonly)


# --------------------------------------------------------------------------- run metadata


def scenario_meta(
    name_or_file: str,
    *,
    robots: int,
    nominal: bool,
    graph: str | None = None,
    graph_seed: int = 0,
) -> dict[str, Any]:
    """The meta keys from which `scenario_from_meta` rebuilds a run's scenario.

    `scenario_source` is the scenario file's absolute path, `scenario_arg` what the user
    gave (a built-in name still resolves when the run directory moves to another machine),
    `robots` the formation's size (scale_formation when it differs from the file's) and
    `nominal` whether uncertainty and disturbance were switched off.
    """
    source = resolve_scenario_path(name_or_file)
    return {
        "scenario_source": str(source.resolve()),
        "scenario_arg": name_or_file,
        "robots": int(robots),
        "nominal": bool(nominal),
        "graph": graph,
        "graph_seed": int(graph_seed),
    }


def scenario_from_meta(meta: dict[str, Any], *, where: str = "meta") -> Scenario:
    """The scenario a run used, rebuilt from its store's metadata (see `scenario_meta`)."""
    candidates = [meta.get("scenario_source"), meta.get("scenario_arg")]
    candidates = [c for c in candidates if isinstance(c, str) and c]
    if not candidates:
        raise StoreError(f"{where}: scenario_source: missing (cannot rebuild the scenario)")
    errors: list[ScenarioError] = []
    for candidate in candidates:
        try:
            scenario = load_scenario(candidate)
        except ScenarioError as exc:
            errors.append(exc)
            continue
        break
    else:
        raise StoreError(f"{where}: scenario_source: {errors[0]}")
    robots = meta.get("robots", scenario.n)
    if isinstance(robots, bool) or not isinstance(robots, int):
        raise StoreError(f"{where}: robots: must be a whole number, got {robots!r}")
    graph = meta.get("graph")
    if graph is not None and not isinstance(graph, str):
        raise StoreError(f"{where}: graph: must be a graph name, got {graph!r}")
    scenario = scale_formation(scenario, robots, graph=graph, seed=int(meta.get("graph_seed", 0)))
    if meta.get("nominal"):
        scenario = scenario.nominal()
    return scenario
