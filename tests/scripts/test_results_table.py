"""scripts/results_table.py --paired / --within on hand-made evaluate JSONs: counts, gained / lost and the exact McNemar p
worked by hand, violation counts, and runs over different problems refused in one line."""
import json
from pathlib import Path

import pytest


def records(success: list[bool], limits: list[bool]) -> list[dict]:
    return [{"problem_index": 10 * i, "success": s, "joint_limit_violation": j, "self_collision": False}
            for i, (s, j) in enumerate(zip(success, limits))]


def write_run(path: Path, success: list[bool], limits: list[bool]) -> str:
    path.write_text(json.dumps({"agents": {"neurraft_1x1": {"records": records(success, limits)}}}))
    return str(path)


def test_paired_comparison_hand_worked(script, tmp_path, capsys):
    # 6 problems: treated gains problems 0, 1, 2 and loses none -> b = 3, c = 0, p = 2 · 0.5³ = 0.25
    treated = write_run(tmp_path / "t.json", [1, 1, 1, 1, 0, 0], [0, 0, 0, 0, 1, 0])
    control = write_run(tmp_path / "c.json", [0, 0, 0, 1, 0, 0], [1, 1, 0, 0, 0, 0])
    assert script.main(["--paired", treated, control]) == 0
    line = capsys.readouterr().out.strip()
    assert line == ("neurraft_1x1: n = 6, solved 4 vs 1 (+50.0 points), +3 / -0, exact McNemar p = 0.250; "
                    "joint-limit violations 1 vs 2, self collisions 0 vs 0")


def test_paired_runs_must_share_their_problems(script, tmp_path, capsys):
    a = write_run(tmp_path / "a.json", [1, 0], [0, 0])
    b = write_run(tmp_path / "b.json", [1, 0, 1], [0, 0, 0])
    assert script.main(["--paired", a, b]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "results_table: agent 'neurraft_1x1': the two files do not hold the same problems"
    with pytest.raises(SystemExit):
        script.main(["--paired", a])
    capsys.readouterr()
    other = tmp_path / "o.json"
    other.write_text(json.dumps({"agents": {"pointcloud_ompl": {"records": records([1, 0], [0, 0])}}}))
    assert script.main(["--paired", a, str(other)]) == 2
    assert capsys.readouterr().err.strip() == ("results_table: the two files share no agent (neurraft_1x1 vs "
                                               "pointcloud_ompl)")


def test_paired_skips_an_agent_of_one_file_only(script, tmp_path, capsys):
    """A reference evaluated in one of the runs only (e.g. OMPL beside the new checkpoint) is not compared."""
    a = tmp_path / "a.json"
    a.write_text(json.dumps({"agents": {"neurraft_1x1": {"records": records([1, 1], [0, 0])},
                                        "pointcloud_ompl": {"records": records([1, 0], [0, 0])}}}))
    b = write_run(tmp_path / "b.json", [0, 1], [0, 0])
    assert script.main(["--paired", str(a), b]) == 0
    assert capsys.readouterr().out.strip().startswith("neurraft_1x1: n = 2, solved 2 vs 1 (+50.0 points), +1 / -0")


def test_within_one_file_hand_worked(script, tmp_path, capsys):
    # the same counts as above, two agents of one sweep file; then an unknown agent and a bad pair: one line each
    path = tmp_path / "sweep.json"
    path.write_text(json.dumps({"agents": {
        "neurraft_Kx5_e8": {"records": records([1, 1, 1, 1, 0, 0], [0, 0, 0, 0, 1, 0])},
        "neurraft_Kx5": {"records": records([0, 0, 0, 1, 0, 0], [1, 1, 0, 0, 0, 0])}}}))
    assert script.main([str(path), "--within", "neurraft_Kx5_e8:neurraft_Kx5"]) == 0
    assert capsys.readouterr().out.strip() == (
        "neurraft_Kx5_e8 vs neurraft_Kx5: n = 6, solved 4 vs 1 (+50.0 points), +3 / -0, exact McNemar p = 0.250; "
        "joint-limit violations 1 vs 2, self collisions 0 vs 0")
    assert script.main([str(path), "--within", "neurraft_Kx5:neurraft_1x1"]) == 2
    assert capsys.readouterr().err.strip() == (
        f"results_table: {path}: no agent 'neurraft_1x1' (agents: neurraft_Kx5_e8, neurraft_Kx5)")
    assert script.main([str(path), "--within", "neurraft_Kx5"]) == 2
    assert "TREATED:CONTROL" in capsys.readouterr().err
