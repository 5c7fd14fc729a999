"""agents.train.finetune on a tiny random checkpoint and 4 mini problems: each method trains under one equal budget and
stops at the same counts with the fixed TensorBoard tags, the output loads as a model with its finetune section,
resume reproduces the uninterrupted run exactly (in-process for every method, and after SIGKILL of a CLI run), and
configs (the shipped YAML files included) are validated."""
from pathlib import Path

import numpy as np
import pytest
import yaml

from agents.checkpoint import load_checkpoint, load_model
from raft_gym.files import sha256_file
from agents.train.finetune import LOSS_TERMS, METHODS, TAGS, FinetuneConfig, finetune, load_config, main
from agents.train.methods.online import ROLLOUT_TAGS
from agents.train.methods.pretrain import TAGS as PRETRAIN_TAGS
from agents.train.pairs import PrefsConfig, build_preferences
from agents.train.trainer import SHARED_TAGS
from helpers import REPO, same_state, scalars, sigkill_mid_run, write_base
from raft_gym.data import DemoRecord, write_shard
from raft_gym.engine import resolve_split
from raft_gym.problems import load_problems

R, S = 12, 4   # the equal budget: 4 contexts × 3 candidates = 2 iterations × 2 problems × 3 samples; 4 steps


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    d = tmp_path_factory.mktemp("finetune")
    write_base(d / "base.pt")
    problems = load_problems(resolve_split("mini"))[:4]
    (d / "demos").mkdir()
    write_shard(d / "demos" / "shard_00000.h5", [
        DemoRecord.from_problem(p, p.q_start + np.linspace(0, 1, 50)[:, None] * (p.q_goal - p.q_start),
                                expert="synthetic", planning_time=0.0) for p in problems])
    world = {"dir": d}
    build_preferences(PrefsConfig.from_finetune(config(world, "dpo", "unused")))
    return world


def config(world, method, run, **kw) -> FinetuneConfig:
    d = world["dir"]
    base = dict(method=method, base=str(d / "base.pt"), data=[str(d / "demos")], run_dir=str(d / run),
                prefs={"dir": str(d / "prefs"), "source": "demo_goal", "samples": 3, "margin": 0.0, "chunk": 3},
                batch_size=2, group_size=3, updates_per_iteration=2, budget={"reward_evals": R, "grad_steps": S},
                lr=1e-3, monitor={"every": 2, "problems": 2, "samples": 2}, log_every=1, checkpoint_every=1,
                device="cpu", ppo={"sigma": 0.1, "clip_epsilon": 0.2, "kl_coef": 0.1}, rwr={"beta": 2.0})
    return FinetuneConfig(**{**base, **kw})



@pytest.fixture(scope="module")
def runs(world):
    return {m: finetune(config(world, m, f"whole_{m}")) for m in METHODS}


def test_equal_budget_counts_and_fixed_tags(world, runs):
    base_sha = sha256_file(world["dir"] / "base.pt")
    base = load_checkpoint(world["dir"] / "base.pt")["model"]
    monitor0 = set()
    for method, summary in runs.items():
        assert (summary["grad_steps"], summary["env_reward_evals"]) == (S, R), method
        logs = scalars(summary["run_dir"])
        expected = set(TAGS) | {f"losses/{t}" for t in LOSS_TERMS[method]}
        assert expected <= set(logs), (method, expected - set(logs))
        assert [s for s, _ in logs["losses/total"]] == [1, 2, 3, 4]
        assert [s for s, _ in logs["charts/reward_mean"]] == [0, 2, 4]
        assert logs["charts/grad_steps"][-1] == (4, 4.0) and logs["charts/env_reward_evals"][-1] == (4, float(R))
        assert logs["charts/monitor_reward_evals"][-1] == (4, 3 * 2 * 2.0)    # 3 monitor passes × 2 × 2 samples
        assert any(t.startswith("losses/diag/") for t in logs)
        monitor0.add(logs["charts/reward_mean"][0][1])
        model, ckpt = load_model(summary["checkpoint"])
        assert ckpt["kind"] == "finetune" and ckpt["step"] == S
        ft = ckpt["finetune"]
        assert ft["method"] == method and ft["base_sha256"] == base_sha and ft["budget"] == {"reward_evals": R,
                                                                                               "grad_steps": S}
        assert ft["beta"] == {"dpo": 100.0, "rwr": 2.0, "ppo": None}[method]
        assert not same_state(model.state_dict(), base)
    assert len(monitor0) == 1                    # every method's step-0 monitor sees the same base model and inputs
    online = {m: scalars(runs[m]["run_dir"])["charts/env_reward_evals"] for m in ("rwr", "ppo")}
    assert online["rwr"] == online["ppo"] and [v for _, v in online["rwr"]] == [0, 6, 6, 12, 12]


def test_one_tag_namespace_across_methods(runs):
    """Every tag is under charts/ or losses/; the charts of every method are the same tags (the online ones add
    their rollout's), its losses/ are the total and its own terms, and every run (pretraining's too) has the
    shared tags, so runs of different methods overlay in one TensorBoard view."""
    charts = {t for t in TAGS if t.startswith("charts/")}
    assert set(SHARED_TAGS) <= set(TAGS) and set(SHARED_TAGS) <= set(PRETRAIN_TAGS)
    for method, summary in runs.items():
        tags = set(scalars(summary["run_dir"]))
        assert all(t.startswith(("charts/", "losses/")) for t in tags), method
        online = set(ROLLOUT_TAGS) if method != "dpo" else set()
        assert {t for t in tags if t.startswith("charts/")} == charts | online, method
        assert {t for t in tags if t.startswith("losses/") and not t.startswith("losses/diag/")} == \
            {"losses/total"} | {f"losses/{t}" for t in LOSS_TERMS[method]}, method
        diag = {t.removeprefix("losses/diag/") for t in tags if t.startswith("losses/diag/")}
        assert not diag & {*LOSS_TERMS[method], "grad_norm"}, method   # nothing logged twice
    assert [v for _, v in scalars(runs["dpo"]["run_dir"])["charts/action_drift"]][0] == 0.0


@pytest.mark.parametrize("method", METHODS)
def test_resume_reproduces_the_uninterrupted_run(world, runs, method):
    first = finetune(config(world, method, f"split_{method}"), max_steps=2)
    assert first["grad_steps"] == 2
    rest = finetune(config(world, method, f"split_{method}"))
    assert rest["resumed_from"] == 2 and rest["grad_steps"] == S and rest["env_reward_evals"] == R
    a, b = (load_checkpoint(Path(r["checkpoint"])) for r in (runs[method], rest))
    assert same_state(a["model"], b["model"])          # the objective's reference stayed the base model too
    assert all(same_state(a["optimizer"]["state"][k], b["optimizer"]["state"][k]) for k in a["optimizer"]["state"])
    logs = scalars(rest["run_dir"])
    assert [s for s, _ in logs["losses/total"]] == [1, 2, 3, 4]
    assert logs["losses/total"] == scalars(runs[method]["run_dir"])["losses/total"]
    with pytest.raises(ValueError, match="cannot resume"):
        finetune(config(world, method, f"split_{method}", lr=2e-3))


def test_sigkill_then_resume(world, tmp_path):
    """A CLI PPO run killed with SIGKILL after a checkpoint resumes to the weights of a run never killed."""
    cfg = config(world, "ppo", "killed", budget=None, iterations=6, updates_per_iteration=1,
                 monitor={"every": 100, "problems": 1, "samples": 2}).to_dict()
    cfg["run_dir"] = str(tmp_path / "killed")
    path = tmp_path / "ppo.yaml"
    path.write_text(yaml.safe_dump(cfg))
    last = tmp_path / "killed" / "last.pt"
    sigkill_mid_run("agents.train.finetune", path, """
        import agents.train.rewards as rewards
        score = rewards.RewardScorer.score  # each reward evaluation 0.3 s slower
        rewards.RewardScorer.score = lambda self, *a, **k: (time.sleep(0.3), score(self, *a, **k))[1]
    """, last)
    killed_at = load_checkpoint(last)["counters"]["iteration"]
    assert 1 <= killed_at < 6
    assert main(["--config", str(path), "--no-progress"]) == 0
    never = finetune(FinetuneConfig(**{**cfg, "run_dir": str(tmp_path / "never")}))
    a, b = load_checkpoint(last), load_checkpoint(never["checkpoint"])
    assert a["counters"] == b["counters"] and a["counters"]["grad_steps"] == 6
    assert same_state(a["model"], b["model"])
    steps = [s for s, _ in scalars(tmp_path / "killed")["losses/total"]]
    assert steps == [1, 2, 3, 4, 5, 6]


def test_pairs_follow_their_files_not_the_dataset_size(world, tmp_path):
    """A shard appended after the contexts' files keeps the pairs usable; a changed file or other contexts do not."""
    import shutil

    d = world["dir"]
    grown = tmp_path / "grown"
    shutil.copytree(d / "demos", grown)
    shutil.copy(d / "demos" / "shard_00000.h5", grown / "shard_00001.h5")       # 4 more rows after the contexts
    limited = {"stride": 1, "offset": 0, "limit": 4}                          # the 4 contexts of the pairs
    prefs = {"dir": str(tmp_path / "prefs"), "source": "demo_goal", "samples": 3, "margin": 0.0, "chunk": 3}
    build_preferences(PrefsConfig.from_finetune(config(world, "dpo", "x", prefs=prefs, problems=limited)))
    summary = finetune(config(world, "dpo", str(tmp_path / "run"), data=[str(grown)], prefs=prefs, problems=limited))
    assert summary["grad_steps"] == S
    with pytest.raises(ValueError, match="other files than this dataset's 8 contexts"):   # no limit: all 8 rows
        finetune(config(world, "dpo", str(tmp_path / "run2"), data=[str(grown)], prefs=prefs))
    with pytest.raises(ValueError, match="other context rows"):
        finetune(config(world, "dpo", str(tmp_path / "run4"), data=[str(grown)], prefs=prefs,
                        problems={**limited, "offset": 1, "limit": 3}))
    changed = tmp_path / "changed"
    changed.mkdir()
    problems = load_problems(resolve_split("mini"))[4:8]
    write_shard(changed / "shard_00000.h5", [DemoRecord.from_problem(p, np.linspace(p.q_start, p.q_goal, 50),
                                                                      expert="synthetic", planning_time=0.0)
                                             for p in problems])
    with pytest.raises(ValueError, match=r"other file contents \(sha256\)"):
        finetune(config(world, "dpo", str(tmp_path / "run3"), data=[str(changed)], prefs=prefs, problems=limited))


def test_config_validation_and_refusals(world, tmp_path):
    with pytest.raises(ValueError, match="unknown config keys"):
        FinetuneConfig.from_dict({"method": "dpo", "gamma": 1})
    with pytest.raises(ValueError, match="'epochs'"):
        FinetuneConfig(method="dpo", epochs=None, max_steps=None)
    with pytest.raises(ValueError, match="'iterations'"):
        FinetuneConfig(method="rwr")
    with pytest.raises(ValueError, match="dpo"):
        FinetuneConfig(dpo={"beta": 1.0, "temperature": 2})
    with pytest.raises(ValueError, match="minibatch_problems"):
        FinetuneConfig(batch_size=4, minibatch_problems=3)
    with pytest.raises(ValueError, match="budget.reward_evals"):       # not whole online iterations (2 × 3)
        finetune(config(world, "rwr", "small", budget={"reward_evals": 8, "grad_steps": 2}))
    with pytest.raises(ValueError, match="not the budget's 18"):        # the pairs cost 12 evaluations
        finetune(config(world, "dpo", "small", budget={"reward_evals": 18, "grad_steps": 2}))
    write_base(tmp_path / "other.pt", seed=1)
    with pytest.raises(ValueError, match="another checkpoint"):
        finetune(config(world, "dpo", "other", base=str(tmp_path / "other.pt")))
    # every shipped fine-tuning config; configs/finetune/sweep/sweep.yaml is the plan of scripts/finetune_sweep.py
    # (checked by tests/scripts/test_finetune_sweep.py), not a config of one run
    shipped = sorted(p for p in (REPO / "configs" / "finetune").rglob("*.yaml") if p.name != "sweep.yaml")
    assert len(shipped) >= 13
    for path in shipped:
        cfg = load_config(path)
        assert cfg.method in METHODS, path
    assert main(["--config", str(shipped[0]), "--set", "lr=-1"]) == 2
    trio = [load_config(REPO / "configs" / "finetune" / "equal_budget" / f"{m}.yaml") for m in METHODS]
    assert [c.method for c in trio] == list(METHODS)
    for key in ("budget", "problems", "batch_size", "group_size", "prefs", "lr", "num_steps", "expert_fm", "monitor"):
        assert all(getattr(c, key) == getattr(trio[0], key) for c in trio), key
    c = trio[0]
    assert c.problems["limit"] * c.prefs["samples"] == c.budget["reward_evals"] and c.prefs["source"] == "demo_goal"
    assert c.prefs["samples"] == c.group_size and c.budget["reward_evals"] % (c.batch_size * c.group_size) == 0
    betas = sorted(load_config(p).dpo["beta"] for p in shipped if p.parent.name == "beta_sweep")
    assert betas == [0, 1, 20, 40, 60, 80, 100]
