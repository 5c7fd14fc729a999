"""benchmarks/bench_planner.py at its smallest (cpu_small, 1 problem × 1 repeat): a wall and a CPU row with positive
stage times that add up to at most the whole plan call, candidate counts that fit the regime, the JSON and the
table; the problems cycle through the scene families and problem types."""
import json
import math
from pathlib import Path

import pytest
import torch

from agents.planner import STAGES
from raft_gym.problems import PROBLEM_TYPES
from raft_gym.scene.scenes import SCENE_TYPES


def check_rows(rows, preset):
    assert [(r["preset"], r["clock"]) for r in rows] == [(preset, "wall"), (preset, "cpu")]
    for r in rows:
        stages = [r[f"{s}_ms"] for s in STAGES]
        for key in (*(f"{s}_ms" for s in STAGES), "total_ms", "filter_all_ms", "total_all_ms"):
            assert math.isfinite(r[key]) and r[key] >= 0, (r, key)
        assert r["total_ms"] > 0 and r["total_all_ms"] > 0 and r["ik_ms"] > 0 and r["flow_ms"] > 0, r
        # one sample per stage: the stages lie inside the plan call and cover most of it
        assert sum(stages) <= r["total_ms"] * (1 + 1e-6) + 1e-3, r
        assert sum(stages) >= 0.25 * r["total_ms"], r
        assert r["filter_all_ms"] <= r["total_all_ms"] * (1 + 1e-6), r
        assert 1 <= r["checked"] <= r["candidates"], r


def test_smallest_run_rows_json_and_table(bench, tmp_path, capsys):
    out = tmp_path / "sub" / "planner.json"
    threads = torch.get_num_threads()
    result = bench.main(["--preset", "cpu_small", "--num-problems", "1", "--repeats", "1", "--threads", "1",
                         "--json", str(out)])
    assert torch.get_num_threads() == threads
    rows = result["rows"]
    check_rows(rows, "cpu_small")
    cfg = bench.PlannerConfig(regime="Kx5")  # at most K IK goals × 5 flow samples, 5 per goal found
    assert cfg.samples == 5 and cfg.samples <= rows[0]["candidates"] <= cfg.num_ik * cfg.samples
    assert rows[0]["candidates"] % cfg.samples == 0
    assert rows[0]["candidates"] == rows[1]["candidates"] and rows[0]["checked"] == rows[1]["checked"]
    assert result["regime"] == "Kx5" and result["threads"] == 1 and result["device"] == "cpu"
    saved = json.loads(out.read_text())
    assert saved["rows"] == rows and saved["header"] == result["header"]
    printed = capsys.readouterr().out
    assert result["header"] in printed
    assert printed.count("| cpu_small | wall |") == 1 and printed.count("| cpu_small | cpu |") == 1


def test_one_by_one_regime_plans_one_candidate(bench):
    rows = bench.main(["--preset", "cpu_small", "--regime", "1x1", "--num-problems", "2", "--repeats", "1"])["rows"]
    assert all(r["candidates"] == 1 and r["checked"] == 1 for r in rows)
    for r in rows:
        assert r["total_ms"] > 0 and r["filter_ms"] >= 0


def test_problems_cycle_families_and_types(bench):
    problems = bench.make_problems(4, 7)
    assert [p.seed for p in problems] == [7, 8, 9, 10]
    assert [p.scene_type for p in problems] == list(SCENE_TYPES[:4])
    assert [p.problem_type for p in problems] == [PROBLEM_TYPES[i % len(PROBLEM_TYPES)] for i in range(4)]
    obs = bench.observations(problems[:1], 0)
    assert obs[0]["points"].shape == (1, 2048 + 4096, 4)
    assert obs[0]["q_start"].shape == (1, 7) and obs[0]["goal_pose"].shape == (1, 7)


def test_bad_sizes_rejected(bench):
    for argv in (["--num-problems", "0"], ["--euler-steps", "0"]):
        with pytest.raises(SystemExit):
            bench.main(argv)


def test_euler_steps_scale_the_flow_flops(bench):
    """4 Euler steps run the network twice as often as 2: the plan's FLOPs grow by the flow's share."""
    model = bench.random_model("cpu_small", 0, "cpu")
    obs = bench.observations(bench.make_problems(1, 0), 0)[0]
    two, four = (bench.plan_flops(model, obs, {"regime": "1x1", "num_steps": n}, "cpu", 0) for n in (2, 4))
    result = bench.main(["--preset", "cpu_small", "--regime", "1x1", "--euler-steps", "4", "--num-problems", "1",
                         "--repeats", "1"])
    assert result["euler_steps"] == 4 and "4 Euler steps" in result["header"]
    assert result["flop_bound"][0]["gflop"] * 1e9 == pytest.approx(four)
    assert 1.2 * two < four < 2 * two


def test_a_trained_checkpoint_is_timed_under_its_file_name(bench, capsys):
    checkpoint = Path(__file__).resolve().parents[2] / "agents" / "checkpoints" / "cpu_small.pt"
    rows = bench.main(["--checkpoint", str(checkpoint), "--num-problems", "1", "--repeats", "1"])
    check_rows(rows["rows"], "cpu_small")
    assert [b["preset"] for b in rows["flop_bound"]] == ["cpu_small"]
    with pytest.raises(SystemExit):
        bench.main(["--checkpoint", "no/such.pt"])
    assert "--checkpoint no/such.pt: no such file" in capsys.readouterr().err
