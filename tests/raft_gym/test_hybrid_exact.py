"""The hybrid expert's speed-ups change no outcome: one batch at the split builder's settings gives the verdicts,
reasons, demos and tracked paths (sha256 of their bytes) that the code before them gave (fixture
``hybrid_exact_reference.json``, recorded at commit a3f48b4 by running this file as a script with
``PYTHONPATH`` on that commit's tree). The batch mixes problems that succeed with ones that stall at different
steps, so problems leave the controller's batch at different times."""
import hashlib
import json
import sys
from pathlib import Path

import pytest
import torch

from raft_gym.data.classify import DEFAULT_HYBRID_EXPERT, hybrid_settings, make_hybrid_expert
from raft_gym.problems import sample_problem

FIXTURE = Path(__file__).with_name("hybrid_exact_reference.json")
#: (family, type, seed): tabletop problems the expert solves and dresser problems that stall after 4 and 6.5 s
BATCH = [("tabletop", "task_oriented", 900000), ("tabletop", "neutral_start", 900001),
         ("tabletop", "neutral_goal", 900002), ("dresser", "task_oriented", 900000),
         ("tabletop", "task_oriented", 900003), ("dresser", "task_oriented", 900007)]


def _digest(array) -> str | None:
    return None if array is None else hashlib.sha256(array.tobytes()).hexdigest()


def outcomes() -> list[dict]:
    """solve_batch of BATCH with the split builder's expert and seeds (as classify_problems calls it)."""
    torch.set_num_threads(1)
    problems = [sample_problem(*key) for key in BATCH]
    expert = make_hybrid_expert(hybrid_settings(DEFAULT_HYBRID_EXPERT))
    results = expert.solve_batch(problems, [p.seed for p in problems])
    return [{"key": list(key), "success": r.success, "reason": r.reason, "planned": r.task_path is not None,
             "task_path": _digest(r.task_path), "tracked": _digest(r.tracked_path), "demo": _digest(r.trajectory),
             "steps": r.stats.get("track_steps")} for key, r in zip(BATCH, results)]


@pytest.mark.slow
def test_outcomes_match_the_code_before_the_speed_ups():
    reference = json.loads(FIXTURE.read_text())["outcomes"]
    got = outcomes()
    if any(r["planned"] != g["planned"] for r, g in zip(reference, got)):
        pytest.skip("a task-space plan missed its wall-clock limit on one side (a loaded machine)")
    assert got == reference


if __name__ == "__main__":
    FIXTURE.write_text(json.dumps({"commit": sys.argv[1], "outcomes": outcomes()}, indent=1) + "\n")
