"""agents.train.pairs / rewards / prefs: the winner / loser / margin rule by hand, the scorer = the vector env's step, problems from the
shards (stored and rebuilt), a pass on 4 mini problems (rule re-checked against an independent re-scoring, stride,
resume after an interruption gives the same pairs), the planner source (IK goals reach the goal pose), and stored
pairs reloading to the same DPO loss."""
import copy
import json

import gymnasium
import numpy as np
import pytest
import torch
import yaml

from agents.objectives import DPOLoss
from agents.train.pairs import PreferencePairs, PrefsConfig, build_preferences, select_pairs
from agents.train.prefs import main
from agents.train.rewards import DatasetProblems, RewardScorer, context_indices, demo_goal_samples
from agents.data import DemoDataset
from helpers import TRAIN_TINY, write_base
from raft_gym.data import DemoRecord, write_shard
from raft_gym.engine import resolve_split
from raft_gym.problems import load_problems
from raft_gym.robot import fk

N = TRAIN_TINY.num_anchors


def mini_demos(path, count=4, store_problem=True):
    """Straight-line 'demos' q_start → q_goal of the first mini problems (scenes, starts, goals are the real ones)."""
    problems = load_problems(resolve_split("mini"))[:count]
    records = [DemoRecord.from_problem(p, p.q_start + np.linspace(0, 1, 50)[:, None] * (p.q_goal - p.q_start),
                                       expert="synthetic", planning_time=0.0, store_problem=store_problem)
               for p in problems]
    path.mkdir(parents=True, exist_ok=True)
    write_shard(path / "shard_00000.h5", records)
    return problems


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    d = tmp_path_factory.mktemp("prefs")
    model = write_base(d / "base.pt")
    problems = mini_demos(d / "demos")
    return {"dir": d, "model": model, "problems": problems, "base": str(d / "base.pt"), "data": [str(d / "demos")]}


def prefs_cfg(world, out, **kw):
    base = dict(checkpoint=world["base"], data=world["data"], out=str(world["dir"] / out), source="demo_goal",
                samples=5, margin=0.0, chunk=3, device="cpu")
    return PrefsConfig(**{**base, **kw})


def test_select_pairs_rule():
    assert select_pairs([0.02, -0.01, 0.05, 0.05, -0.01], 0.01) == [(2, 1, pytest.approx(0.06))]
    assert select_pairs([0.0, 0.004, 0.009], 0.01) == []                 # the only gap, 0.009, is below the margin
    assert select_pairs([-0.03, -0.015], 0.01)[0][:2] == (1, 0)          # all colliding: the shallowest penetration wins
    assert select_pairs([0.0, 0.01], 0.01)                               # a gap equal to the margin is kept
    assert select_pairs([0.3, 0.3], 0.0) and not select_pairs([0.3], 0.0)   # one candidate: no pair
    # several pairs: i-th best against i-th worst, disjoint, at most ⌊M/2⌋, each on the margin
    r = [0.05, -0.02, 0.03, 0.0, 0.031, -0.01]
    assert [p[:2] for p in select_pairs(r, 0.0, 3)] == [(0, 1), (4, 5), (2, 3)]
    assert [p[:2] for p in select_pairs(r, 0.035, 3)] == [(0, 1), (4, 5)]   # 0.03 vs 0.0 is below 0.035
    assert select_pairs(r, 0.0, 10) == select_pairs(r, 0.0, 3)           # 6 candidates give at most 3 pairs
    assert select_pairs(r, 0.0, 3)[:1] == select_pairs(r, 0.0, 1)        # the first pair is the paper's
    with pytest.raises(ValueError, match="finite"):
        select_pairs([0.1, float("nan")])
    assert context_indices(10, 3, 1).tolist() == [1, 4, 7] and context_indices(10, 3, 1, limit=2).tolist() == [1, 4]


def test_scorer_is_the_vector_env_step(world):
    problems = world["problems"][:3]
    rng = np.random.default_rng(0)
    actions = np.stack([p.q_start + np.linspace(0, 1, N)[:, None] * (p.q_goal - p.q_start) for p in problems])
    actions[:, 1:-1] += rng.normal(0, 0.3, (3, N - 2, 7))
    env = gymnasium.make_vec("RaftGym/FrankaPlanning-v0", num_envs=3, vectorization_mode="vector_entry_point",
                             num_anchors=N, verify="spheres")
    env.reset(seed=0, options={"problems": problems})
    _, reward, *_, info = env.step(actions.astype(np.float32))
    env.close()
    scorer = RewardScorer("spheres")
    out = scorer.score(torch.as_tensor(actions.astype(np.float32)), problems)
    assert scorer.evaluations == 3
    np.testing.assert_array_equal(out["min_clearance"].astype(np.float64), reward)
    for key in ("success", "collision", "self_collision", "joint_limit_violation", "position_error"):
        np.testing.assert_array_equal(out[key], info[key])
    with pytest.raises(ValueError, match="M = 2 problems"):
        scorer.score(actions, problems[:2])


def test_dataset_problems_stored_and_rebuilt(world, tmp_path):
    mini_demos(tmp_path / "bare", store_problem=False)
    stored = DatasetProblems(DemoDataset(world["data"], N, num_robot_points=24, num_obstacle_points=40))
    rebuilt = DatasetProblems(DemoDataset([str(tmp_path / "bare")], N, num_robot_points=24, num_obstacle_points=40))
    assert stored.get([0, 3]) == [world["problems"][0], world["problems"][3]]     # exact replay
    assert rebuilt[1].info == {"rebuilt_from_dataset_row": 1} and rebuilt[1] is rebuilt[1]   # cached
    # the rebuilt scene scores like the true one (reward = clearance vs the obstacles only)
    rng = np.random.default_rng(1)
    problems = world["problems"]
    anchors = np.stack([p.q_start + np.linspace(0, 1, N)[:, None] * (p.q_goal - p.q_start) for p in problems])
    anchors[:, 1:-1] += rng.normal(0, 0.2, (4, N - 2, 7))
    scorer = RewardScorer("spheres")
    a, b = scorer.score(anchors, stored.get(range(4))), scorer.score(anchors, rebuilt.get(range(4)))
    np.testing.assert_allclose(a["min_clearance"], b["min_clearance"], atol=1e-5)
    np.testing.assert_array_equal(a["collision"], b["collision"])
    with pytest.raises(IndexError):
        stored[4]


def test_pass_follows_the_rule_and_resumes(world):
    first = build_preferences(prefs_cfg(world, "p0"))
    t = first["totals"]
    assert (t["contexts"], t["pairs"], t["reward_evals"], len(first["chunks"])) == (4, 4, 20, 2)
    assert sum(t["regimes"].values()) == 4
    pairs = PreferencePairs(world["dir"] / "p0")
    assert pairs.index.tolist() == [0, 1, 2, 3] and pairs.reward_evals == 20
    # independent re-scoring of the stored anchors gives the stored rewards; winners start / end like the demo
    problems = DatasetProblems(DemoDataset(world["data"], N, num_robot_points=24, num_obstacle_points=40))
    scorer = RewardScorer("spheres")
    for side in ("winner", "loser"):
        r = scorer.score(getattr(pairs, side), problems.get(pairs.index))["min_clearance"]
        np.testing.assert_array_equal(r.astype(np.float64), getattr(pairs, f"{side}_reward").numpy())
    assert (pairs.winner_reward >= pairs.loser_reward).all()
    # a margin between the gaps drops exactly the pairs below it
    gaps = (pairs.winner_reward - pairs.loser_reward).numpy()
    margin = float(np.sort(gaps)[1] + np.sort(gaps)[2]) / 2
    second = build_preferences(prefs_cfg(world, "p1", margin=margin, stride=1))
    kept = PreferencePairs(world["dir"] / "p1")
    assert kept.index.tolist() == np.flatnonzero(gaps >= margin).tolist() == sorted(np.argsort(gaps)[2:].tolist())
    assert second["totals"]["dropped_small_gap"] == 2
    # interrupted pass (manifest and last chunk gone) resumes to the same pairs; other settings are refused
    (world["dir"] / "p0" / "prefs.json").unlink()
    (world["dir"] / "p0" / "chunk_00001.h5").unlink()
    build_preferences(prefs_cfg(world, "p0"))
    again = PreferencePairs(world["dir"] / "p0")
    assert torch.equal(again.winner, pairs.winner) and torch.equal(again.loser, pairs.loser)
    with pytest.raises(ValueError, match="other settings"):
        build_preferences(prefs_cfg(world, "p0", samples=4))
    # two pairs a context from the same candidates: the first of each is the one-pair pass's pair; the default
    # (one pair) leaves `pairs` out of the settings, so passes built before the option stay valid
    assert "pairs" not in first["settings"]
    with pytest.raises(ValueError, match="other settings"):
        build_preferences(prefs_cfg(world, "p0", pairs=2))
    double = build_preferences(prefs_cfg(world, "pp", pairs=2))
    two = PreferencePairs(world["dir"] / "pp")
    assert double["settings"]["pairs"] == 2 and double["totals"]["reward_evals"] == 20
    assert two.index.tolist() == [0, 0, 1, 1, 2, 2, 3, 3] and double["totals"]["dropped_small_gap"] == 0
    assert torch.equal(two.winner[::2], pairs.winner) and torch.equal(two.loser[::2], pairs.loser)
    assert (two.winner_reward[::2] >= two.winner_reward[1::2]).all()
    assert (two.loser_reward[::2] <= two.loser_reward[1::2]).all()
    strided = build_preferences(prefs_cfg(world, "p2", stride=2, offset=1, samples=2))
    assert PreferencePairs(world["dir"] / "p2").index.tolist() == [1, 3] and strided["totals"]["reward_evals"] == 4


def test_planner_source_candidates_reach_the_goal(world):
    manifest = build_preferences(prefs_cfg(world, "pl", source="planner", samples=2, num_ik=2, limit=2))
    pairs = PreferencePairs(world["dir"] / "pl")
    assert 4 <= manifest["totals"]["reward_evals"] <= 8          # 1-2 IK goals × 2 samples per context
    for i, ctx in enumerate(pairs.index.tolist()):
        p = world["problems"][ctx]
        for a in (pairs.winner[i], pairs.loser[i]):
            assert torch.equal(a[0].float(), torch.as_tensor(p.q_start, dtype=torch.float32))  # dataset q_start
            # the demo's goal pose is FK(q_goal); an IK goal reaches it
            err = fk(a[-1]).numpy()[:3, 3] - fk(torch.as_tensor(p.q_goal, dtype=torch.float32)).double().numpy()[:3, 3]
            assert np.linalg.norm(err) < 1e-3


def test_planner_contexts_without_ik_give_no_pair(world, monkeypatch):
    """A plan that found no IK goal (its candidates only loop back to q_start) is neither scored nor paired."""
    from agents.planner import NeurRAFTPlanner

    plan = NeurRAFTPlanner.plan

    def first_without_ik(self, obs, *args, **kwargs):
        results = plan(self, obs, *args, **kwargs)
        results[0].ik_found = False
        return results

    monkeypatch.setattr(NeurRAFTPlanner, "plan", first_without_ik)
    manifest = build_preferences(prefs_cfg(world, "noik", source="planner", samples=2, num_ik=2, limit=2, chunk=2))
    t = manifest["totals"]
    assert t["contexts"] == 2 and t["no_ik"] == 1 and sum(t["regimes"].values()) == 1
    assert 2 <= t["reward_evals"] <= 4 and t["pairs"] + t["dropped_small_gap"] == 1   # context 1 only
    assert PreferencePairs(world["dir"] / "noik").index.tolist() in ([], [1])


def test_stored_pairs_recompute_the_same_dpo_loss(world):
    build_preferences(prefs_cfg(world, "p0"))
    pairs = PreferencePairs(world["dir"] / "p0")
    dataset = DemoDataset(world["data"], N, num_robot_points=24, num_obstacle_points=40)
    # the candidates as sampled (chunk 0 of the pass: contexts 0-2, its generator seeds), before storage, with
    # winner / loser picked here by argmax / argmin of an independent scoring
    from agents.data import derive_seed
    td = dataset.batch(torch.arange(3), torch.Generator().manual_seed(derive_seed(0, 0, 1)))
    cands = demo_goal_samples(world["model"], td["points"], td["q_start"], td["anchors"][:, -1], 5, 2,
                              torch.Generator().manual_seed(derive_seed(0, 0, 2))).reshape(3, 5, N, 7)
    rewards = RewardScorer().score(cands.reshape(-1, N, 7), DatasetProblems(dataset).get(np.repeat(range(3), 5)))
    r = torch.as_tensor(rewards["min_clearance"]).reshape(3, 5)
    fresh_w, fresh_l = cands[torch.arange(3), r.argmax(1)], cands[torch.arange(3), r.argmin(1)]
    batch = dataset.batch(torch.arange(3), torch.Generator().manual_seed(7))

    def dpo_loss(winner, loser):
        loss = DPOLoss(copy.deepcopy(world["model"]), beta=100.0, num_mc=4, seed=3)
        with torch.no_grad():   # move the policy off the reference so the margin is not 0
            for p in loss.policy.parameters():
                p.mul_(1.01)
        return loss(batch.clone().update({"winner": winner.float(), "loser": loser.float()}))

    a, b = dpo_loss(fresh_w, fresh_l), dpo_loss(pairs.winner[:3], pairs.loser[:3])
    assert torch.equal(a["loss_dpo"], b["loss_dpo"]) and float(a["dpo"]) != pytest.approx(np.log(2))
    assert torch.equal(a["reward_margin"], b["reward_margin"])


def test_cli(world, tmp_path, capsys):
    cfg = {"base": world["base"], "data": world["data"], "run_dir": str(tmp_path / "run"), "device": "cpu",
           "prefs": {"dir": str(tmp_path / "cli"), "source": "demo_goal", "samples": 3, "margin": 0.0},
           "problems": {"stride": 2}}
    path = tmp_path / "ft.yaml"
    path.write_text(yaml.safe_dump(cfg))
    assert main(["--config", str(path), "--no-progress"]) == 0
    assert "2 pairs from 2 contexts" in capsys.readouterr().out
    assert json.loads((tmp_path / "cli" / "prefs.json").read_text())["totals"]["reward_evals"] == 6
    assert main(["--config", str(path), "--no-progress", "--set", "prefs.source=oracle"]) == 2
    assert "prefs.source" in capsys.readouterr().err
