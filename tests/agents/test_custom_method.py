"""A fine-tuning method of one's own (docs/custom_method.md): the worked example examples/custom_method/best_of_group.py
registers through a config's ``plugins``, fine-tunes the bundled cpu_small checkpoint on two problems through the one
trainer (finite losses, the budget counter = the reward evaluations that fed the learner, tags under charts/ and
losses/ only, exact resume), and its checkpoint evaluates with ``raft-gym evaluate``; its loss is the hand-computed
one; bad registrations, plugins and settings are one-line errors; the doc quotes the example file whole."""
import json
import re
import sys

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from agents.checkpoint import load_checkpoint, load_model
from agents.evaluate import main as evaluate
from agents.objectives.common import shared_draws, surrogate_nll
from agents.train.finetune import TAGS, FinetuneConfig, finetune, load_config, main
from agents.train.methods import FINETUNE_METHODS, RWR, load_plugins, register_method
from agents.train.methods.online import ROLLOUT_TAGS
from agents.train.rewards import RewardScorer
from helpers import REPO, TinyFlowNet, labelled_points, random_q, same_state, scalars
from raft_gym.data import DemoRecord, write_shard
from raft_gym.engine import resolve_split
from raft_gym.problems import load_problems, save_problems
from raft_gym.robot import normalize_joints

EXAMPLE = REPO / "examples" / "custom_method" / "best_of_group.py"
R, S = 12, 2   # 2 iterations × 2 problems × 3 plans; one gradient step each


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    d = tmp_path_factory.mktemp("custom_method")
    problems = load_problems(resolve_split("mini"))[:2]
    save_problems(d / "problems.json", problems)
    (d / "demos").mkdir()
    write_shard(d / "demos" / "shard_00000.h5", [
        DemoRecord.from_problem(p, p.q_start + np.linspace(0, 1, 50)[:, None] * (p.q_goal - p.q_start),
                                expert="synthetic", planning_time=0.0) for p in problems])
    return d


def config(world, run, **kw) -> dict:
    return {"method": "best_of_group", "plugins": [str(EXAMPLE)], "base": str(REPO / "agents/checkpoints/cpu_small.pt"),
            "data": [str(world / "demos")], "run_dir": str(world / run), "batch_size": 2, "group_size": 3,
            "budget": {"reward_evals": R, "grad_steps": S}, "lr": 1e-4, "log_every": 1, "checkpoint_every": 1,
            "monitor": {"every": 1, "problems": 2, "samples": 2}, "device": "cpu", "num_threads": 1,
            "best_of_group": {"min_reward": None}, **kw}


@pytest.fixture(scope="module")
def example():
    """The example's module, imported the way a config imports it."""
    load_plugins([str(EXAMPLE)])
    return sys.modules[FINETUNE_METHODS["best_of_group"].__module__]


@pytest.fixture(scope="module")
def whole(world, example):
    scored = []
    score = RewardScorer.score
    RewardScorer.score = lambda self, anchors, problems: (scored.append(len(problems)), score(self, anchors, problems))[1]
    try:
        return finetune(FinetuneConfig.from_dict(config(world, "whole"))), scored
    finally:
        RewardScorer.score = score


def test_runs_through_the_trainer_with_the_shared_budget_and_tags(world, whole):
    summary, scored = whole
    assert (summary["method"], summary["grad_steps"], summary["env_reward_evals"]) == ("best_of_group", S, R)
    logs = scalars(summary["run_dir"])
    assert all(t.startswith(("charts/", "losses/")) for t in logs)
    assert set(TAGS) | set(ROLLOUT_TAGS) | {"losses/best_of_group", "losses/fm", "losses/diag/kept_fraction"} <= set(logs)
    assert all(np.isfinite(v) for t in logs if t.startswith("losses/") for _, v in logs[t])
    assert logs["charts/env_reward_evals"] == [(0, 0.0), (1, 6.0), (2, 12.0)]
    monitor = logs["charts/monitor_reward_evals"][-1][1]
    assert sum(scored) - monitor == R == summary["env_reward_evals"]     # every scored plan outside the monitor counts
    assert logs["charts/action_drift"][0] == (0, 0.0) and logs["charts/action_drift"][-1][1] > 0
    ckpt = load_checkpoint(summary["checkpoint"])
    assert ckpt["finetune"]["method"] == "best_of_group" and ckpt["finetune"]["budget"] == {"reward_evals": R,
                                                                                          "grad_steps": S}
    saved = load_config(world / "whole" / "config.yaml")                 # the run's config reads back as it ran
    assert saved.to_dict() == FinetuneConfig.from_dict(config(world, "whole")).to_dict()
    assert saved.sections == {"best_of_group": {"min_reward": None, "num_mc": 1}}


def test_resume_reproduces_the_uninterrupted_run(world, whole):
    first = finetune(FinetuneConfig.from_dict(config(world, "split")), max_steps=1)
    rest = finetune(FinetuneConfig.from_dict(config(world, "split")))
    assert (first["grad_steps"], rest["resumed_from"], rest["env_reward_evals"]) == (1, 1, R)
    a, b = (load_checkpoint(s["checkpoint"]) for s in (whole[0], rest))
    assert same_state(a["model"], b["model"]) and a["counters"] == b["counters"]
    assert scalars(rest["run_dir"])["losses/total"] == scalars(whole[0]["run_dir"])["losses/total"]
    with pytest.raises(ValueError, match="cannot resume, config keys \\['best_of_group'\\]"):
        finetune(FinetuneConfig.from_dict(config(world, "split", best_of_group={"min_reward": 0.0})))


def test_the_checkpoint_evaluates_like_any_other(world, whole, tmp_path):
    out = tmp_path / "eval.json"
    assert evaluate(["--checkpoint", whole[0]["checkpoint"], "--split", str(world / "problems.json"), "--regimes",
                     "1x1", "--references", "none", "--verify", "spheres", "--num-envs", "2", "--threads", "1",
                     "--json", str(out), "--quiet"]) == 0
    assert json.loads(out.read_text())["agents"]["neurraft_1x1"]["table"]["groups"]["overall"]["num_problems"] == 2


def test_loss_fits_each_groups_best_plan(example):
    reward = torch.tensor([0.1, 0.3, 0.3, -0.2, -11.0, -0.4], dtype=torch.float64)
    group = torch.tensor([5, 5, 5, 2, 2, 2])
    assert example.group_best(reward, group).tolist() == [3, 1]            # group ids 2, 5; the first of a tie
    model = TinyFlowNet(dtype=torch.float64)
    td = TensorDict({"points": labelled_points(6).double(), "reward": reward, "group": group,
                     "plans": random_q((6, 5), torch.Generator().manual_seed(0), torch.float64)}, batch_size=[6])
    loss = example.BestOfGroupLoss(model, min_reward=0.0, num_mc=2, seed=3)
    loss.set_keys(anchors="plans")
    out = loss(td)
    x0, t = shared_draws(torch.Generator().manual_seed(3), 2, 2, 5, "uniform", dtype=torch.float64)
    nll = surrogate_nll(model, model.encode(td["points"][[3, 1]]), normalize_joints(td["plans"][[3, 1]]), x0, t, 0.05)
    torch.testing.assert_close(out["loss_best_of_group"], nll[1], rtol=1e-12, atol=0)   # group 2's best is < 0
    assert out["kept_fraction"].item() == 0.5 and out["best_reward"].item() == pytest.approx(0.05)
    assert out["reward_gap"].item() == pytest.approx(((-0.2 + 11.6 / 3) + (0.3 - 0.7 / 3)) / 2)
    out["loss_best_of_group"].backward()
    assert all(p.grad is not None for p in model.parameters())


def test_bad_registrations_plugins_and_settings_are_one_line_errors(world, example, tmp_path, capsys):
    with pytest.raises(ValueError, match="config key 'best_of_group.num_mc'"):
        FinetuneConfig.from_dict(config(world, "bad", best_of_group={"num_mc": 0}))
    with pytest.raises(ValueError, match="config key 'best_of_group': unknown keys \\['beta'\\]"):
        FinetuneConfig.from_dict(config(world, "bad", best_of_group={"beta": 1.0}))
    with pytest.raises(ValueError, match="unknown config keys \\['grpo'\\]"):
        FinetuneConfig.from_dict(config(world, "bad", grpo={}))
    with pytest.raises(ValueError, match="config key 'plugins': cannot import 'no_such_module_xyz'"):
        FinetuneConfig.from_dict(config(world, "bad", plugins=["no_such_module_xyz"]))
    broken = tmp_path / "broken.py"
    broken.write_text("raise RuntimeError('half-written plugin')\n")
    with pytest.raises(ValueError, match="cannot import .*broken.py': RuntimeError: half-written plugin"):
        load_plugins([str(broken)])
    with pytest.raises(ValueError, match="missing \\['kind'"):
        register_method(type("Bare", (), {"name": "bare"}))
    with pytest.raises(ValueError, match="the name 'rwr' is taken by agents.train.methods.online.RWR"):
        register_method(type("Other", (RWR,), {"name": "rwr"}))
    with pytest.raises(ValueError, match="name must be a lowercase identifier"):
        register_method(type("Bad", (RWR,), {"name": "Best-of"}))
    register_method(type("Monitor", (RWR,), {"name": "monitor"}))
    try:
        with pytest.raises(ValueError, match="config key 'method': the method's name 'monitor' is a config key"):
            FinetuneConfig(method="monitor", iterations=1)
    finally:
        del FINETUNE_METHODS["monitor"]
    path = tmp_path / "bad.yaml"
    path.write_text(json.dumps(config(world, "bad", plugins=[str(tmp_path / "missing.py")])))
    assert main(["--config", str(path), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "missing.py" in err


def test_the_doc_quotes_the_example_whole(monkeypatch):
    """Every code block of docs/custom_method.md that names a file is a verbatim piece of it, and the python
    blocks, in order, are the whole example (blank lines between the pieces aside)."""
    doc = (REPO / "docs" / "custom_method.md").read_text()
    blocks = re.findall(r"```(\w+) title=\"([^\"]+)\"\n(.*?)```", doc, re.S)
    assert {path for _, path, _ in blocks} == {"examples/custom_method/best_of_group.py",
                                                "examples/custom_method/best_of_group.yaml"}
    rest = {path: (REPO / path).read_text() for _, path, _ in blocks}
    for _, path, code in blocks:
        at = rest[path].find(code)
        assert at >= 0 and not rest[path][:at].strip(), (path, code[:80])  # the next piece of the file, in order
        rest[path] = rest[path][at + len(code):]
    assert not rest["examples/custom_method/best_of_group.py"].strip()
    monkeypatch.chdir(REPO)                                  # the config's paths are relative to the repository
    cfg = load_config("examples/custom_method/best_of_group.yaml")
    assert cfg.method == "best_of_group" and cfg.budget == load_config(
        "configs/finetune/cpu_small/equal_budget_rwr.yaml").budget
