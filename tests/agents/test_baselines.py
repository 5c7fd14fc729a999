"""Reference agents: interface, anchor-0 pinning, the straight-line agent reaching the goal pose (FK vs scipy
rotation angles), privileged > straight > random on sampled problems (sphere verification), determinism, bad
input, and the evaluation script end to end."""
import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from agents.baselines import (AGENTS, ExpertAgent, PrivilegedAgent, PrivilegedIKAgent, RandomAnchorAgent,
                              StraightLineIKAgent, goal_matrices, segment_anchors, via_anchors)
from raft_gym.envs import PlanningEnv, PlanningVectorEnv
from raft_gym.problems import load_problems, sample_problems, save_problems
from raft_gym.robot import JOINT_LIMITS, fk

ROOT = Path(__file__).resolve().parents[2]
NUM = 8


@pytest.fixture(scope="module")
def problems():
    return sample_problems(NUM, seed=0)


@pytest.fixture(scope="module")
def split(problems, tmp_path_factory):
    path = tmp_path_factory.mktemp("split") / "problems.json"
    save_problems(path, problems)
    return path


@pytest.fixture(scope="module")
def env(split):
    env = PlanningVectorEnv(NUM, split=split, verify="spheres")
    yield env
    env.close()


def make(name, env, seed=0, num_anchors=8):
    cls = AGENTS[name]
    return cls(num_anchors, seed, env=env) if issubclass(cls, PrivilegedAgent) else cls(num_anchors, seed)


def test_polyline_anchors_by_hand():
    q0, g = np.zeros(7), np.full(7, 0.6)
    seg = segment_anchors(q0, g, 4)
    np.testing.assert_allclose(seg[:, 0], [0.0, 0.2, 0.4, 0.6])
    via = np.r_[0.3, np.zeros(6)]                   # L1 = 0.3, L2 = sqrt(0.09 + 6 · 0.36) = 1.5 → m = round(5/6) = 1
    a = via_anchors(q0, via, g, 6)
    np.testing.assert_allclose(a[0], q0)
    np.testing.assert_allclose(a[1], via)
    np.testing.assert_allclose(a[-1], g)
    np.testing.assert_allclose(a[3], via + 0.5 * (g - via))   # anchors 1..5 even on the second segment
    with pytest.raises(ValueError, match="num_anchors"):
        via_anchors(q0, via, g, 2)


def test_goal_matrices_match_the_problem(problems):
    pose7 = np.stack([p.goal_pose7 for p in problems]).astype(np.float32)
    got = goal_matrices(pose7).numpy()
    np.testing.assert_allclose(got, np.stack([p.goal_pose for p in problems]), atol=1e-6)
    with pytest.raises(ValueError, match="unit"):
        goal_matrices(np.zeros((1, 7)))


@pytest.mark.parametrize("name", list(AGENTS))
def test_shapes_pinning_and_action_space(env, name):
    obs, _ = env.reset(seed=0)
    actions = make(name, env).predict_action(obs)
    assert actions.shape == (NUM, 8, 7) and actions.dtype == np.float32
    assert env.action_space.contains(actions)
    np.testing.assert_array_equal(actions[:, 0], obs["q_start"])
    _, _, _, _, info = env.step(actions)
    assert (info["start_pin_error"] < 1e-6).all()
    if name not in ("privileged", "expert"):
        assert make(name, env, num_anchors=5).predict_action(obs).shape == (NUM, 5, 7)


def test_single_env_with_a_batch_axis(split, problems):
    single = PlanningEnv(split=split, verify="spheres")
    obs, _ = single.reset(seed=0)
    batched = {k: v[None] for k, v in obs.items()}
    for name in AGENTS:
        action = make(name, single).predict_action(batched)[0]
        assert single.action_space.contains(action)
    single.close()


def test_straight_line_reaches_the_goal_pose(env, problems):
    obs, _ = env.reset(seed=0)
    agent = StraightLineIKAgent(8, seed=0)
    goals, found = agent.goal_configurations(obs)
    assert found.all()  # every sampled problem has an IK solution (its q_goal)
    agent.reset(0)  # the same IK draw as goal_configurations
    anchors = agent.predict_action(obs).astype(np.float64)
    pose = fk(torch.as_tensor(anchors[:, -1])).numpy()
    target = np.stack([p.goal_pose for p in problems])
    assert np.linalg.norm(pose[:, :3, 3] - target[:, :3, 3], axis=-1).max() < 1e-3
    angles = Rotation.from_matrix(np.swapaxes(pose[:, :3, :3], 1, 2) @ target[:, :3, :3]).magnitude()
    assert np.rad2deg(angles).max() < 1.0
    # evenly spaced on the joint-space segment, inside the limits
    np.testing.assert_allclose(anchors, segment_anchors(obs["q_start"].astype(np.float64), goals, 8), atol=1e-6)
    lim = JOINT_LIMITS.numpy()
    assert ((goals >= lim[:, 0]) & (goals <= lim[:, 1])).all()
    _, _, _, _, info = env.step(anchors.astype(np.float32))
    assert info["position_error"].max() < 1e-3 and info["orientation_error"].max() < 1.0


def test_privileged_beats_straight_beats_random(env):
    """Mean reward (sphere d_min): the privileged agent maximises the true d_min over a candidate set; random
    anchors sweep the arm through the workspace and the spline overshoots the limits."""
    results = {}
    for name in AGENTS:
        obs, _ = env.reset(seed=0)
        _, rewards, _, _, info = env.step(make(name, env).predict_action(obs))
        results[name] = (rewards, info)
    mean = {name: r.mean() for name, (r, _) in results.items()}
    assert mean["privileged"] > mean["straight"] + 0.01 > mean["random"] + 0.02, mean
    success = {name: info["success"].sum() for name, (_, info) in results.items()}
    assert success["privileged"] >= success["straight"] >= success["random"] == 0, success
    rand = results["random"][1]
    violation = rand["collision"] | rand["self_collision"] | rand["joint_limit_violation"]
    assert violation.sum() >= NUM - 1 and rand["position_error"].mean() > 0.1
    for name in ("straight", "privileged"):
        info = results[name][1]
        assert not info["joint_limit_violation"].any() and info["position_error"].max() < 1e-3


def test_determinism(env):
    obs, _ = env.reset(seed=0)
    for name in set(AGENTS) - {"expert"}:  # the expert is checked on fewer problems below (it plans each one)
        a, b = make(name, env, seed=3), make(name, env, seed=3)
        first = a.predict_action(obs)
        np.testing.assert_array_equal(first, b.predict_action(obs))
        a.reset(3)
        np.testing.assert_array_equal(first, a.predict_action(obs))
    r1, r2 = RandomAnchorAgent(8, 1).predict_action(obs), RandomAnchorAgent(8, 2).predict_action(obs)
    assert not np.array_equal(r1, r2)


def test_expert_agent_follows_verified_plans(env):
    """Solved problems: anchors start at q_start, end at the expert's goal, lie in the limits; same seed, same plan."""
    obs, _ = env.reset(seed=0)
    few = {k: v[:2] for k, v in obs.items()}
    # a generous OMPL wall-clock limit: on a loaded machine the default 5 s can cut one run and not the other
    agent = ExpertAgent(8, seed=3, env=env, time_limit=60.0)
    actions = agent.predict_action(few, problems=env.problems[:2])
    again = ExpertAgent(8, seed=3, env=env, time_limit=60.0).predict_action(few, problems=env.problems[:2])
    np.testing.assert_array_equal(actions, again)
    assert agent.failures <= 2
    for problem, anchors in zip(env.problems[:2], actions):
        np.testing.assert_allclose(anchors[0], problem.q_start, atol=1e-6)
        np.testing.assert_allclose(anchors[-1], problem.q_goal, atol=1e-5)
    assert (actions >= JOINT_LIMITS[:, 0].numpy() - 1e-6).all() and (actions <= JOINT_LIMITS[:, 1].numpy() + 1e-6).all()


def test_bad_input(env, problems):
    obs, _ = env.reset(seed=0)
    agent = StraightLineIKAgent(8)
    with pytest.raises(ValueError, match="goal_pose"):
        agent.predict_action({"q_start": obs["q_start"]})
    with pytest.raises(ValueError, match="batched"):
        agent.predict_action({k: v[0] for k, v in obs.items()})
    bad = dict(obs, q_start=obs["q_start"].copy())
    bad["q_start"][0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        RandomAnchorAgent(8).predict_action(bad)
    with pytest.raises(ValueError, match="num_anchors"):
        RandomAnchorAgent(1)
    with pytest.raises(ValueError, match="true problems"):
        PrivilegedIKAgent(8).predict_action(obs)
    with pytest.raises(ValueError, match="do not match"):
        PrivilegedIKAgent(8).predict_action(obs, problems=problems[1:] + problems[:1])
    with pytest.raises(ValueError, match="differs from the env"):
        PrivilegedIKAgent(5, env=env)


def _script():
    spec = importlib.util.spec_from_file_location("evaluate_baselines", ROOT / "scripts" / "evaluate_baselines.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve the module's annotations through sys.modules
    spec.loader.exec_module(module)
    return module


def test_evaluation_script_end_to_end(tmp_path, capsys):
    script = _script()
    problems, out = tmp_path / "problems.json", tmp_path / "metrics.json"
    result = script.main(["--num-problems", "4", "--seed", "5", "--num-envs", "3", "--verify", "spheres",
                          "--save-problems", str(problems), "--json", str(out)])
    printed = capsys.readouterr().out
    data = json.loads(out.read_text())
    assert len(load_problems(problems)) == 4 and data["problems_file"] == str(problems)
    assert set(data["agents"]) == set(AGENTS)
    for name, entry in data["agents"].items():
        assert entry["table"]["groups"]["overall"]["num_problems"] == 4
        assert sorted(r["problem_index"] for r in entry["records"]) == [0, 1, 2, 3]
        assert np.isclose(entry["mean_reward"], np.mean([r["reward"] for r in entry["records"]]))
        assert f"## {name} (verify=spheres, 4 problems)" in printed
    # the saved split replays the same problems and results (the second batch of 3 is padded by wrapping around)
    again = script.main(["--split", str(problems), "--num-envs", "3", "--verify", "spheres", "--seed", "5",
                         "--agents", "straight"])
    strip = lambda recs: [{k: v for k, v in r.items() if k != "time"} for r in recs]  # noqa: E731
    assert strip(again["agents"]["straight"]["records"]) == strip(result["agents"]["straight"]["records"])
    with pytest.raises(SystemExit):
        script.main(["--agents", "oracle"])
