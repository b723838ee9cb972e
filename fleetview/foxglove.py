"""The fleet as Foxglove shows it: its channels, the live bridge, and the layout.

One set of channels (`FleetChannels`) serves three ways of looking at a run: live over
Foxglove's WebSocket (`watch --foxglove`, `launch --foxglove`), recorded as the run goes
(`launch --record`: `run.mcap`), and exported from the store afterwards
(`export RUN_DIR --mcap FILE`, fleetview/export.py). Every message is logged on one
timeline, the run's own: sample k of iteration q at (q·(T+1) + k)·Δt from 0, so that the
iterations follow each other and a live view, a recording and an export line up.

| topic | schema | one message per |
|---|---|---|
| `/run` | JSON `{status, scenario, robots, samples, dt}` | start (`running`) and end (`ended`) |
| `/iteration` | JSON `{q, kind, controller, params}` | iteration (at sample 0) |
| `/phi` | JSON `{q, kind, controller, phi, phi_per_robot}` | iteration (at sample T) |
| `/robot<i>/state` | JSON `{q, k, x, y, theta, rho}`: the error state | state |
| `/robot<i>/pose` | `foxglove.PoseInFrame` in frame `world` | state |
| `/tf` | `foxglove.FrameTransforms`: `world` → `robot<i>` | state (any robot's) |
| `/robot<i>/command` | JSON `{q, k, u1, u2, solve_ms, residual}` (+ live fields) | command |
| `/robot<i>/radio` | JSON `{q, k, <counter>: …}`, the iteration's so far | see below |
| `/scene/paths` | `foxglove.SceneUpdate`: `path/robot<i>`, Γ_i | iteration |
| `/scene/formation` | `foxglove.SceneUpdate`: `formation`, connected pairs | complete sample |

A live command also carries the agent's `status, stale, rejected, predicted`; a live
radio message follows every state (the counts so far in the iteration), a stored one
comes once per iteration (the store keeps only its totals).

`FoxgloveBridge` is the live side: it folds the wire messages that
`fleetview.watch.subscribe` hands it (on a thread of its own: the sink only enqueues)
into those channels, for a WebSocket server bound to 127.0.0.1 unless told otherwise
and/or an MCAP file. It never touches Zenoh: it publishes nothing, queries nothing, so
the fleet's Φ cannot depend on it. Φ comes from the orchestrator when the bridge runs
inside `launch` (`iteration_finished`, the stored value), and is computed from the
states (as the dashboard does) when it runs in `watch`.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import logging
import math
import queue
import threading
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import foxglove
import foxglove.layouts as fl
import numpy as np
from foxglove.channels import FrameTransformsChannel, PoseInFrameChannel, SceneUpdateChannel
from foxglove.messages import (
    Color,
    FrameTransform,
    FrameTransforms,
    LinePrimitive,
    LinePrimitiveLineType,
    Point3,
    Pose,
    PoseInFrame,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    Timestamp,
    Vector3,
)
from rich.console import Console

from fleetlink.options import BadInput
from fleetview.plane import desired_path, robot_colours, world_pose
from ildmpc.controllers.base import failed
from ildmpc.memory import Iteration, RobotTrajectory
from ildmpc.metrics import iteration_performance
from ildmpc.radio import COUNTERS as RADIO_COUNTERS
from ildmpc.scenario import Scenario
from ildmpc.wire import (
    CMD,
    CONTROL,
    START,
    STATE,
    Keys,
    Limits,
    Rejected,
    decode_cmd,
    decode_control,
    decode_state,
)

log = logging.getLogger(__name__)

WORLD = "world"
DEFAULT_HOST = "127.0.0.1"
# What a robot's radio channel counts: the store's per-robot counters, in its order.
COUNTERS = (
    "failed_solves",
    "stale_plans",
    "held_commands",
    "messages_rejected",
    "states_predicted",
    *RADIO_COUNTERS,
)
_BACKLOG = 1 << 16  # messages the server queues per client before it drops the oldest
_QUEUE = 1 << 16  # wire messages waiting for the bridge's thread before it drops new ones
_FOLD_BUGS = (ArithmeticError, AttributeError, LookupError, TypeError, ValueError)


# --------------------------------------------------------------------------- schemas


def _object(properties: dict[str, Any], required: Iterable[str] | None = None) -> dict[str, Any]:
    return {
        "type": "object",
        "properties": properties,
        "required": list(properties if required is None else required),
    }


_INT, _NUM, _STR = {"type": "integer"}, {"type": "number"}, {"type": "string"}
RUN_SCHEMA = _object(
    {
        "status": {"enum": ["running", "ended"]},
        "scenario": _STR,
        "robots": _INT,
        "samples": _INT,
        "dt": _NUM,
    }
)
ITERATION_SCHEMA = _object(
    {"q": _INT, "kind": _STR, "controller": _STR, "params": {"type": "object"}}
)
PHI_SCHEMA = _object(
    {
        "q": _INT,
        "kind": _STR,
        "controller": _STR,
        "phi": _NUM,
        "phi_per_robot": {"type": "array", "items": _NUM},
    }
)
STATE_SCHEMA = _object({"q": _INT, "k": _INT, "x": _NUM, "y": _NUM, "theta": _NUM, "rho": _NUM})
COMMAND_SCHEMA = _object(
    {
        "q": _INT,
        "k": _INT,
        "u1": _NUM,
        "u2": _NUM,
        "solve_ms": _NUM,
        "residual": _NUM,
        "status": _STR,
        "stale": _INT,
        "rejected": _INT,
        "predicted": {"type": "boolean"},
    },
    required=("q", "k", "u1", "u2", "solve_ms", "residual"),
)
RADIO_SCHEMA = _object({"q": _INT, "k": _INT, **{name: _INT for name in COUNTERS}})


# --------------------------------------------------------------------------- channels


def _rgba(hex_colour: str, alpha: float = 1.0) -> Color:
    value = int(hex_colour.lstrip("#"), 16)
    return Color(
        r=((value >> 16) & 255) / 255, g=((value >> 8) & 255) / 255, b=(value & 255) / 255, a=alpha
    )


def _stamp(ns: int) -> Timestamp:
    return Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def _yaw(angle: float) -> Quaternion:
    return Quaternion(x=0.0, y=0.0, z=math.sin(angle / 2), w=math.cos(angle / 2))


def robot_name(i: int) -> str:
    """Robot i (0-based) as the topics and frames name it: robot1, robot2, …"""
    return f"robot{i + 1}"


def formation_pairs(scenario: Scenario) -> list[tuple[int, int]]:
    """Each connected pair of robots once (i < j)."""
    adj = scenario.adjacency
    n = scenario.n
    return [(i, j) for i in range(n) for j in range(i + 1, n) if adj[i, j] or adj[j, i]]


class FleetChannels:
    """The run's channels in a foxglove `Context` (whose sinks — a WebSocket server, an
    MCAP writer — get every message), and one method per kind of message."""

    def __init__(self, scenario: Scenario, context: foxglove.Context) -> None:
        self.scenario = scenario
        self.samples = scenario.samples
        self.dt_ns = round(scenario.dt * 1e9)
        self.colours = robot_colours(scenario.n)
        self.pairs = formation_pairs(scenario)
        n = range(scenario.n)

        def json_channel(topic: str, name: str, schema: dict[str, Any]) -> foxglove.Channel:
            named = foxglove.Schema(
                name=f"ildmpc.{name}", encoding="jsonschema", data=json.dumps(schema).encode()
            )
            return foxglove.Channel(topic, schema=named, message_encoding="json", context=context)

        self.last_ns = 0  # the latest log time so far
        self.run_ch = json_channel("/run", "Run", RUN_SCHEMA)
        self.iteration_ch = json_channel("/iteration", "Iteration", ITERATION_SCHEMA)
        self.phi_ch = json_channel("/phi", "Phi", PHI_SCHEMA)
        self.state_ch = [json_channel(f"/{robot_name(i)}/state", "State", STATE_SCHEMA) for i in n]
        self.pose_ch = [PoseInFrameChannel(f"/{robot_name(i)}/pose", context=context) for i in n]
        self.tf_ch = FrameTransformsChannel("/tf", context=context)
        self.command_ch = [
            json_channel(f"/{robot_name(i)}/command", "Command", COMMAND_SCHEMA) for i in n
        ]
        self.radio_ch = [json_channel(f"/{robot_name(i)}/radio", "Radio", RADIO_SCHEMA) for i in n]
        self.paths_ch = SceneUpdateChannel("/scene/paths", context=context)
        self.formation_ch = SceneUpdateChannel("/scene/formation", context=context)

    @property
    def all(self) -> list[Any]:
        return [
            self.run_ch,
            self.iteration_ch,
            self.phi_ch,
            *self.state_ch,
            *self.pose_ch,
            self.tf_ch,
            *self.command_ch,
            *self.radio_ch,
            self.paths_ch,
            self.formation_ch,
        ]

    def topics(self) -> list[str]:
        return [channel.topic() for channel in self.all]

    def ids(self) -> set[int]:
        return {channel.id() for channel in self.all}

    def close(self) -> None:
        for channel in self.all:
            channel.close()

    def time_ns(self, q: int, k: int) -> int:
        """Sample k of iteration q on the run's timeline (ns from 0)."""
        t = (q * (self.samples + 1) + k) * self.dt_ns
        self.last_ns = max(self.last_ns, t)
        return t

    def run(self, status: str) -> None:
        """The run's status: `running` when logging starts, `ended` after its last message
        (a live client that sees `ended` has had everything before it)."""
        s = self.scenario
        message = {
            "status": status,
            "scenario": s.name,
            "robots": s.n,
            "samples": s.samples,
            "dt": s.dt,
        }
        self.run_ch.log(message, log_time=self.last_ns)

    # ------------------------------------------------------------------ messages

    def iteration(self, q: int, kind: str, controller: str, params: dict[str, Any]) -> None:
        t = self.time_ns(q, 0)
        self.iteration_ch.log(
            {"q": q, "kind": kind, "controller": controller, "params": dict(params)}, log_time=t
        )
        entities = []
        for i in range(self.scenario.n):
            px, py = desired_path(self.scenario, i)
            entities.append(
                SceneEntity(
                    timestamp=_stamp(t),
                    frame_id=WORLD,
                    id=f"path/{robot_name(i)}",
                    lines=[
                        LinePrimitive(
                            type=LinePrimitiveLineType.LineStrip,
                            thickness=0.02,
                            points=[
                                Point3(x=float(a), y=float(b), z=0.0)
                                for a, b in zip(px, py, strict=True)
                            ],
                            color=_rgba(self.colours[i], 0.6),
                        )
                    ],
                )
            )
        self.paths_ch.log(SceneUpdate(entities=entities), log_time=t)

    def state(self, i: int, q: int, k: int, x: Sequence[float], rho: float) -> tuple[float, float]:
        """Robot i's state at (q, k): its error state as given, its pose in the world and
        its frame; returns its world position (for the formation's lines)."""
        t = self.time_ns(q, k)
        x0, x1, x2, r = float(x[0]), float(x[1]), float(x[2]), float(rho)
        self.state_ch[i].log({"q": q, "k": k, "x": x0, "y": x1, "theta": x2, "rho": r}, log_time=t)
        wx, wy, yaw = (float(v) for v in world_pose(self.scenario, i, np.array([x0, x1, x2]), r))
        self.pose_ch[i].log(
            PoseInFrame(
                timestamp=_stamp(t),
                frame_id=WORLD,
                pose=Pose(position=Vector3(x=wx, y=wy, z=0.0), orientation=_yaw(yaw)),
            ),
            log_time=t,
        )
        self.tf_ch.log(
            FrameTransforms(
                transforms=[
                    FrameTransform(
                        timestamp=_stamp(t),
                        parent_frame_id=WORLD,
                        child_frame_id=robot_name(i),
                        translation=Vector3(x=wx, y=wy, z=0.0),
                        rotation=_yaw(yaw),
                    )
                ]
            ),
            log_time=t,
        )
        return wx, wy

    def formation(self, q: int, k: int, positions: Sequence[tuple[float, float]]) -> None:
        """The formation at (q, k): a line between every connected pair."""
        t = self.time_ns(q, k)
        points = [
            Point3(x=positions[a][0], y=positions[a][1], z=0.0) for pair in self.pairs for a in pair
        ]
        entity = SceneEntity(
            timestamp=_stamp(t),
            frame_id=WORLD,
            id="formation",
            lines=[
                LinePrimitive(
                    type=LinePrimitiveLineType.LineList,
                    thickness=0.03,
                    points=points,
                    color=_rgba("#3b4cc0"),  # the figures' EDGE_COLOUR
                )
            ],
        )
        self.formation_ch.log(SceneUpdate(entities=[entity]), log_time=t)

    def command(
        self,
        i: int,
        q: int,
        k: int,
        u: Sequence[float],
        solve_ms: float,
        residual: float,
        **live: Any,
    ) -> None:
        message = {
            "q": q,
            "k": k,
            "u1": float(u[0]),
            "u2": float(u[1]),
            "solve_ms": float(solve_ms),
            "residual": float(residual),
            **live,
        }
        self.command_ch[i].log(message, log_time=self.time_ns(q, k))

    def radio(self, i: int, q: int, k: int, counters: dict[str, int]) -> None:
        message = {"q": q, "k": k, **{name: int(counters.get(name, 0)) for name in COUNTERS}}
        self.radio_ch[i].log(message, log_time=self.time_ns(q, k))

    def phi(self, q: int, kind: str, controller: str, phi_per_robot: Sequence[float]) -> None:
        shares = [float(v) for v in phi_per_robot]
        message = {
            "q": q,
            "kind": kind,
            "controller": controller,
            "phi": float(np.sum(np.array(shares))),  # summed as Iteration.phi sums it
            "phi_per_robot": shares,
        }
        self.phi_ch.log(message, log_time=self.time_ns(q, self.samples))

    # ------------------------------------------------------------------ a stored iteration

    def stored_iteration(self, it: Iteration) -> None:
        """Every message of a finished iteration, from the store's arrays (bit-exact)."""
        q, robots = it.q, it.robots
        self.iteration(q, it.kind, it.controller, it.params)
        for k in range(self.samples + 1):
            positions = [self.state(i, q, k, r.x[k], r.rho[k]) for i, r in enumerate(robots)]
            self.formation(q, k, positions)
            if k < self.samples:
                for i, r in enumerate(robots):
                    self.command(i, q, k, r.u[k], r.solve_ms[k], r.terminal_residual[k])
        for i, r in enumerate(robots):
            self.radio(i, q, self.samples, stored_counters(r))
        self.phi(q, it.kind, it.controller, it.phi_per_robot)


def stored_counters(r: RobotTrajectory) -> dict[str, int]:
    return {name: int(getattr(r, name)) for name in COUNTERS}


# --------------------------------------------------------------------------- options


def foxglove_address(text: str) -> tuple[str, int]:
    """`[HOST:]PORT` → (host, port); the host defaults to 127.0.0.1, port 0 picks a free one."""
    host, _, port = text.rpartition(":")
    host = host.strip("[]") or DEFAULT_HOST
    try:
        number = int(port)
        ipaddress.ip_address(host)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"must be [HOST:]PORT with an IP address and a port, got {text!r}"
        ) from None
    if not 0 <= number <= 65535:
        raise argparse.ArgumentTypeError(f"port must be 0–65535, got {text!r}")
    return host, number


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be seconds, got {text!r}") from None
    if not (math.isfinite(value) and 0 <= value <= 3600):
        raise argparse.ArgumentTypeError(f"must be seconds in [0, 3600], got {text!r}")
    return value


def add_foxglove_options(p: argparse.ArgumentParser, *, launch: bool = False) -> None:
    g = p.add_argument_group("Foxglove (read-only: the bridge only listens; fleetview/foxglove.py)")
    g.add_argument(
        "--foxglove",
        type=foxglove_address,
        metavar="[HOST:]PORT",
        help="serve the fleet to Foxglove on ws://HOST:PORT (HOST 127.0.0.1 unless given; "
        "port 0 picks a free one)",
    )
    g.add_argument(
        "--foxglove-linger",
        type=_seconds,
        default=0.0,
        metavar="S",
        help="after the run, keep the server up until its clients leave, at most S seconds "
        "(default 0)",
    )
    if launch:
        g.add_argument(
            "--foxglove-wait",
            type=_seconds,
            default=0.0,
            metavar="S",
            help="before the fleet starts, wait up to S seconds for a Foxglove client to "
            "subscribe to every channel (default 0)",
        )
        g.add_argument(
            "--record",
            action="store_true",
            help="record the run as it goes into OUT/run.mcap (the channels above)",
        )


def record_path(out: Path) -> Path:
    """OUT/run.mcap, or run-<n>.mcap when a resumed run already recorded one."""
    path, number = out / "run.mcap", 1
    while path.exists():
        number += 1
        path = out / f"run-{number}.mcap"
    return path


# --------------------------------------------------------------------------- the bridge


class _Clients:
    """The WebSocket server's listener: which client subscribed to which channel."""

    def __init__(self) -> None:
        self.subscribed: dict[int, set[int]] = {}
        self.changed = threading.Condition()

    def on_subscribe(self, client: Any, channel: Any) -> None:
        with self.changed:
            self.subscribed.setdefault(client.id, set()).add(channel.id)
            self.changed.notify_all()

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        with self.changed:
            channels = self.subscribed.get(client.id, set())
            channels.discard(channel.id)
            if not channels:
                self.subscribed.pop(client.id, None)
            self.changed.notify_all()


class _Buffer:
    """What the bridge keeps of one iteration: its kind and the states for Φ and the
    formation's lines."""

    def __init__(self, q: int, n: int, samples: int) -> None:
        self.q = q
        self.kind, self.controller = "", ""
        self.announced = False
        self.x = np.zeros((n, samples + 1, 3))
        self.rho = np.zeros((n, samples + 1))
        self.got = np.zeros((n, samples + 1), dtype=bool)
        self.positions: dict[int, dict[int, tuple[float, float]]] = {}
        self.counters = [dict.fromkeys(COUNTERS, 0) for _ in range(n)]
        self.phi_sent = False


class FoxgloveBridge:
    """Live: folds a fleet's wire messages into `FleetChannels` for a WebSocket server
    (`address`) and/or an MCAP file (`record`). `put` is `subscribe`'s sink (it only
    enqueues); `iteration_finished` gives it the orchestrator's Φ (`authoritative`: then
    it never computes Φ itself). `close()` drains what is queued, finishes the file and
    stops the server (after `linger`: see `add_foxglove_options`)."""

    def __init__(
        self,
        scenario: Scenario,
        *,
        run_id: str,
        address: tuple[str, int] | None = None,
        record: Path | None = None,
        authoritative: bool = False,
        linger: float = 0.0,
    ) -> None:
        self.scenario = scenario
        self.n, self.samples = scenario.n, scenario.samples
        self.keys = Keys(run_id)
        self.limits = Limits.of(scenario)
        self.authoritative = authoritative
        self.linger = linger
        self.dropped = 0  # wire messages the bridge's queue had no room for
        self.unreadable = 0
        self._queue: queue.Queue[tuple[Any, ...] | None] = queue.Queue(_QUEUE)
        self._buffers: dict[int, _Buffer] = {}
        self._clients = _Clients()
        self.context = foxglove.Context()
        self.channels = FleetChannels(scenario, self.context)  # before the server: advertised
        self.writer = None
        self.server = None
        self.record = record
        try:
            if record is not None:
                try:
                    self.writer = foxglove.open_mcap(record, context=self.context)
                except (OSError, RuntimeError, ValueError) as exc:
                    raise BadInput(f"--record: {record}: {exc}") from None
            if address is not None:
                try:
                    self.server = foxglove.start_server(
                        name=f"ildmpc {run_id}",
                        host=address[0],
                        port=address[1],
                        context=self.context,
                        server_listener=self._clients,
                        message_backlog_size=_BACKLOG,
                    )
                except (OSError, RuntimeError, ValueError) as exc:
                    where = f"{address[0]}:{address[1]}"
                    raise BadInput(f"--foxglove: cannot listen on {where}: {exc}") from None
        except BaseException:
            self._finish()
            raise
        self.url = None
        if self.server is not None and address is not None:
            host = f"[{address[0]}]" if ":" in address[0] else address[0]
            self.url = f"ws://{host}:{self.server.port}"
        self.channels.run("running")
        self._thread = threading.Thread(target=self._fold, name="foxglove bridge", daemon=True)
        self._thread.start()

    def tell(self) -> None:
        """Say where the bridge serves and records (once it is fed: a client that connects
        after this line misses nothing that follows)."""
        console = Console(soft_wrap=True, highlight=False)
        if self.url is not None:
            console.print(f"foxglove: {self.url} (read-only)")
        if self.record is not None:
            console.print(f"recording: {self.record}")

    # ------------------------------------------------------------------ in

    def put(self, tag: str, key: str, payload: Any) -> None:
        """`subscribe`'s sink: only enqueues (a full queue drops the message, counted)."""
        try:
            self._queue.put_nowait((tag, key, payload))
        except queue.Full:
            self.dropped += 1

    def iteration_finished(self, it: Iteration) -> None:
        """The orchestrator's finished iteration: its Φ is the one on `/phi`."""
        self._queue.put(("finished", it.q, it.kind, it.controller, tuple(it.phi_per_robot)))

    def wait_for_client(self, timeout: float) -> bool:
        """Wait up to `timeout` s for one client to subscribe to every channel."""
        if self.server is None or timeout <= 0:
            return False
        wanted = self.channels.ids()
        with self._clients.changed:
            return self._clients.changed.wait_for(
                lambda: any(wanted <= s for s in self._clients.subscribed.values()), timeout
            )

    def close(self) -> None:
        self._queue.put(None)
        self._thread.join(timeout=60.0)
        self.channels.run("ended")
        if self.server is not None and self.linger > 0:
            with self._clients.changed:
                self._clients.changed.wait_for(lambda: not self._clients.subscribed, self.linger)
        self._finish()

    def _finish(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None
        if self.server is not None:
            self.server.stop()
            self.server = None

    # ------------------------------------------------------------------ folding

    def _fold(self) -> None:
        while (event := self._queue.get()) is not None:
            try:
                self._handle(event)
            except Rejected:
                self.unreadable += 1
            except _FOLD_BUGS:
                log.exception("foxglove bridge: cannot fold %s", event[0])

    def _handle(self, event: tuple[Any, ...]) -> None:
        tag = event[0]
        if tag == "finished":
            _, q, kind, controller, shares = event
            buf = self._buffer(q)
            self.channels.phi(q, kind, controller, shares)
            if buf is not None:
                buf.phi_sent = True
            return
        key, payload = event[1], event[2]
        if tag == STATE:
            self._state(decode_state(payload, self.keys.robot_of(key, self.n), self.limits))
        elif tag == CMD:
            self._command(decode_cmd(payload, self.keys.robot_of(key, self.n), self.limits))
        elif tag == CONTROL:
            msg = decode_control(payload)
            if msg.command == START and (buf := self._buffer(msg.q)) is not None:
                buf.kind, buf.controller = msg.kind, msg.controller
                self._announce(buf, dict(msg.params or {}))

    def _buffer(self, q: int) -> _Buffer | None:
        """Iteration q's buffer (made when new); None for one two or more iterations old."""
        buf = self._buffers.get(q)
        if buf is None:
            newest = max(self._buffers, default=q)
            if q < newest - 1:
                return None
            buf = self._buffers[q] = _Buffer(q, self.n, self.samples)
            for old in [p for p in self._buffers if p < q - 1]:
                del self._buffers[old]
        return buf

    def _announce(self, buf: _Buffer, params: dict[str, Any]) -> None:
        if not buf.announced:
            buf.announced = True
            self.channels.iteration(buf.q, buf.kind, buf.controller, params)

    def _state(self, msg: Any) -> None:
        buf = self._buffer(msg.q)
        if buf is None:
            return
        i, k = msg.robot, msg.k
        if k > 0:
            # The start message comes by another way than the states and may follow the
            # first ones (k = 0), never a later one (caused by it). Without it by now it
            # was missed: watch attached during the iteration.
            self._announce(buf, {})
        position = self.channels.state(i, msg.q, k, msg.x, msg.rho)
        counters = buf.counters[i]
        counters["held_commands"] += int(msg.held)
        counters["messages_rejected"] += int(msg.rejected)
        for name, count in msg.radio.items():
            if name in counters:
                counters[name] += int(count)
        self.channels.radio(i, msg.q, k, counters)
        at_k = buf.positions.setdefault(k, {})
        at_k[i] = position
        if len(at_k) == self.n:
            self.channels.formation(msg.q, k, [at_k[j] for j in range(self.n)])
            del buf.positions[k]
        buf.x[i, k], buf.rho[i, k], buf.got[i, k] = msg.x, msg.rho, True
        if not self.authoritative and not buf.phi_sent and buf.got.all():
            buf.phi_sent = True
            shares = iteration_performance(self.scenario, buf.x, buf.rho)
            self.channels.phi(buf.q, buf.kind, buf.controller, shares)

    def _command(self, msg: Any) -> None:
        buf = self._buffer(msg.q)
        if buf is None:
            return
        self.channels.command(
            msg.robot,
            msg.q,
            msg.k,
            msg.u,
            msg.solve_ms,
            msg.residual,
            status=msg.status,
            stale=msg.stale,
            rejected=msg.rejected,
            predicted=msg.predicted,
        )
        counters = buf.counters[msg.robot]
        counters["stale_plans"] += int(msg.stale)
        counters["messages_rejected"] += int(msg.rejected)
        counters["states_predicted"] += int(msg.predicted)
        counters["failed_solves"] += int(failed(msg.status))


def bridge_from_args(
    args: argparse.Namespace,
    scenario: Scenario,
    *,
    run_id: str,
    out: Path | None = None,
    authoritative: bool = False,
) -> FoxgloveBridge | None:
    """The bridge `--foxglove` / `--record` ask for (None for neither)."""
    record = record_path(out) if out is not None and getattr(args, "record", False) else None
    if args.foxglove is None and record is None:
        return None
    bridge = FoxgloveBridge(
        scenario,
        run_id=run_id,
        address=args.foxglove,
        record=record,
        authoritative=authoritative,
        linger=args.foxglove_linger,
    )
    return bridge


# --------------------------------------------------------------------------- the layout


def layout(robots: int) -> fl.Layout:
    """A Foxglove layout for a fleet of `robots`: the plane (paths, formation, poses), Φ
    per iteration, and per robot its command, solve time and radio counters."""
    names = [robot_name(i) for i in range(robots)]
    colours = robot_colours(robots)
    topics: dict[str, Any] = {
        "/scene/paths": fl.BaseRendererSceneUpdateTopicSettings(visible=True),
        "/scene/formation": fl.BaseRendererSceneUpdateTopicSettings(visible=True),
    }
    for name, colour in zip(names, colours, strict=True):
        topics[f"/{name}/pose"] = fl.BaseRendererPoseTopicSettings(
            visible=True, type="arrow", color=colour
        )
    plane = fl.ThreeDeePanel(
        title="formation in the plane",
        config=fl.ThreeDeeConfig(
            fixed_frame=WORLD, follow_tf=WORLD, follow_mode="follow-none", topics=topics
        ),
    )

    def plot(title: str, field: str) -> fl.PlotPanel:
        series = [
            fl.PlotSeries(value=f"/{name}/{field}", label=name, color=colour)
            for name, colour in zip(names, colours, strict=True)
        ]
        return fl.PlotPanel(title=title, config=fl.PlotConfig(paths=series))

    phi = fl.PlotPanel(
        title="Φ per iteration",
        config=fl.PlotConfig(
            paths=[fl.PlotSeries(value="/phi.phi", label="Φ")],
            x_axis_val="custom",
            x_axis_path=fl.PlotXAxisPath(value="/phi.q"),
        ),
    )
    right = fl.SplitContainer(
        direction="column",
        items=[
            fl.SplitItem(content=phi),
            fl.SplitItem(content=plot("command u1 (m/s)", "command.u1")),
            fl.SplitItem(content=plot("command u2 (rad/s)", "command.u2")),
            fl.SplitItem(content=plot("solve time (ms)", "command.solve_ms")),
        ],
    )
    radio = fl.TabContainer(
        tabs=[
            fl.TabItem(
                title=f"{name} radio",
                content=fl.RawMessagesPanel(
                    config=fl.RawMessagesConfig(topic_path=f"/{name}/radio")
                ),
            )
            for name in names
        ]
    )
    left = fl.SplitContainer(
        direction="column",
        items=[fl.SplitItem(content=plane, proportion=3), fl.SplitItem(content=radio)],
    )
    return fl.Layout(
        content=fl.SplitContainer(
            direction="row",
            items=[
                fl.SplitItem(content=left, proportion=3),
                fl.SplitItem(content=right, proportion=2),
            ],
        )
    )


def layout_json(robots: int) -> str:
    """The layout as the file in deploy/ holds it (indented, for review)."""
    return json.dumps(json.loads(layout(robots).to_json()), indent=2, ensure_ascii=False) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m fleetview.foxglove --layout FILE [--robots N]`: write the layout file."""
    parser = argparse.ArgumentParser(prog="python -m fleetview.foxglove", description=main.__doc__)
    parser.add_argument("--layout", type=Path, required=True, metavar="FILE")
    parser.add_argument("--robots", type=int, default=5, metavar="N")
    args = parser.parse_args(argv)
    args.layout.write_text(layout_json(args.robots), encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
