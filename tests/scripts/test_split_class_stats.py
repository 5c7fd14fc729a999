"""scripts/split_class_stats.py on a hand-made classification log: counts, CPU per problem, the CPU-hour estimate
worked by hand, never-seen classes, a corrupt line, a work dir without a log and one with logs of two settings."""
import json
import math
from pathlib import Path

import pytest

from raft_gym.problems import PROBLEM_TYPES
from raft_gym.scene.scenes import SCENE_TYPES


def write_log(path: Path, rows) -> None:
    path.mkdir(parents=True, exist_ok=True)
    (path / "split-classes-abc.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_counts_and_hand_worked_estimate(script, tmp_path, capsys):
    # every (family, type): one both (1 s) and one global_only (3 s; in a log written with the old name) ->
    # fraction 1/2, 2 s / problem
    rows = [{"key": [f, t, s], "class": c, "seconds": sec}
            for f in SCENE_TYPES for t in PROBLEM_TYPES
            for s, (c, sec) in enumerate((("both", 1.0), ("global_solvable", 3.0)))]
    rows.append({"key": ["tabletop", "task_oriented", 99], "class": "unsampled", "seconds": 0.0})  # ignored
    # a "hybrid_failed" entry completed later by a global_only build: only its last line counts
    rows.insert(0, {"key": ["tabletop", "task_oriented", 1], "class": "hybrid_failed", "seconds": 9.0})
    write_log(tmp_path, rows)
    out = script.main([str(tmp_path)])
    g = out["groups"][("tabletop", "task_oriented")]
    assert g["n"] == 2 and g["cpu_s"] == 2.0 and g["classes"]["both"] == 1 and g["classes"]["global_only"] == 1
    # 1,800 slots / (1/2) x 2 s = 7,200 s = 2 h, for both outcomes seen and for "hybrid" (hybrid_only or both);
    # hybrid_only never seen
    assert out["hours"]["both"] == pytest.approx(2.0)
    assert out["hours"]["global_only"] == pytest.approx(2.0)
    assert out["hours"]["hybrid"] == pytest.approx(2.0)
    assert math.isinf(out["hours"]["hybrid_only"])
    printed = capsys.readouterr().out
    header, rule = printed.splitlines()[:2]
    assert rule == "|" + "---|" * (header.count("|") - 1)
    assert "| tabletop | task_oriented | 2 | 1 (50 %) | 0 (0 %) | 1 (50 %) | 0 (0 %) | 0 (0 %) | 50 % | 2.00 |" in printed
    assert "hybrid_only: some (family, type) never gave its outcomes" in printed


def test_bad_logs(script, tmp_path):
    with pytest.raises(SystemExit, match="no split-classes"):
        script.main([str(tmp_path)])
    (tmp_path / "split-classes-x.jsonl").write_text('{"key": ["tabletop", "task_oriented", 1]}\n{"key": \n')
    with pytest.raises(SystemExit, match=r"split-classes-x.jsonl:2: not a JSON line"):
        script.main([str(tmp_path)])
    (tmp_path / "split-classes-y.jsonl").write_text('{"key": ["tabletop", "task_oriented", 1], "class": "both", '
                                                    '"seconds": 1.0}\n')
    with pytest.raises(SystemExit, match=r"2 classification logs of different settings \(split-classes-x.jsonl, "
                                         r"split-classes-y.jsonl\): give one of them"):
        script.main([str(tmp_path)])
    assert script.main([str(tmp_path / "split-classes-y.jsonl")])["groups"][("tabletop", "task_oriented")]["n"] == 1
