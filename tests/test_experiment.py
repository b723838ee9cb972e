"""`experiment FILE`: the file is validated before anything runs, each case is a real
`launch` (a subprocess), and the results come out as a table (CSV, JSON, Markdown,
printed) and a PNG plot."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
from netutil import REPO, group_members

from orchestrator import cli
from orchestrator.experiment import load_experiment

TIMEOUT = 300  # bounds a broken sweep; never asserted

TINY = """\
name = "tiny"
scenario = "lane-change"
controller = "ildmpc"
iterations = 1
samples = 12
case_timeout_s = 120

[radio]
impair = "plans"
seed = 3

[sweep]
loss = [0.0, 0.5]
"""


def test_a_tiny_sweep_runs_every_case_as_a_launch_and_writes_its_table_and_plot(
    tmp_path: Path,
) -> None:
    spec = tmp_path / "tiny.toml"
    spec.write_text(TINY)
    out = tmp_path / "out"
    stdout, _ = run_experiment(spec, out)  # every case's processes are gone
    assert "case 1/2 (loss=0.0)" in stdout and "case 2/2 (loss=0.5)" in stdout
    assert "against loss" in stdout

    with (out / "results.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [r["loss"] for r in rows] == ["0.0", "0.5"]
    assert [r["status"] for r in rows] == ["ok", "ok"]
    clean, lossy = rows
    assert int(clean["plans_lost"]) == 0 and int(lossy["plans_lost"]) > 0
    assert int(lossy["stale_plans"]) > 0 and int(lossy["messages_lost"]) > 0
    assert all(math.isfinite(float(r["phi_final"])) for r in rows)

    # Each case is a launch of its own, with the file's radio and its own loss on top.
    for number, row in enumerate(rows, start=1):
        case = out / "cases" / f"{number:03d}"
        summary = json.loads((case / "run" / "summary.json").read_text())
        assert summary["mode"] == "launch"
        assert summary["radio"]["loss"] == float(row["loss"]) and summary["radio"]["seed"] == 3
        assert float(row["phi_final"]) == summary["iterations"][-1]["phi"]
        assert len(summary["iterations"]) == 3  # two initial runs and one learning iteration
        assert "launch" in (case / "command.txt").read_text()

    results = json.loads((out / "results.json").read_text())
    assert [c["status"] for c in results["cases"]] == ["ok", "ok"]
    assert "| loss | cases | final Φ |" in (out / "results.md").read_text()
    assert (out / "plot.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "experiment.toml").read_text() == TINY


def run_experiment(spec: Path, out: Path) -> tuple[str, str]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "orchestrator", "experiment", str(spec), "--out", str(out)],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        stdout, stderr = proc.communicate(timeout=TIMEOUT)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, stderr
    assert group_members(proc.pid) == []  # every case's processes are gone
    return stdout, stderr


def test_a_kill_in_the_sweep_is_a_launch_with_an_agent_killed_and_restarted(
    tmp_path: Path,
) -> None:
    spec = tmp_path / "kill.toml"
    spec.write_text(TINY.replace("loss = [0.0, 0.5]", 'kill = ["2@1:5"]'))
    stdout, _ = run_experiment(spec, tmp_path / "out")
    with (tmp_path / "out" / "results.csv").open() as f:
        (row,) = list(csv.DictReader(f))
    assert row["status"] == "ok", stdout
    assert int(row["restarts"]) == 1
    command = (tmp_path / "out" / "cases" / "001" / "command.txt").read_text()
    assert "--kill 2@1:5" in command
    summary = json.loads((tmp_path / "out" / "cases" / "001" / "run" / "summary.json").read_text())
    (restart,) = summary["restarts"]
    assert restart["fault"] == {"signal": "SIGKILL", "q": 1, "k": 5}
    # Seen at sample 5, or at 6 when the agent's command for 5 was out before the signal.
    assert (restart["robot"], restart["q"]) == (2, 1) and restart["k"] in (5, 6)


@pytest.mark.parametrize(
    ("change", "field"),
    [
        (("loss = [0.0, 0.5]", "loss = [0.0, 1.5]"), "sweep"),
        (("loss = [0.0, 0.5]", "loss = []"), "sweep.loss"),
        (("loss = [0.0, 0.5]", "volume = [1, 2]"), "sweep.volume"),
        (("loss = [0.0, 0.5]", "loss = [0.1, 0.1]"), "sweep.loss"),
        (("loss = [0.0, 0.5]", 'kill = ["9@0:3"]'), "sweep.kill"),
        (("loss = [0.0, 0.5]", 'kill = ["2@0:12"]'), "sweep.kill"),  # T = 12: past the end
        (("loss = [0.0, 0.5]", 'kill = ["soon"]'), "sweep.kill"),
        (("loss = [0.0, 0.5]", "burst = [3]\nloss = [0.9]"), "sweep"),  # burst 3 allows ≤ 0.75
        (('controller = "ildmpc"', 'controller = "pid"'), "controller"),
        (("iterations = 1", "iterations = 0"), "iterations"),
        (('impair = "plans"', 'impair = "radio"'), "radio.impair"),
        (("[sweep]", "colour = 1\n[sweep]"), "radio.colour"),
        (('name = "tiny"', 'name = "tiny"\nspeed = 2'), "speed"),
    ],
)
def test_a_bad_experiment_file_is_one_line_and_status_2(
    tmp_path: Path, change: tuple[str, str], field: str, capsys: pytest.CaptureFixture[str]
) -> None:
    spec = tmp_path / "bad.toml"
    spec.write_text(TINY.replace(*change))
    out = tmp_path / "out"
    assert cli.main(["experiment", str(spec), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert f"{spec}: {field}" in err, err
    assert not out.exists()  # nothing ran


def test_a_missing_experiment_file_is_bad_input(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli.main(["experiment", str(tmp_path / "nope.toml")]) == 2
    assert "nope.toml: file:" in capsys.readouterr().err


@pytest.mark.parametrize("name", ["loss-sweep", "latency-sweep", "burst-sweep"])
def test_the_shipped_sweeps_are_valid(name: str) -> None:
    experiment = load_experiment(REPO / "experiments" / f"{name}.toml")
    assert experiment.scenario.name == "lane-change"
    assert len(experiment.cases()) <= 32  # minutes, not hours


def test_the_shipped_sweeps_cover_what_the_issue_asks() -> None:
    loss = load_experiment(REPO / "experiments" / "loss-sweep.toml")
    assert loss.factors["loss"] == [0.0, 0.05, 0.1, 0.2, 0.4]
    latency = load_experiment(REPO / "experiments" / "latency-sweep.toml")
    samples = [v / (latency.scenario.dt * 1000) for v in latency.factors["latency_ms"]]
    assert samples == [0, 1, 2, 3]
