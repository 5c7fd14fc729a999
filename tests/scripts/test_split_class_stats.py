"""scripts/split_class_stats.py on a hand-made classification log: counts, CPU per problem, the CPU-hour estimate
worked by hand, never-seen classes, a corrupt line and a work dir without a log."""
import importlib.util
import json
import math
from pathlib import Path

import pytest

from raft_gym.problems import PROBLEM_TYPES
from raft_gym.scene.scenes import SCENE_TYPES

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "split_class_stats.py"


@pytest.fixture(scope="module")
def script():
    spec = importlib.util.spec_from_file_location("split_class_stats", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def write_log(path: Path, rows) -> None:
    path.mkdir(parents=True, exist_ok=True)
    (path / "split-classes-abc.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_counts_and_hand_worked_estimate(script, tmp_path, capsys):
    # every (family, type): one both_solvable (1 s) and one global_solvable (3 s) -> fraction 1/2, 2 s / problem
    rows = [{"key": [f, t, s], "class": c, "seconds": sec}
            for f in SCENE_TYPES for t in PROBLEM_TYPES
            for s, (c, sec) in enumerate((("both_solvable", 1.0), ("global_solvable", 3.0)))]
    rows.append({"key": ["tabletop", "task_oriented", 99], "class": "unsampled", "seconds": 0.0})  # ignored
    write_log(tmp_path, rows)
    out = script.main([str(tmp_path)])
    g = out["groups"][("tabletop", "task_oriented")]
    assert g["n"] == 2 and g["cpu_s"] == 2.0 and g["classes"]["both_solvable"] == 1
    # 1,800 slots / (1/2) x 2 s = 7,200 s = 2 h, for both classes seen; hybrid_solvable never seen
    assert out["hours"]["both_solvable"] == pytest.approx(2.0)
    assert out["hours"]["global_solvable"] == pytest.approx(2.0)
    assert math.isinf(out["hours"]["hybrid_solvable"])
    printed = capsys.readouterr().out
    assert "| tabletop | task_oriented | 2 | 1 (50 %) | 0 (0 %) | 1 (50 %) | 0 (0 %) | 50 % | 2.00 |" in printed
    assert "hybrid_solvable: some (family, type) never gave this class" in printed


def test_bad_logs(script, tmp_path):
    with pytest.raises(SystemExit, match="no split-classes"):
        script.main([str(tmp_path)])
    (tmp_path / "split-classes-x.jsonl").write_text('{"key": ["tabletop", "task_oriented", 1]}\n{"key": \n')
    with pytest.raises(SystemExit, match=r"split-classes-x.jsonl:2: not a JSON line"):
        script.main([str(tmp_path)])
