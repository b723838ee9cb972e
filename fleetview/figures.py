"""The paper's figures (section IV, Figs. 3–14) drawn from a run's iteration memory.

Every function takes a `RunData` and a PNG path and draws one figure on matplotlib's Agg
canvas (`FigureCanvasAgg` on a bare `Figure`: no pyplot, no display, no global state).
Conventions kept across figures:

- each robot has one colour everywhere (`robot_colours`);
- within a robot's panel, iterations go from light (early) to full colour (last);
- controllers, which are not robots, are drawn in neutral tones: ILDMPC solid black,
  RMPC dashed black, DMPC dotted grey.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib import colors as mcolors
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
from PIL import Image

from fleetview.plane import robot_colours, world_positions
from ildmpc.bound import Bound
from ildmpc.memory import INITIAL, LEARNING, FloatArray, Iteration, RobotTrajectory
from ildmpc.scenario import Scenario

log = logging.getLogger(__name__)

DPI = 110
CONTROLLER_STYLE = {
    "ildmpc": {"color": "black", "linestyle": "-"},
    "rmpc": {"color": "black", "linestyle": "--"},
    "dmpc": {"color": "0.55", "linestyle": ":"},
}
CONTROLLER_NAME = {"ildmpc": "ILDMPC", "rmpc": "RMPC", "dmpc": "DMPC"}
OPTIMUM_STYLE = {"color": "#2e7d32", "linestyle": "-."}  # Φ*, which no controller is
EDGE_COLOUR = "#3b4cc0"  # pairs of robots are not robots: one neutral blue for all
TARGET_COLOUR = "#d4a017"


# --------------------------------------------------------------------------- the data


@dataclass(frozen=True)
class RunData:
    """A finished run as the figures need it."""

    scenario: Scenario
    iterations: list[Iteration]  # the run's own, in q order
    baseline: Iteration | None = None  # RMPC's run beside it (a compare run), if any
    bound: Bound | None = None  # the centralised optimum Φ* of the run's scenario

    @property
    def time(self) -> FloatArray:
        return np.arange(self.scenario.samples + 1) * self.scenario.dt

    @property
    def final(self) -> Iteration:
        return self.iterations[-1]

    @property
    def initial(self) -> list[Iteration]:
        return [it for it in self.iterations if it.kind == INITIAL]

    @property
    def learning(self) -> list[Iteration]:
        return [it for it in self.iterations if it.kind == LEARNING]

    @property
    def best_initial(self) -> Iteration | None:
        return min(self.initial, key=lambda it: it.phi) if self.initial else None

    def comparison(self) -> Iteration | None:
        """What the final iteration is drawn against in Figs. 4/10: RMPC's run when there
        is one, else the best initial (DMPC) run when the final one learned; else None."""
        if self.baseline is not None:
            return self.baseline
        if self.final.kind == LEARNING:
            return self.best_initial
        return None

    def edges(self) -> list[tuple[int, int, float]]:
        """Each connected pair once (i < j) with its desired difference ρ_ij^r."""
        adj, ref = self.scenario.adjacency, self.scenario.rho_ref
        pairs = []
        for i in range(self.scenario.n):
            for j in range(i + 1, self.scenario.n):
                if adj[i, j]:
                    pairs.append((i, j, float(ref[i, j])))
                elif adj[j, i]:
                    pairs.append((i, j, -float(ref[j, i])))
        return pairs

    def rho_unit(self) -> str:
        kinds = {r.path.kind for r in self.scenario.robots}
        return "rad" if kinds == {"circle"} else "m" if "circle" not in kinds else "path units"


def label(it: Iteration) -> str:
    return f"{CONTROLLER_NAME.get(it.controller, it.controller)} q={it.q}"


# --------------------------------------------------------------------------- helpers


def shades(colour: str, count: int, lightest: float = 0.75) -> list[tuple[float, ...]]:
    """`count` tints of a colour from light (mixed with white) to the colour itself."""
    rgb = np.array(mcolors.to_rgb(colour))
    if count == 1:
        return [tuple(rgb)]
    mix = np.linspace(lightest, 0.0, count)
    return [tuple(rgb * (1 - m) + m) for m in mix]


def new_figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def save(fig: Figure, path: Path) -> Path:
    fig.savefig(path, dpi=DPI, facecolor="white")
    return path


def grid(fig: Figure, count: int, *, max_cols: int = 3, sharex: bool = True) -> list[Axes]:
    """`count` panels in rows of at most `max_cols`; the unused ones are hidden."""
    cols = min(count, max_cols)
    rows = math.ceil(count / cols)
    axes = fig.subplots(rows, cols, sharex=sharex, squeeze=False).ravel().tolist()
    for ax in axes[count:]:
        ax.set_visible(False)
    return axes


def label_bottom_row(axes: list[Axes], count: int, text: str) -> None:
    """x tick labels and `text` on the lowest visible panel of every column."""
    cols = axes[0].get_gridspec().ncols if axes else 1
    for idx in range(count):
        if idx + cols >= count:
            axes[idx].tick_params(labelbottom=True)
            axes[idx].set_xlabel(text)


def panel_size(count: int, max_cols: int) -> tuple[float, float]:
    cols = min(count, max_cols)
    rows = math.ceil(count / cols)
    return 3.9 * cols + 0.4, 2.6 * rows + 1.0


def error_norm(r: RobotTrajectory) -> FloatArray:
    return np.linalg.norm(r.x, axis=1)


INITIAL_STYLES = ((":", "0.35"), ("-.", "0.55"), ((0, (6, 2, 1, 2, 1, 2)), "0.45"), ("--", "0.65"))


def initial_style(k: int) -> dict[str, object]:
    """The k-th initial (DMPC) run: a grey line of its own dash pattern."""
    ls, colour = INITIAL_STYLES[k % len(INITIAL_STYLES)]
    return {"linestyle": ls, "color": colour, "lw": 1.2}


def iteration_legend(data: RunData, colour: str | None = None) -> list[Line2D]:
    """Legend entries for `draw_iterations`: neutral greys unless one colour is used."""
    light, full = (shades(colour, 2)[0], colour) if colour else ("0.7", "0.1")
    handles = []
    for k, it in enumerate(data.initial if data.learning else []):
        weight = it.params.get("input_weight")
        extra = f", input weight {weight:g}" if isinstance(weight, int | float) else ""
        handles.append(Line2D([], [], **initial_style(k), label=f"initial: {label(it)}{extra}"))
    if len(data.learning) > 1:
        handles.append(
            Line2D(
                [],
                [],
                color=light,
                lw=1.2,
                label=f"learning q={data.learning[0].q}…{data.learning[-2].q} (lighter = earlier)",
            )
        )
    which = "last" if len(data.iterations) > 1 else "the run"
    handles.append(Line2D([], [], color=full, lw=2.2, label=f"{which}: {label(data.final)}"))
    return handles


def draw_iterations(
    ax: Axes,
    data: RunData,
    colour: str,
    values: Callable[[Iteration], FloatArray],
) -> None:
    """One line per iteration: initial runs in grey dashes (when the run learned), learning
    iterations in tints of `colour`, the last one thick."""
    t = data.time
    learned = bool(data.learning)
    if learned:
        for k, it in enumerate(data.initial):
            ax.plot(t[: len(values(it))], values(it), **initial_style(k))
    runs = data.learning if learned else data.iterations
    for it, tint in zip(runs, shades(colour, len(runs)), strict=True):
        last = it is runs[-1]
        ax.plot(
            t[: len(values(it))],
            values(it),
            color=tint,
            lw=2.2 if last else 1.0,
            zorder=3 if last else 2,
        )


# --------------------------------------------------------------------------- Figs. 3/9


def state_error(data: RunData, path: Path) -> Path:
    """‖X_i(k)‖ of each robot over time, one line per iteration."""
    n = data.scenario.n
    colours = robot_colours(n)
    # The legend takes the panel after the last robot's, unless that would open a new row.
    key_panel = n % 3 != 0
    fig = new_figure(*panel_size(n + key_panel, 3))
    axes = grid(fig, n + key_panel)
    for i, ax in enumerate(axes[:n]):
        draw_iterations(ax, data, colours[i], lambda it, i=i: error_norm(it.robots[i]))
        ax.set_title(f"robot {i + 1}", color=colours[i], fontweight="bold")
        ax.set_ylabel(r"$\|X_i(k)\|$ (m, rad)")
        ax.grid(alpha=0.3)
        ax.set_ylim(bottom=0)
    label_bottom_row(axes, n, "time t (s)")
    handles = iteration_legend(data)
    if key_panel:
        axes[n].axis("off")
        axes[n].legend(
            handles=handles,
            loc="center",
            frameon=False,
            fontsize=9,
            title="iterations",
            title_fontsize=10,
        )
    else:
        fig.legend(handles=handles, loc="outside lower center", ncols=2, frameon=False)
    fig.suptitle(
        r"State error $\|X_i(k)\| = \|(x_i, y_i, \theta_i)\|$ of each robot"
        + (" over the iterations" if len(data.iterations) > 1 else "")
        + f" — {data.scenario.name}"
    )
    return save(fig, path)


# --------------------------------------------------------------------------- Figs. 4/10


COMPONENTS = ((r"$x_i$", "m"), (r"$y_i$", "m"), (r"$\theta_i$", "rad"))


def versus(data: RunData, path: Path) -> Path | None:
    """The final iteration against RMPC (or the best initial run): each error component per
    robot for up to six robots, the error norm beyond that."""
    other = data.comparison()
    if other is None:
        return None
    n = data.scenario.n
    colours = robot_colours(n)
    t = data.time
    mine, theirs = data.final, other
    other_style = CONTROLLER_STYLE.get(other.controller, CONTROLLER_STYLE["rmpc"])
    if n <= 6:
        fig = new_figure(11.5, 2.1 * n + 1.2)
        axes = fig.subplots(n, 3, sharex=True, squeeze=False)
        for i in range(n):
            for c, (name, unit) in enumerate(COMPONENTS):
                ax = axes[i, c]
                ax.axhline(0.0, color="0.8", lw=0.8)
                ax.plot(t, theirs.robots[i].x[:, c], lw=1.4, **other_style)
                ax.plot(t, mine.robots[i].x[:, c], color=colours[i], lw=2.0)
                ax.set_ylabel(f"{name} ({unit})")
                ax.grid(alpha=0.3)
                title = f"robot {i + 1}: " + ("error x", "error y", "heading error θ")[c]
                ax.set_title(title, color=colours[i], fontweight="bold", fontsize=10, loc="left")
        for ax in axes[-1]:
            ax.set_xlabel("time t (s)")
    else:
        fig = new_figure(*panel_size(n, 4))
        flat = grid(fig, n, max_cols=4)
        for i, ax in enumerate(flat):
            ax.plot(t, error_norm(theirs.robots[i]), lw=1.4, **other_style)
            ax.plot(t, error_norm(mine.robots[i]), color=colours[i], lw=2.0)
            ax.set_title(f"robot {i + 1}", color=colours[i], fontweight="bold")
            ax.set_ylabel(r"$\|X_i(k)\|$ (m, rad)")
            ax.grid(alpha=0.3)
        label_bottom_row(flat, n, "time t (s)")
    handles = [
        Line2D([], [], color="0.1", lw=2.0, label=f"{label(mine)} (robot's colour)"),
        Line2D([], [], lw=1.4, **other_style, label=label(theirs)),
    ]
    fig.legend(handles=handles, loc="outside lower center", ncols=2, frameon=False)
    against = "RMPC" if other is data.baseline else "the best initial DMPC run"
    fig.suptitle(f"ILDMPC's last iteration against {against} — {data.scenario.name}")
    return save(fig, path)


# --------------------------------------------------------------------------- Figs. 5/11


def path_parameters(data: RunData, path: Path) -> Path:
    """ρ_i − ρ_j for every connected pair over the iterations, against ρ_ij^r."""
    edges = data.edges()
    unit = data.rho_unit()
    cols = 3 if len(edges) <= 9 else 4
    fig = new_figure(*panel_size(len(edges), cols))
    axes = grid(fig, len(edges), max_cols=cols)
    for ax, (i, j, target) in zip(axes, edges, strict=False):
        draw_iterations(
            ax, data, EDGE_COLOUR, lambda it, i=i, j=j: it.robots[i].rho - it.robots[j].rho
        )
        ax.axhline(target, color=TARGET_COLOUR, lw=1.6, ls="--", zorder=4)
        pair = f"{i + 1}{j + 1}" if j < 9 else f"{i + 1},{j + 1}"
        difference = rf"$\rho_{{{i + 1}}} - \rho_{{{j + 1}}}$"
        ax.set_title(rf"{difference}   (target $\rho_{{{pair}}}^r$ = {target:g})")
        ax.set_ylabel(rf"$\rho_i - \rho_j$ ({unit})")
        ax.grid(alpha=0.3)
    label_bottom_row(axes, len(edges), "time t (s)")
    handles = [
        *iteration_legend(data, EDGE_COLOUR),
        Line2D([], [], color=TARGET_COLOUR, lw=1.6, ls="--", label=r"target $\rho_{ij}^r$"),
    ]
    fig.legend(
        handles=handles, loc="outside lower center", ncols=min(4, len(handles)), frameon=False
    )
    fig.suptitle(f"Path-parameter differences against their targets — {data.scenario.name}")
    return save(fig, path)


# --------------------------------------------------------------------------- Figs. 6/12


def phi(data: RunData, path: Path) -> Path:
    """Φ^q over every run (left), the learning iterations alone (middle: their change is
    small beside the initial runs'), and each robot's share Φ_i^q (right); the centralised
    optimum Φ* as a line on the first."""
    n = data.scenario.n
    colours = robot_colours(n)
    learn = data.learning
    fig = new_figure(15.5 if learn else 11.0, 4.6)
    if learn:
        total, zoom, parts = fig.subplots(1, 3, width_ratios=[1, 0.8, 1])
    else:
        (total, parts), zoom = fig.subplots(1, 2), None
    qs = [it.q for it in data.iterations]
    handles = []
    for k, it in enumerate(data.initial):
        style = {"marker": "s", "ms": 8, "mfc": "white", "mec": initial_style(k)["color"]}
        total.plot(it.q, it.phi, ls="none", **style)
        weight = it.params.get("input_weight")
        extra = f" (input weight {weight:g})" if isinstance(weight, int | float) else ""
        handles.append(Line2D([], [], ls="none", **style, label=f"initial: {label(it)}{extra}"))
    if learn:
        lq, lphi = [it.q for it in learn], [it.phi for it in learn]
        total.plot(lq, lphi, "-o", color="black", ms=5)
        handles.append(Line2D([], [], marker="o", color="black", label="ILDMPC learning"))
        zoom.plot(lq, lphi, "-o", color="black", ms=5)
        best = data.best_initial
        if best is not None:
            zoom.axhline(best.phi, color="0.45", ls=":", lw=1.2)
            zoom.annotate(
                f"best initial run: {best.phi:.4g}",
                (lq[0], best.phi),
                xytext=(0, 4),
                textcoords="offset points",
                fontsize=8,
                color="0.35",
            )
        first, last = lphi[0], lphi[-1]
        change = f"{100 * (last / first - 1):+.2f} %" if first else ""
        zoom.annotate(
            f"{last:.5g}  ({change} since q={lq[0]})",
            (lq[-1], last),
            xytext=(-4, -14),
            textcoords="offset points",
            ha="right",
            fontsize=9,
        )
        zoom.set_xticks(lq)
        zoom.set_xlabel("iteration q")
        zoom.set_ylabel(r"$\Phi^q$ (dimensionless)")
        zoom.set_title("learning iterations, zoomed")
        zoom.grid(alpha=0.3)
        zoom.margins(x=0.08, y=0.25)
    if data.baseline is not None:
        total.axhline(data.baseline.phi, **CONTROLLER_STYLE["rmpc"], lw=1.2)
        handles.append(
            Line2D([], [], **CONTROLLER_STYLE["rmpc"], label=f"RMPC: {data.baseline.phi:.4g}")
        )
    if data.bound is not None:  # not on the zoom, whose point is the learning steps' size
        total.axhline(data.bound.phi, **OPTIMUM_STYLE, lw=1.2)
        handles.append(
            Line2D([], [], **OPTIMUM_STYLE, label=f"centralised optimum Φ*: {data.bound.phi:.4g}")
        )
    if not learn and not data.initial:
        total.plot(qs, [it.phi for it in data.iterations], "o", color="black")
    total.legend(handles=handles, fontsize=8, loc="best")
    total.set_xlabel("iteration q")
    total.set_ylabel(r"$\Phi^q$ (dimensionless)")
    total.set_title(r"total transient performance $\Phi^q = \Sigma_i\,\Sigma_k\,\Psi_i$")
    total.set_xticks(qs)
    total.margins(x=0.08)
    total.grid(alpha=0.3)
    per = np.array([it.phi_per_robot for it in data.iterations])
    for i in range(n):
        parts.plot(qs, per[:, i], "-o", ms=3.5, color=colours[i], label=f"robot {i + 1}")
    if data.initial and learn:
        lo, hi = min(it.q for it in data.initial), max(it.q for it in data.initial)
        for ax in (total, parts):
            ax.axvspan(lo - 0.5, hi + 0.5, color="0.94", zorder=0)
        parts.set_title(r"each robot's share $\Phi_i^q$ (shaded: initial runs)")
    else:
        parts.set_title(r"each robot's share $\Phi_i^q$")
    parts.set_xlabel("iteration q")
    parts.set_ylabel(r"$\Phi_i^q$ (dimensionless)")
    parts.set_xticks(qs)
    parts.margins(x=0.08)
    parts.grid(alpha=0.3)
    parts.legend(fontsize=8, ncols=2 if n > 6 else 1, loc="best")
    for ax, values in ((total, per.sum(axis=1)), (parts, per)):
        positive = values[np.isfinite(values) & (values > 0)]
        if positive.size and positive.max() / positive.min() > 50:
            ax.set_yscale("log")
    fig.suptitle(f"Iteration performance — {data.scenario.name}")
    return save(fig, path)


# --------------------------------------------------------------------------- Figs. 7/13


def solve_times(its: Sequence[Iteration]) -> list[FloatArray]:
    """Per robot, every solve time of these iterations (ms)."""
    n = len(its[0].robots) if its else 0
    return [np.concatenate([it.robots[i].solve_ms for it in its]) for i in range(n)]


def solve_time(data: RunData, path: Path) -> Path:
    """Solve time per sample of the last iteration against the others (left), and the
    distribution per controller and robot over every solve of the run (right)."""
    n = data.scenario.n
    colours = robot_colours(n)
    fig = new_figure(12.5, 4.6)
    series, boxes = fig.subplots(1, 2, width_ratios=[1.25, 1])
    t = data.time[:-1]
    lines = [data.final]
    if data.baseline is not None:
        lines.append(data.baseline)
    if data.learning and data.best_initial is not None:
        lines.append(data.best_initial)
    for it in lines:
        ms = np.array([r.solve_ms for r in it.robots])
        style = CONTROLLER_STYLE.get(it.controller, CONTROLLER_STYLE["ildmpc"])
        series.plot(
            t, np.median(ms, axis=0), lw=1.5, **style, label=f"{label(it)}: median over robots"
        )
        low, high = np.percentile(ms, [25, 75], axis=0)
        series.fill_between(t, low, high, color=style["color"], alpha=0.15, lw=0)
    series.set_yscale("log")
    series.set_xlabel("time t (s)")
    series.set_ylabel("solve time (ms, log scale)")
    series.set_title("one iteration, per sample (band: middle half of the robots)")
    series.grid(alpha=0.3, which="both")
    series.legend(fontsize=9)

    groups: list[tuple[str, list[FloatArray]]] = []
    if data.learning:
        groups.append(("ILDMPC\n(learning)", solve_times(data.learning)))
        groups.append(("DMPC\n(initial)", solve_times(data.initial)))
    else:
        name = CONTROLLER_NAME.get(data.final.controller, data.final.controller)
        groups.append((name, solve_times(data.iterations)))
    if data.baseline is not None:
        groups.append(("RMPC", solve_times([data.baseline])))
    width = 0.8 / n
    positions, values, tints = [], [], []
    for g, (_, per_robot) in enumerate(groups):
        for i, v in enumerate(per_robot):
            positions.append(g + (i - (n - 1) / 2) * width)
            values.append(v[np.isfinite(v) & (v > 0)])
            tints.append(colours[i])
    art = boxes.boxplot(
        values,
        positions=positions,
        widths=width * 0.85,
        patch_artist=True,
        showfliers=False,
        manage_ticks=False,
    )
    for patch, tint in zip(art["boxes"], tints, strict=True):
        patch.set_facecolor(tint)
        patch.set_edgecolor("0.2")
    for median in art["medians"]:
        median.set_color("black")
    boxes.set_xticks(range(len(groups)), [g[0] for g in groups])
    boxes.set_yscale("log")
    boxes.set_ylabel("solve time (ms, log scale)")
    boxes.set_title("every solve, per controller and robot")
    boxes.grid(alpha=0.3, axis="y", which="both")
    boxes.legend(
        handles=[
            Patch(facecolor=colours[i], edgecolor="0.2", label=f"robot {i + 1}") for i in range(n)
        ],
        fontsize=8,
        ncols=2 if n > 6 else 1,
        loc="best",
    )
    fig.suptitle(f"Controller solve time — {data.scenario.name}")
    return save(fig, path)


# --------------------------------------------------------------------------- Figs. 8/14


SNAPSHOT_MARKERS = ("o", "s", "^", "v", "D")


def paths(data: RunData, path: Path) -> Path:
    """Every robot's path in the plane in the last iteration, its desired path, and the
    formation: where every robot is at the same few instants (one marker per instant)."""
    scenario = data.scenario
    n = scenario.n
    colours = robot_colours(n)
    it = data.final
    world = [world_positions(scenario, i, it.robots[i]) for i in range(n)]
    xs = np.concatenate([w[0] for w in world])
    ys = np.concatenate([w[1] for w in world])
    span_x, span_y = np.ptp(xs), np.ptp(ys)
    equal = span_y > 0 and 1 / 4 <= span_x / span_y <= 4
    fig = new_figure(10.5 if equal else 12.0, 8.5 if equal else 5.0)
    ax = fig.subplots()
    samples = scenario.samples
    snaps = sorted({0, samples // 4, samples // 2, (3 * samples) // 4, samples})
    for i in range(n):
        r = it.robots[i]
        grid_rho = np.linspace(float(np.min(r.rho)), float(np.max(r.rho)), 400)
        gx, gy = scenario.robots[i].path.point(grid_rho)
        ax.plot(gx, gy, color=colours[i], lw=1.0, ls="--", alpha=0.8, zorder=2)
        wx, wy = world[i]
        ax.plot(wx, wy, color=colours[i], lw=1.8, zorder=3)
        for m, k in enumerate(snaps):
            ax.plot(
                wx[k],
                wy[k],
                SNAPSHOT_MARKERS[m % len(SNAPSHOT_MARKERS)],
                ms=7,
                color=colours[i],
                mec="black",
                mew=0.8,
                zorder=4,
            )
    robots = [
        *[Line2D([], [], color=colours[i], lw=2.0, label=f"robot {i + 1}") for i in range(n)],
        Line2D([], [], color="0.3", ls="--", lw=1.0, label=r"desired path $\Gamma_i(\rho_i)$"),
    ]
    keys = [
        Line2D(
            [],
            [],
            marker=SNAPSHOT_MARKERS[m % len(SNAPSHOT_MARKERS)],
            ls="none",
            color="white",
            mec="black",
            ms=7,
            label=f"t = {k * scenario.dt:g} s",
        )
        for m, k in enumerate(snaps)
    ]
    first = ax.legend(
        handles=robots,
        fontsize=8,
        loc="upper left",
        ncols=2 if n > 6 else 1,
        title="actual paths (solid)",
        title_fontsize=8,
    )
    ax.add_artist(first)
    ax.legend(handles=keys, fontsize=8, loc="lower right", title="every robot at", title_fontsize=8)
    if equal:
        ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)" if equal else "y (m) — stretched: axes not to scale")
    ax.grid(alpha=0.3)
    ax.set_title(f"Paths in the plane, {label(it)} — {scenario.name}")
    return save(fig, path)


# --------------------------------------------------------------------------- animation

ANIMATION_FRAMES = 40  # at most: a few seconds to draw, a GIF of a few hundred kB
ANIMATION_DPI = 80


def animation(data: RunData, path: Path) -> Path:
    """A GIF of the formation moving along its path: the first iteration beside the last,
    each robot with its desired path (dashed), its track so far, where it is now, and a
    line to each robot it is connected to. Drawn once on Agg, then only moved per frame."""
    scenario = data.scenario
    n = scenario.n
    colours = robot_colours(n)
    shown = [data.iterations[0], data.final] if len(data.iterations) > 1 else [data.final]
    world = [[world_positions(scenario, i, it.robots[i]) for i in range(n)] for it in shown]
    xs = np.concatenate([w[0] for ws in world for w in ws])
    ys = np.concatenate([w[1] for ws in world for w in ws])
    pad = 0.05 * max(np.ptp(xs), np.ptp(ys), 1e-9)
    fig = new_figure(5.2 * len(shown), 4.4)
    axes = fig.subplots(1, len(shown), squeeze=False)[0]
    pairs = [(i, j) for i, j, _ in data.edges()]
    moving = []
    for ax, it, ws in zip(axes, shown, world, strict=True):
        for i in range(n):
            grid_rho = np.linspace(
                float(np.min(it.robots[i].rho)), float(np.max(it.robots[i].rho)), 200
            )
            gx, gy = scenario.robots[i].path.point(grid_rho)
            ax.plot(gx, gy, color=colours[i], lw=0.8, ls="--", alpha=0.6)
        edges = [ax.plot([], [], color=EDGE_COLOUR, lw=1.0, alpha=0.7)[0] for _ in pairs]
        tracks = [ax.plot([], [], color=colours[i], lw=1.6)[0] for i in range(n)]
        dots = [
            ax.plot([], [], "o", ms=6, color=colours[i], mec="black", mew=0.6)[0] for i in range(n)
        ]
        clock = ax.text(0.02, 0.96, "", transform=ax.transAxes, va="top", fontsize=9)
        ax.set_xlim(xs.min() - pad, xs.max() + pad)
        ax.set_ylim(ys.min() - pad, ys.max() + pad)
        ax.set_title(f"{label(it)} (Φ = {it.phi:.4g})", fontsize=10)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.grid(alpha=0.3)
        moving.append((ws, edges, tracks, dots, clock))
    fig.suptitle(f"The formation along its path — {scenario.name}", fontsize=11)
    # Draw the still parts once (layout included), then per frame only the moving ones.
    fig.set_dpi(ANIMATION_DPI)
    canvas = fig.canvas
    canvas.draw()
    fig.set_layout_engine("none")
    background = canvas.copy_from_bbox(fig.bbox)
    samples = scenario.samples
    step = max(1, math.ceil((samples + 1) / ANIMATION_FRAMES))
    frames = []
    for k in [*range(0, samples + 1, step), *([samples] if samples % step else [])]:
        canvas.restore_region(background)
        for ax, (ws, edges, tracks, dots, clock) in zip(axes, moving, strict=True):
            for (i, j), edge in zip(pairs, edges, strict=True):
                edge.set_data([ws[i][0][k], ws[j][0][k]], [ws[i][1][k], ws[j][1][k]])
            for i in range(n):
                tracks[i].set_data(ws[i][0][: k + 1], ws[i][1][: k + 1])
                dots[i].set_data([ws[i][0][k]], [ws[i][1][k]])
            clock.set_text(f"t = {k * scenario.dt:.1f} s")
            for artist in (*edges, *tracks, *dots, clock):
                ax.draw_artist(artist)
        frames.append(Image.fromarray(np.asarray(canvas.buffer_rgba())).convert("RGB"))
    frames = [f.quantize(colors=64, method=Image.Quantize.FASTOCTREE) for f in frames]
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=120, loop=0)
    return path
