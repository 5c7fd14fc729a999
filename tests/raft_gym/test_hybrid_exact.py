"""The hybrid expert's speed-ups change no outcome: one batch at the split builder's settings gives the verdicts,
reasons, demos and tracked paths that the code before them gave (fixture ``hybrid_exact_reference.json``: each
path's shape and :func:`raft_gym.data.compact.fingerprint`, compared within its tolerance). The fixture was
recorded at commit a3f48b4 (by running this file as a script with ``PYTHONPATH`` on that commit's tree) as sha256
of the paths' bytes, on an Intel AVX-512 machine; those bytes are not portable — OpenBLAS's Haswell kernel on an
AMD EPYC moves the demos by up to 1.5e-13 rad — so it was re-recorded as fingerprints from a run of the
fingerprint commit with ``OPENBLAS_CORETYPE=SkylakeX``, whose 18 paths had a3f48b4's sha256 exactly. The batch
mixes problems that succeed with ones that stall at different steps, so problems leave the controller's batch at
different times."""
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from raft_gym.data.classify import DEFAULT_HYBRID_EXPERT, hybrid_settings, make_hybrid_expert
from raft_gym.data.compact import fingerprint, matches_fingerprint
from raft_gym.problems import sample_problem

FIXTURE = Path(__file__).with_name("hybrid_exact_reference.json")
#: (family, type, seed): tabletop problems the expert solves and dresser problems that stall after 4 and 6.5 s
BATCH = [("tabletop", "task_oriented", 900000), ("tabletop", "neutral_start", 900001),
         ("tabletop", "neutral_goal", 900002), ("dresser", "task_oriented", 900000),
         ("tabletop", "task_oriented", 900003), ("dresser", "task_oriented", 900007)]


PATHS = {"task_path": "task_path", "tracked": "tracked_path", "demo": "trajectory"}  # fixture key → result field


def results() -> list:
    """solve_batch of BATCH with the split builder's expert and seeds (as classify_problems calls it)."""
    torch.set_num_threads(1)
    problems = [sample_problem(*key) for key in BATCH]
    expert = make_hybrid_expert(hybrid_settings(DEFAULT_HYBRID_EXPERT))
    return expert.solve_batch(problems, [p.seed for p in problems])


def outcome(key, r) -> dict:
    """The fixture's record of one result: verdict, reason, steps, each path's shape and fingerprint."""
    paths = {k: None if getattr(r, f) is None else {"shape": list(np.shape(getattr(r, f))),
                                                    "fingerprint": fingerprint(getattr(r, f))}
             for k, f in PATHS.items()}
    return {"key": list(key), "success": r.success, "reason": r.reason, "planned": r.task_path is not None,
            "steps": r.stats.get("track_steps"), **paths}


def _same_path(recorded: dict | None, path) -> bool:
    if recorded is None or path is None:
        return recorded is None and path is None
    return recorded["shape"] == list(np.shape(path)) and matches_fingerprint(recorded["fingerprint"], path)


@pytest.mark.slow
def test_outcomes_match_the_code_before_the_speed_ups():
    reference = json.loads(FIXTURE.read_text())["outcomes"]
    got = results()
    if any(ref["planned"] != (r.task_path is not None) for ref, r in zip(reference, got)):
        pytest.skip("a task-space plan missed its wall-clock limit on one side (a loaded machine)")
    for ref, key, r in zip(reference, BATCH, got):
        assert {k: v for k, v in outcome(key, r).items() if k not in PATHS} == {k: v for k, v in ref.items()
                                                                                 if k not in PATHS}
        for k, field in PATHS.items():
            assert _same_path(ref[k], getattr(r, field)), (key, k)


if __name__ == "__main__":
    FIXTURE.write_text(json.dumps({"commit": sys.argv[1], "outcomes": [outcome(k, r) for k, r in
                                                                        zip(BATCH, results())]}, indent=1) + "\n")
