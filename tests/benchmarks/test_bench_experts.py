"""benchmarks/bench_experts.py on one tabletop neutral-start problem: both experts' summaries are consistent (solved
≤ problems, demos/s = solved / seconds, hybrid failures account for the rest, "both" ≤ either), the accepted demos
have negative SPARC and an EE path no shorter than the start-goal chord; the summary on hand-made rows; JSON and
the printed table."""
import json
import math

import numpy as np
import pytest
import torch

from raft_gym.problems import sample_problem
from raft_gym.robot import fk

MAX_MISS = 0.05  # HybridExpert default: its demo ends within 5 cm of the planned goal (hindsight goal)


def check_summary(s, problems):
    assert s["problems"] == problems and 0 <= s["solved"] <= problems
    assert s["solve_rate"] == pytest.approx(s["solved"] / problems)
    assert math.isfinite(s["seconds"]) and s["seconds"] > 0
    assert s["demos_per_s"] >= 0 and s["demos_per_s"] == pytest.approx(s["solved"] / s["seconds"])
    for key in ("joint_sparc", "ee_sparc", "ee_path_length"):
        assert (s[key] is None) == (s["solved"] == 0), (s, key)


def test_one_problem_end_to_end(bench, tmp_path, capsys):
    out = tmp_path / "experts.json"
    results = bench.main(["--per-type", "1", "--families", "tabletop", "--problem-types", "neutral_start",
                          "--json", str(out)])
    assert list(results) == ["tabletop"]
    res = results["tabletop"]
    check_summary(res["global"], 1)
    check_summary(res["hybrid"], 1)
    assert sum(res["hybrid"]["failures"].values()) == 1 - res["hybrid"]["solved"]
    assert 0 <= res["both"] <= min(res["global"]["solved"], res["hybrid"]["solved"])
    assert res["global"]["solved"] == 1  # an easy tabletop problem (the global expert solves 6/6 in ~0.2 s each)

    problem = sample_problem("tabletop", "neutral_start", 0)
    chord = float(np.linalg.norm(fk(torch.as_tensor(problem.q_start))[:3, 3].numpy() - problem.goal_pose[:3, 3]))
    for name, slack in (("global", 1e-3), ("hybrid", MAX_MISS)):
        s = res[name]
        if s["solved"]:
            assert s["joint_sparc"] < 0 and s["ee_sparc"] < 0, s
            assert s["ee_path_length"] >= chord - slack, (name, s["ee_path_length"], chord)

    assert json.loads(out.read_text()) == json.loads(json.dumps(results))
    printed = capsys.readouterr().out
    assert f"tabletop      global    {res['global']['solved']}/1" in printed
    assert f"tabletop      hybrid    {res['hybrid']['solved']}/1" in printed
    assert f"both solved {res['both']}; hybrid failures {res['hybrid']['failures']}" in printed


def test_summary_of_hand_made_rows(bench):
    rows = [None, {"joint_sparc": -2.0, "ee_sparc": -1.0, "ee_path_length": 0.5},
            {"joint_sparc": -4.0, "ee_sparc": -3.0, "ee_path_length": 1.5}]
    assert bench._summary(rows, 4.0) == {"problems": 3, "solved": 2, "solve_rate": 2 / 3, "demos_per_s": 0.5,
                                         "seconds": 4.0, "joint_sparc": -3.0, "ee_sparc": -2.0,
                                         "ee_path_length": 1.0}
    none = bench._summary([None, None], 1.0)
    assert (none["solved"], none["solve_rate"], none["demos_per_s"], none["joint_sparc"]) == (0, 0.0, 0.0, None)


def test_unknown_family_and_bad_controller_rejected(bench, capsys):
    with pytest.raises(SystemExit):
        bench.main(["--families", "kitchen"])
    for bad, message in (("[1]", "JSON object"), ("{\"gain\": -1}", "gain"), ("{\"speed\": 1}", "speed")):
        with pytest.raises(SystemExit):
            bench.main(["--controller", bad])
        assert message in capsys.readouterr().err


def test_hybrid_only_with_controller_settings(bench, capsys, monkeypatch):
    def no_global(*args, **kwargs):
        raise AssertionError("--hybrid-only must not construct the global expert")

    monkeypatch.setattr(bench, "GlobalExpert", no_global)
    results = bench.main(["--per-type", "1", "--families", "tabletop", "--problem-types", "neutral_start",
                          "--hybrid-only", "--controller", '{"scene_margin": 0.0}'])
    assert list(results["tabletop"]) == ["hybrid"]
    check_summary(results["tabletop"]["hybrid"], 1)
    printed = capsys.readouterr().out
    assert "global" not in printed.split("\n", 1)[1] and "both solved" not in printed
