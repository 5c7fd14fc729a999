"""benchmarks/bench_env.py at tiny sizes: every row reports positive rates, the clearance timer counts the
configurations the env scores and restores the kernel, bullet rows above 64 envs can be skipped."""
import json
import math

import numpy as np
import pytest
import torch

import raft_gym.geometry.clearance as clearance
from raft_gym.envs import PlanningVectorEnv


@pytest.fixture(scope="module")
def problems(bench, tmp_path_factory):
    return bench.problems_file(tmp_path_factory.mktemp("bench") / "problems.json", 4, 0)


def test_quick_run_reports_positive_rates(bench, problems, tmp_path, capsys):
    out = tmp_path / "bench.json"
    results = bench.main(["--quick", "--threads", "1", "--problems", str(problems), "--json", str(out)])
    assert torch.get_num_threads() == 1  # restored (tests run on one thread)
    rows = results["rows"]
    assert [(r["env"], r["num_envs"], r["verify"]) for r in rows] == [
        ("single", 1, "spheres"), ("single", 1, "bullet"), ("vector", 2, "spheres"), ("vector", 2, "bullet"),
        ("vector", 4, "spheres"), ("vector", 4, "bullet")]
    for r in rows:
        for key in ("steps_per_s", "resets_per_s"):
            assert math.isfinite(r[key]) and r[key] > 0, (r, key)
        if r["env"] == "vector":
            assert r["clearance_configs_per_s"] > 0 and 0 < r["clearance_share"] <= 1
    assert json.loads(out.read_text())["rows"] == rows
    printed = capsys.readouterr().out
    assert "| vector | 4 | bullet |" in printed and "clearance goal" in printed


def test_clearance_timer_counts_the_scored_configurations(bench, problems):
    env = PlanningVectorEnv(3, split=problems, verify="spheres", num_waypoints=20)
    env.reset(seed=0)
    original = clearance.min_clearance
    with bench.ClearanceTimer() as timer:
        env.step(np.repeat(env.action_space.sample()[:1], 3, 0))
    assert clearance.min_clearance is original
    assert timer.configs == 3 * 20 and timer.rate > 0
    with pytest.raises(RuntimeError, match="no min_clearance call"):
        with bench.ClearanceTimer() as idle:
            pass
        idle.rate
    env.close()


def test_skip_bullet_large(bench, problems, capsys):
    results = bench.main(["--quick", "--threads", "1", "--problems", str(problems), "--sizes", "65",
                          "--skip-bullet-large"])
    assert results["rows"][-1] == {"env": "vector", "num_envs": 65, "verify": "bullet",
                                   "skipped": "--skip-bullet-large"}
    assert results["rows"][-2]["steps_per_s"] > 0
    assert "| vector | 65 | bullet | skipped (--skip-bullet-large)" in capsys.readouterr().out
