"""scripts/finetune_sweep.py end to end at a tiny scale (dpo + rwr, one budget of 6 reward evaluations, 2 seeds, 8
synthetic demos from `mini` problems, 2 test problems): every step's outputs, the tuning pick, statistics that are
those of the per-problem records, a resumed sweep that does no work, one-line errors; the statistics on
hand-worked cases; the real sweep file's plan."""
import json
from pathlib import Path

import numpy as np
import pytest

from agents.eval_stats import bootstrap_rate, compare_runs, mcnemar_exact, paired_bootstrap
from raft_gym.data import DemoRecord, write_shard
from raft_gym.engine import resolve_split
from raft_gym.formats import read_problem_file
from raft_gym.problems import load_problems

ROOT = Path(__file__).resolve().parents[2]
ARM = {"problems": {"limit": 2}, "batch_size": 2, "group_size": 3, "prefs": {"margin": 0.0},
       "monitor": {"every": 1, "problems": 2, "samples": 2}, "log_every": 1}
SWEEP = {"methods": {"dpo": "dpo.yaml", "rwr": "rwr.yaml"}, "budgets": [6], "evals_per_grad_step": 3,
         "seeds": [0, 1], "validation": {"stride": 2, "offset": 1},
         "tune": {"budget": 6, "seed": 0, "grid": {"dpo": {"dpo.beta": [20.0, 100.0]}}}}


def write_sweep(d: Path, **changes) -> Path:
    """A sweep file in ``d`` whose arms extend the real configs/finetune/sweep/ ones, shrunk to the tiny demos."""
    for method in ("dpo", "rwr"):
        arm = {"extends": str(ROOT / "configs/finetune/sweep" / f"{method}.yaml"), **ARM, "data": [str(d / "demos")]}
        (d / f"{method}.yaml").write_text(json.dumps(arm))
    (d / "sweep.yaml").write_text(json.dumps({**SWEEP, **changes}))
    return d / "sweep.yaml"


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    d = tmp_path_factory.mktemp("sweep")
    problems = load_problems(resolve_split("mini"))[::7][:8]
    (d / "demos").mkdir()
    write_shard(d / "demos" / "shard_00000.h5", [
        DemoRecord.from_problem(p, p.q_start + np.linspace(0, 1, 50)[:, None] * (p.q_goal - p.q_start),
                                expert="synthetic", planning_time=0.0) for p in problems])
    return d, problems


def args(world, *extra) -> list[str]:
    d, _ = world
    return ["--sweep", str(write_sweep(d)), "--out", str(d / "out"), "--split", "mini", "--stride", "20",
            "--num-problems", "2", "--val-problems", "2", "--figure", str(d / "out" / "budget.png"),
            "--base", str(ROOT / "agents/checkpoints/cpu_small.pt"), *extra]


@pytest.fixture(scope="module")
def sweep(script, world):
    return script.main(["all", *args(world)])


def test_every_step_writes_its_outputs(world, sweep):
    d, problems = world
    out = d / "out"
    assert read_problem_file(out / "validation_problems.json") == [problems[1], problems[3]]   # the odd rows
    assert set(sweep["tune"]) == {"dpo", "rwr"}
    assert set(sweep["tune"]["dpo"]["validation"]) == {"beta_20.0", "beta_100.0"}
    assert sweep["tune"]["rwr"]["tag"] == "default"
    for method in ("dpo", "rwr"):
        point = sweep["tune"][method]["tag"]
        runs = [out / "tune" / method / point, out / "runs" / method / point / "b6_s1"]   # seed 0 = the tune run
        for run in runs:
            timing = json.loads((run / "timing.json").read_text())
            assert set(timing) == ({"prefs", "finetune"} if method == "dpo" else {"finetune"})
            assert all(t["cpu_s"] > 0 and t["wall_s"] > 0 for t in timing.values())
            assert (run / "last.pt").exists()
        assert all((out / "eval" / method / point / f"b6_s{s}.json").exists() for s in (0, 1))
    assert (out / "eval" / "base.json").exists() and (out / "stats.md").exists()
    assert (out / "budget.png").stat().st_size > 10_000
    assert json.loads((out / "prefs" / "b6_s1" / "prefs.json").read_text())["totals"]["reward_evals"] == 6


def test_the_pick_is_the_best_validation_kx5_then_1x1(sweep):
    scores = sweep["tune"]["dpo"]["validation"]
    best = max(scores, key=lambda k: (scores[k]["Kx5"], scores[k]["1x1"]))
    assert sweep["tune"]["dpo"]["tag"] == best


def records(path: Path, regime: str) -> dict:
    recs = json.loads(path.read_text())["agents"][f"neurraft_{regime}"]["records"]
    return {r["problem_index"]: r for r in recs}


def test_stats_are_those_of_the_per_problem_records(world, sweep):
    d, _ = world
    stats, point = json.loads((d / "out" / "stats.json").read_text()), sweep["tune"]["dpo"]["tag"]
    for regime in ("1x1", "Kx5"):
        base = records(d / "out" / "eval" / "base.json", regime)
        runs = [records(d / "out" / "eval" / "dpo" / point / f"b6_s{s}.json", regime) for s in (0, 1)]
        assert sorted(base) == sorted(runs[0]) == sorted(runs[1]) and len(base) == stats["problems"] == 2
        success = np.array([[r[i]["success"] for i in sorted(base)] for r in runs], float)
        base_success = np.array([[base[i]["success"] for i in sorted(base)]], float)
        entry = stats["arms"]["dpo"]["6"][regime]
        assert entry["success"] == list(bootstrap_rate(success)) and entry["success"][0] == success.mean()
        assert entry["vs_base"]["delta"][0] == pytest.approx(success.mean() - base_success.mean())
        gained = [int(sum(r[i]["success"] and not base[i]["success"] for i in base)) for r in runs]
        lost = [int(sum(base[i]["success"] and not r[i]["success"] for i in base)) for r in runs]
        assert [m[:2] for m in entry["vs_base"]["mcnemar"]] == [list(x) for x in zip(gained, lost)]
        jl = np.mean([[r[i]["joint_limit_violation"] for i in base] for r in runs])
        assert entry["joint_limit_violation"] == jl
        assert stats["dpo_vs"]["rwr"]["6"][regime]["delta"][0] == pytest.approx(
            success.mean() - stats["arms"]["rwr"]["6"][regime]["success"][0])
    drift = {m: stats["arms"][m]["6"]["likelihood_drift"] for m in ("dpo", "rwr")}
    assert 0 <= drift["dpo"] <= 1 and drift["rwr"] is None                # DPO's diagnostic only
    assert "## 6 reward evaluations (2 gradient steps)" in (d / "out" / "stats.md").read_text()


def test_a_finished_sweep_is_skipped_on_resume(script, world, sweep, monkeypatch):
    def no_work(*a, **k):
        raise AssertionError("a finished step ran again")

    monkeypatch.setattr(script, "timed", no_work)
    monkeypatch.setattr("agents.evaluate.main", no_work)
    again = script.main(["all", *args(world)])
    assert [json.dumps(again[k]) for k in ("tune", "stats")] == [json.dumps(sweep[k]) for k in ("tune", "stats")]


def one_line_error(script, argv) -> str:
    with pytest.raises(SystemExit) as e:
        script.main(argv)
    message = str(e.value.code)
    assert message.startswith("finetune_sweep: error: ") and "\n" not in message
    return message


def test_bad_arguments_are_one_line(script, world, sweep, tmp_path):
    assert "invalid choice: 'fly'" in one_line_error(script, ["fly", *args(world)])
    assert "--stride must be >= 1" in one_line_error(script, ["eval", *args(world), "--stride", "0"])
    assert "--base nope.pt: no such checkpoint" in one_line_error(script, ["tune", *args(world), "--base", "nope.pt"])
    other = ["--out", str(tmp_path / "fresh")]
    assert "tuned.json does not exist: run the tune step first" in one_line_error(script, ["run", *args(world), *other])
    assert "not the requested test problems" in one_line_error(script, ["stats", *args(world), "--stride", "10"])
    sweep = ["--sweep", str(write_sweep(tmp_path, budgets=[9], tune={**SWEEP["tune"], "budget": 9}))]
    assert "dpo: budget 9 must be >= 2 x problems.limit (2) and a multiple of it" in one_line_error(
        script, ["tune", *args(world), *sweep])
    sweep = ["--sweep", str(write_sweep(tmp_path, seeds=[]))]
    assert "'seeds' must be a non-empty list" in one_line_error(script, ["tune", *args(world), *sweep])


def test_statistics_on_hand_worked_cases():
    treated, control = [1, 1, 1, 1, 1, 0, 1, 0], [0, 0, 0, 0, 0, 1, 1, 0]
    assert mcnemar_exact(treated, control) == (5, 1, pytest.approx(2 * 7 / 64))   # P[X <= 1], X ~ Bin(6, 1/2)
    assert mcnemar_exact(control, treated) == (1, 5, pytest.approx(2 * 7 / 64))
    assert mcnemar_exact(treated, treated) == (0, 0, 1.0)
    assert bootstrap_rate(np.ones((3, 10))) == (1.0, 1.0, 1.0)
    # seeds are resampled: one seed solves everything, the other nothing -> means 0, 1/2, 1 with p 1/4, 1/2, 1/4
    assert bootstrap_rate([[1] * 20, [0] * 20]) == (0.5, 0.0, 1.0)
    assert paired_bootstrap([[1] * 5], [[0] * 5]) == (1.0, 1.0, 1.0, 0.0)
    assert paired_bootstrap(treated, treated) == (0.0, 0.0, 0.0, 1.0)
    d, lo, hi, p = paired_bootstrap(treated, control)
    assert d == 0.5 and lo < d < hi and 0 < p < 0.2
    both = compare_runs([treated, treated], control)           # a base run once pairs with every seed
    assert both["mcnemar"] == [(5, 1, pytest.approx(7 / 32))] * 2 and both["delta"][0] == 0.5
    with pytest.raises(ValueError, match="0/1"):
        bootstrap_rate([[0.5]])


def test_the_real_sweep_plans_27_runs_at_equal_budgets(script):
    sweep = script.load_sweep(ROOT / script.SWEEP)
    assert list(sweep.methods) == ["dpo", "rwr", "ppo"] and len(sweep.budgets) * len(sweep.seeds) == 9
    assert [len(sweep.grid(m)) for m in sweep.methods] == [4, 4, 9]
    for budget, samples in zip(sweep.budgets, (8, 32, 128)):
        cfgs = {m: script.arm_config(sweep, m, budget, 0, sweep.grid(m)[0], Path("run"), Path("out"), "base.pt")
                for m in sweep.methods}
        assert cfgs["dpo"].prefs["samples"] * cfgs["dpo"].problems["limit"] == budget and \
            cfgs["dpo"].prefs["samples"] == samples
        assert all(c.budget == {"reward_evals": budget, "grad_steps": budget // 32} for c in cfgs.values())
        assert {(c.env["reward"], c.problems["limit"], c.base, c.lr) for c in cfgs.values()} == {
            ("rule", 256, "base.pt", 5e-5)}
