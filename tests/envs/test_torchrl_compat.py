"""Gymnasium's env checker for every RaftGym id, every make_vec mode, and TorchRL's wrappers and rollouts."""
import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode
from torchrl.envs import GymEnv, GymWrapper
from torchrl.envs.utils import check_env_specs

import raft_gym  # noqa: F401
from raft_gym.engine import INFO_DTYPES
from raft_gym.envs import ENV_ID
from raft_gym.envs.common import torchrl_info_reader

PROBLEM_SEEDS = [("cubby", "task_oriented", 0), ("tabletop", "neutral_start", 3), ("merged_cubby", "neutral_goal", 2),
                 ("cubby", "neutral_start", 1)]
RAFT_IDS = sorted(i for i in gym.registry if i.startswith("RaftGym/"))


def test_ids_registered():
    assert ENV_ID in RAFT_IDS


@pytest.mark.parametrize("env_id", RAFT_IDS)
def test_gymnasium_env_checker(env_id, problems_file):
    env = gym.make(env_id, split=problems_file, verify="spheres")
    check_env(env.unwrapped)  # spaces, seeding determinism, fresh arrays, render modes, double close
    env.close()


@pytest.mark.parametrize("mode", ["vector_entry_point", "sync", "async"])
def test_make_vec_modes_step(mode, problems_file):
    kwargs = {"vector_kwargs": {"autoreset_mode": AutoresetMode.DISABLED}}
    if mode == "async":  # torchrl makes "spawn" the default start method; forking skips re-importing torch
        kwargs["vector_kwargs"]["context"] = "fork"
    if mode == "vector_entry_point":
        kwargs = {}
    env = gym.make_vec(ENV_ID, num_envs=2, vectorization_mode=mode, split=problems_file, verify="spheres", **kwargs)
    try:
        obs, _ = env.reset(seed=0)
        assert obs in env.observation_space
        env.action_space.seed(0)
        obs, rewards, terminated, truncated, info = env.step(env.action_space.sample())
        assert terminated.all() and not truncated.any() and np.isfinite(rewards).all()
        np.testing.assert_allclose(info["min_clearance"], rewards, atol=1e-6)
        obs, _ = env.reset(options={"reset_mask": np.array([True, True])})  # gymnasium's DISABLED: reset all done
        assert obs in env.observation_space
        env.step(env.action_space.sample())
    finally:
        env.close()


def test_gym_wrapper_of_the_vector_env(problems_file, problems):
    """GymWrapper(native vector env): specs check, and a rollout of 3 one-step episodes uses exactly one reset
    per episode (sequential split order: env i of episode t sees problem (first_i + 2t) mod 4)."""
    vec = gym.make_vec(ENV_ID, num_envs=2, split=problems_file, verify="spheres")
    env = GymWrapper(vec)
    env.set_info_dict_reader(torchrl_info_reader((2,)))
    check_env_specs(env, seed=0)
    assert env.action_spec.shape == (2, 8, 7)
    start = env.reset()
    first = vec.unwrapped.problem_indices.copy()
    td = env.rollout(3, break_when_any_done=False, auto_reset=False, tensordict=start)
    assert td.batch_size == (2, 3)
    assert td["next", "terminated"].all() and not td["next", "truncated"].any()
    torch.testing.assert_close(td["next", "reward"][..., 0], td["next", "min_clearance"])
    for t in range(3):
        for i in range(2):
            expected = problems[(first[i] + 2 * t) % 4].q_start
            np.testing.assert_array_equal(td["q_start"][i, t].numpy(), expected.astype(np.float32))
    for k, dtype in INFO_DTYPES.items():
        assert td["next", k].dtype == (torch.bool if dtype is np.bool_ else torch.float32), k
    env.close()


def test_gym_env_by_id(problems_file):
    env = GymEnv(ENV_ID, split=problems_file, verify="spheres")
    env.set_info_dict_reader(torchrl_info_reader())
    check_env_specs(env, seed=0)
    td = env.rollout(3, break_when_any_done=False)
    assert td.batch_size == (3,) and td["next", "done"].all()
    assert td["action"].shape == (3, 8, 7) and td["points"].shape == (3, 6144, 4)
    assert torch.isfinite(td["next", "min_clearance"]).all()
    assert env.rollout(3)["next", "done"].shape == (1, 1)  # a one-step episode stops the default rollout
    env.close()
