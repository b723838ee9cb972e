"""A Foxglove layout for the run's channels (fleetview/channels.py): the plane (desired
paths, formation, poses), Φ per iteration, and per robot its command, solve time and radio
counters. `deploy/foxglove-layout.json` is `python -m fleetview.layout --layout FILE` for
five robots.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import foxglove.layouts as fl

from fleetview.channels import WORLD, robot_name
from fleetview.plane import robot_colours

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
    """`python -m fleetview.layout --layout FILE [--robots N]`: write the layout file."""
    parser = argparse.ArgumentParser(prog="python -m fleetview.layout", description=main.__doc__)
    parser.add_argument("--layout", type=Path, required=True, metavar="FILE")
    parser.add_argument("--robots", type=int, default=5, metavar="N")
    args = parser.parse_args(argv)
    args.layout.write_text(layout_json(args.robots), encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
