"""benchmarks/agent_path.py's harness: the fleet's real Agent objects, driven in lockstep in
one process through the authenticated wire (no network), reproduce `simulate`'s Φ to the
bit — the benchmark refuses to report otherwise. No timing is asserted."""

from __future__ import annotations

import math
import sys
from pathlib import Path

# benchmarks/ is not part of the installed package: it runs from the repository root.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.agent_path import _lockstep, _wire_costs


def test_the_agents_in_lockstep_give_simulates_phi_and_finite_costs() -> None:
    result = _lockstep(1)  # raises SystemExit if Φ differs from simulate's
    assert math.isfinite(result["phi"])
    assert 0 < result["decide_us"] < result["agent_sample_us"]
    assert all(math.isfinite(v) and v > 0 for v in _wire_costs().values())
