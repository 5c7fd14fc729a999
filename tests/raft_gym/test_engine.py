"""raft_gym.engine: score_anchors is the vector env's step for the same anchors (both verify modes), the
bullet scores are MπNets' rule of the verifier itself, feasibility, argument checks, and the env sharing it."""
import numpy as np
import pytest

import raft_gym.envs.common as env_common
from raft_gym import engine
from raft_gym.engine import (INFO_DTYPES, VERIFY_MODES, ProblemBatch, SceneVerifier, feasible, resolve_split,
                             score_anchors, trajectories)
from raft_gym.envs import PlanningVectorEnv
from raft_gym.problems import sample_problem, save_problems
from raft_gym.sim import BulletVerifier

SEEDS = [("cubby", "task_oriented", 0), ("tabletop", "neutral_start", 3), ("dresser", "neutral_start", 1)]


@pytest.fixture(scope="module")
def problems():
    return [sample_problem(*args) for args in SEEDS]


def straight(problems, n=8):
    return np.stack([np.linspace(p.q_start, p.q_goal, n) for p in problems])


def test_public_names():
    assert set(engine.__all__) >= {"ProblemBatch", "SceneVerifier", "check_actions", "trajectories", "score",
                                   "VERIFY_MODES", "INFO_DTYPES", "resolve_split", "render_image", "score_anchors"}
    assert VERIFY_MODES == ("bullet", "spheres")
    assert list(INFO_DTYPES)[0] == "min_clearance" and "start_pin_error" in INFO_DTYPES
    # the env imports the engine; it does not define a second scoring
    for name in ("ProblemBatch", "score", "trajectories", "check_actions", "render_image"):
        assert not hasattr(env_common, name)


@pytest.mark.parametrize("verify", VERIFY_MODES)
def test_score_anchors_is_the_vector_env_step(problems, tmp_path, verify):
    path = tmp_path / "problems.json"
    save_problems(path, problems)
    anchors = straight(problems)
    anchors[1, 3] += 0.3                                     # a bent path, not only straight ones
    anchors[2, 0] += 0.01                                    # anchor 0 is pinned; its pin error reported
    env = PlanningVectorEnv(len(problems), split=path, verify=verify)
    env.reset(seed=0)
    _, rewards, _, _, info = env.step(anchors.astype(np.float32))
    env.close()
    scores = score_anchors(problems, anchors.astype(np.float32), verify=verify)
    assert list(scores) == list(INFO_DTYPES)
    for k, dtype in INFO_DTYPES.items():
        assert scores[k].dtype == dtype and scores[k].shape == (len(problems),)
        np.testing.assert_array_equal(scores[k], info[k], err_msg=k)
    np.testing.assert_array_equal(scores["min_clearance"].astype(np.float64), rewards)
    assert scores["start_pin_error"][2] == pytest.approx(0.01 * np.sqrt(7), rel=1e-4) and scores["start_pin_error"][0] < 1e-6


def test_bullet_scores_are_the_verifier_rule(problems):
    anchors = straight(problems)
    shared = SceneVerifier()
    try:
        scores = score_anchors(problems, anchors, verify="bullet", verifier=shared)
    finally:
        shared.close()
    np.testing.assert_array_equal(score_anchors(problems, anchors, verify="bullet")["success"], scores["success"])
    batch = ProblemBatch(len(problems), "cpu")
    for i, p in enumerate(problems):
        batch.set(i, p)
    traj, _ = trajectories(anchors, batch.tensors()["q_start"], 50)
    with BulletVerifier() as verifier:
        for b, p in enumerate(problems):
            verifier.set_scene(p.obstacles)
            rule = verifier.evaluate(traj[b].numpy(), p.goal_pose, p.target_volume, p.negative_volumes)
            for k in ("success", "collision", "self_collision", "joint_limit_violation"):
                assert scores[k][b] == rule[k], k
    np.testing.assert_array_equal(feasible(scores),
                                  ~(scores["collision"] | scores["self_collision"] | scores["joint_limit_violation"]))


def test_score_anchors_checks_its_arguments(problems):
    anchors = straight(problems)
    with pytest.raises(ValueError, match=r"anchors must have shape \(M, N, 7\) with M = 3"):
        score_anchors(problems, anchors[:2])
    with pytest.raises(ValueError, match="M = 0"):
        score_anchors([], anchors[:0])
    with pytest.raises(ValueError, match="NaN or inf"):
        score_anchors(problems, np.where(np.arange(7) == 2, np.nan, anchors))
    with pytest.raises(ValueError, match="verify must be one of"):
        score_anchors(problems, anchors, verify="meshes")
    with pytest.raises(ValueError, match="num_waypoints must be an int >= 2"):
        score_anchors(problems, anchors, num_waypoints=1)


def test_resolve_split(tmp_path):
    assert resolve_split("mini").is_file()
    with pytest.raises(ValueError, match="unknown split 'nope'"):
        resolve_split("nope")
    with pytest.raises(ValueError, match="split must be a split name or a path"):
        resolve_split(3)
