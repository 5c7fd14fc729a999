"""PlanningVectorEnv: batched spaces, DISABLED autoreset with reset_mask, agreement with the single env env by
env, replaying one problem, 1024 envs with bounded memory, rendering."""
import resource

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.vector import AutoresetMode

import raft_gym  # noqa: F401
from raft_gym.engine import INFO_DTYPES
from raft_gym.envs import ENV_ID, PlanningEnv, PlanningVectorEnv

PROBLEM_SEEDS = [("cubby", "task_oriented", 0), ("tabletop", "neutral_start", 3), ("merged_cubby", "neutral_goal", 2),
                 ("cubby", "neutral_start", 1), ("tabletop", "task_oriented", 1), ("dresser", "neutral_start", 1),
                 ("cubby", "neutral_goal", 4), ("tabletop", "neutral_goal", 0)]


def straight(problems, n=8):
    return np.stack([np.linspace(p.q_start, p.q_goal, n) for p in problems]).astype(np.float32)


def test_spaces_and_autoreset_mode(problems_file):
    env = PlanningVectorEnv(3, split=problems_file, verify="spheres", num_anchors=5)
    assert env.autoreset_mode is AutoresetMode.DISABLED
    assert env.metadata["autoreset_mode"] is AutoresetMode.DISABLED
    single = PlanningEnv(split=problems_file, verify="spheres", num_anchors=5)
    assert env.single_observation_space == single.observation_space
    assert env.single_action_space == single.action_space
    assert env.action_space.shape == (3, 5, 7)
    assert env.observation_space["points"].shape == (3, 6144, 4)
    obs, info = env.reset(seed=0)
    assert obs in env.observation_space and info == {}
    with pytest.raises(ValueError, match="num_envs"):
        PlanningVectorEnv(0)
    with pytest.raises(ValueError, match="device"):
        PlanningVectorEnv(2, device="tpu7")
    with pytest.raises(ValueError, match="unexpected keyword argument 'colour'"):
        PlanningVectorEnv(2, colour="red")


def test_make_vec_uses_the_native_env(problems_file):
    env = gym.make_vec(ENV_ID, num_envs=2, split=problems_file, verify="spheres")
    assert isinstance(env.unwrapped, PlanningVectorEnv)
    env.close()


@pytest.mark.parametrize("verify", ["spheres", "bullet"])
def test_matches_the_single_env(problems_file, problems, verify):
    """Every env of a batch scores exactly like a PlanningEnv on the same problem and action."""
    n = 4 if verify == "bullet" else len(problems)
    vec = PlanningVectorEnv(n, split=problems_file, verify=verify)
    vec.reset(seed=0)
    assert [p for p in vec.problems] == problems[:n] and vec.problem_indices.tolist() == list(range(n))
    rng = np.random.default_rng(0)
    actions = straight(problems[:n]) + rng.normal(0, 0.05, (n, 8, 7)).astype(np.float32)
    obs, rewards, terminated, truncated, info = vec.step(actions)
    assert terminated.all() and not truncated.any() and rewards.shape == (n,)
    assert set(info) == set(INFO_DTYPES) | {f"_{k}" for k in INFO_DTYPES}
    single = PlanningEnv(split=problems_file, verify=verify)
    for i in range(n):
        single.reset(seed=0, options={"problem_index": i})
        _, reward, _, _, ref = single.step(actions[i])
        assert rewards[i] == pytest.approx(reward, abs=1e-6), i
        for k, dtype in INFO_DTYPES.items():
            assert info[k].dtype == dtype and info[k].shape == (n,) and info[f"_{k}"].all()
            if dtype is np.bool_:
                assert info[k][i] == ref[k], (i, k)
            else:
                assert info[k][i] == pytest.approx(ref[k], rel=1e-5, abs=1e-6), (i, k)
        np.testing.assert_allclose(vec.trajectories[i], single.trajectory, atol=1e-12)


def test_reset_mask_resets_only_masked_envs(problems_file, problems):
    env = PlanningVectorEnv(4, split=problems_file, verify="spheres")
    before, _ = env.reset(seed=1)
    env.step(straight(env.problems))
    mask = np.array([True, False, True, False])
    after, info = env.reset(options={"reset_mask": mask})
    assert info == {} and env.problem_indices.tolist() == [4, 1, 5, 3]
    assert env.problems == [problems[4], problems[1], problems[5], problems[3]]
    for k in after:
        np.testing.assert_array_equal(after[k][~mask], before[k][~mask])
        assert not np.array_equal(after[k][mask], before[k][mask])
    np.testing.assert_array_equal(after["q_start"][0], problems[4].q_start.astype(np.float32))
    for bad, msg in ((np.zeros(4, bool), "at least one True"), (np.ones(3, bool), r"shape \(4,\)"),
                     (np.ones(4, np.int64), "bool array")):
        with pytest.raises(ValueError, match=msg):
            env.reset(options={"reset_mask": bad})
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"mask": mask})
    with pytest.raises(ValueError, match="int or None"):
        env.reset(seed=[1, 2, 3, 4])


def test_seeded_reset_is_deterministic(problems_file):
    a, b = (PlanningVectorEnv(3, split=problems_file, verify="spheres", problem_order="random") for _ in range(2))
    oa, _ = a.reset(seed=7)
    ob, _ = b.reset(seed=7)
    for k in oa:
        np.testing.assert_array_equal(oa[k], ob[k])
    assert a.problems == b.problems


def test_group_replay_of_one_problem(problems_file, problems):
    env = PlanningVectorEnv(4, split=problems_file, verify="spheres")
    obs, _ = env.reset(seed=0, options={"problem": problems[6]})
    assert all(p is problems[6] for p in env.problems) and (env.problem_indices == -1).all()
    assert (obs["q_start"] == obs["q_start"][0]).all()
    assert not np.array_equal(obs["points"][0], obs["points"][1])  # each env draws its own points
    env.reset(options={"problem_index": [7, 0], "reset_mask": np.array([False, True, True, False])})
    assert env.problem_indices.tolist() == [-1, 7, 0, -1]
    env.reset(options={"problems": [problems[2]] * 4})
    assert env.problems == [problems[2]] * 4
    with pytest.raises(ValueError, match="has 2 problems for 4 envs"):
        env.reset(options={"problems": problems[:2]})
    actions = np.repeat(straight(problems[2:3]), 4, axis=0)
    actions[1:, 3] += np.float32(0.1)
    _, rewards, *_ = env.step(actions)
    assert rewards[2] == rewards[3] and rewards[1] == rewards[2]
    assert np.abs(env.trajectories[0] - env.trajectories[1]).max() > 0.05


def test_bad_actions_and_recovery(problems_file):
    env = PlanningVectorEnv(2, split=problems_file, verify="spheres")
    with pytest.raises(ValueError, match="reset"):
        env.step(np.zeros((2, 8, 7), np.float32))
    env.reset(seed=0)
    good = straight(env.problems)
    bad = good.copy()
    bad[1, 4, 2] = np.nan
    for action, msg in ((bad, r"NaN or inf \(first at index \(1, 4, 2\)"), (good[0], r"shape \(2, 8, 7\)"),
                        (good.astype(np.int32), "floating")):
        with pytest.raises(ValueError, match=msg):
            env.step(action)
    _, rewards, terminated, *_ = env.step(torch.as_tensor(good))
    assert terminated.all() and np.isfinite(rewards).all()


def test_1024_envs_bounded_memory(problems_file, problems):
    """1024 envs on 8 re-used problems (tiled): one batched step; rows never mix across the chunked scoring."""
    n = 1024
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    env = PlanningVectorEnv(n, split=problems_file, verify="spheres")
    obs, _ = env.reset(seed=0)
    assert env.problem_indices.tolist() == [i % 8 for i in range(n)]
    assert obs["points"].nbytes == n * 6144 * 4 * 4  # 96 MiB: the observation buffer bound
    actions = np.tile(straight(problems), (n // 8, 1, 1))
    _, rewards, terminated, _, info = env.step(actions)
    assert terminated.all() and rewards.shape == (n,)
    np.testing.assert_array_equal(rewards.reshape(-1, 8), np.tile(rewards[:8], (n // 8, 1)))
    np.testing.assert_array_equal(info["success"].reshape(-1, 8), np.tile(info["success"][:8], (n // 8, 1)))
    grew_mib = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) / 1024
    assert grew_mib < 1024, f"peak RSS grew by {grew_mib:.0f} MiB"


def test_render(problems_file):
    env = PlanningVectorEnv(3, split=problems_file, verify="spheres", render_mode="rgb_array")
    env.reset(seed=0)
    frames = env.render()
    assert len(frames) == 3
    single = PlanningEnv(split=problems_file, verify="spheres", render_mode="rgb_array")
    single.reset(seed=0, options={"problem_index": 0})
    np.testing.assert_array_equal(frames[0], single.render())
    actions = straight(env.problems)
    env.step(actions)
    single.step(actions[0])
    first = env.render()[0]
    assert first.shape == (360, 480, 3) and first.dtype == np.uint8
    np.testing.assert_array_equal(first, single.render())
    assert PlanningVectorEnv(1, split=problems_file, verify="spheres").render() is None
    env.close()
    assert env.closed


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu(problems_file, problems):
    actions = straight(problems)
    out = []
    for device in ("cpu", "cuda"):
        env = PlanningVectorEnv(len(problems), device=device, split=problems_file, verify="spheres")
        env.reset(seed=0)
        out.append(env.step(actions))
    np.testing.assert_allclose(out[0][1], out[1][1], atol=1e-4)
    np.testing.assert_array_equal(out[0][4]["joint_limit_violation"], out[1][4]["joint_limit_violation"])


def test_rule_reward_matches_the_engine(problems_file, problems):
    """reward="rule" in the vector env: engine.reward of its info, d_min − 10 m exactly where a plan leaves the
    limits or self-collides (some anchors pushed past joint 1's limit)."""
    from raft_gym.engine import RULE_PENALTY, reward

    n = len(problems)
    vec = PlanningVectorEnv(n, split=problems_file, verify="spheres", reward="rule")
    vec.reset(seed=0)
    actions = straight(problems[:n])
    actions[::2, 3, 0] = 3.2
    _, rewards, *_, info = vec.step(actions)
    bad = info["joint_limit_violation"] | info["self_collision"]
    assert bad[::2].all()
    np.testing.assert_allclose(rewards, reward(info, "rule"))
    np.testing.assert_allclose(rewards, info["min_clearance"].astype(np.float64) - RULE_PENALTY * bad)
