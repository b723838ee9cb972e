"""deploy/netns_fleet.py: a fleet across Linux network namespaces joined by veth pairs —
orchestrator, router and plant in one, agents spread over three others — with the same Φ
as the same run on one host. Skipped, saying why, where namespaces cannot be made."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from netutil import REPO, group_members, running

SCRIPT = REPO / "deploy" / "netns_fleet.py"
NO_NAMESPACES = 77
TIMEOUT = 300  # seconds: bounds a broken run; never asserted


def namespaces() -> list[str]:
    done = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, check=False)
    return [line.split()[0] for line in done.stdout.splitlines() if line.strip()]


def run_script(*args: str) -> subprocess.CompletedProcess[str]:
    with running([sys.executable, str(SCRIPT), *args]) as proc:  # killed with its group
        stdout, stderr = proc.communicate(timeout=TIMEOUT)
        left = group_members(proc.pid)  # before the group kill: what the script left
    assert left == [], f"the script left processes {left}"
    return subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr)


def test_a_fleet_across_four_namespaces_has_the_one_host_runs_phi(tmp_path: Path) -> None:
    tag = f"t{os.getpid()}"
    left: list[str] = []
    try:
        done = run_script(
            "--robots", "5", "--samples", "30", "--iterations", "2",
            "--tag", tag, "--out", str(tmp_path / "out"),
        )  # fmt: skip
        if done.returncode == NO_NAMESPACES:
            pytest.skip(done.stderr.strip())
        assert done.returncode == 0, done.stdout + done.stderr
    finally:
        left = [name for name in namespaces() if name.startswith(f"{tag}-")]
        for name in left:  # the script deletes them; a killed script would not
            subprocess.run(["ip", "netns", "delete", name], check=False)
    assert left == [], f"the script left namespaces {left}"
    assert "the same Φ: 4 and 4 iterations" in done.stdout
    hosts = json.loads((tmp_path / "out" / "hosts.json").read_text())
    assert hosts["hub"]["namespace"] == f"{tag}-hub" and "orchestrator" in hosts["hub"]["pids"]
    assert [h["robots"] for h in hosts["hosts"]] == [[1, 4], [2, 5], [3]]
    assert len({h["namespace"] for h in hosts["hosts"]}) == 3
    run = json.loads((tmp_path / "out" / "netns" / "summary.json").read_text())
    one = json.loads((tmp_path / "out" / "one-host" / "summary.json").read_text())
    assert [it["phi"] for it in run["iterations"]] == pytest.approx(
        [it["phi"] for it in one["iterations"]], rel=1e-9
    )
    assert run["restarts"] == [] and all(it["messages_lost"] == 0 for it in run["iterations"])


@pytest.mark.parametrize(
    ("args", "field"),
    [
        (["--hosts", "0"], "--hosts"),
        (["--tag", "no-dashes"], "--tag"),
        (["--samples", "1"], "samples"),
        ([], "--out"),
    ],
)
def test_bad_options_get_one_line_and_status_2_before_any_namespace(
    tmp_path: Path, args: list[str], field: str
) -> None:
    out = [] if not args else ["--out", str(tmp_path / "out")]
    done = run_script(*args, *out)
    assert done.returncode == 2, done.stderr
    assert len(done.stderr.strip().splitlines()) == 1 and field in done.stderr, done.stderr
    assert not (tmp_path / "out").exists()
