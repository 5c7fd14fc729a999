"""PlanningEnv: registration, kwargs, spaces, seeding, the step's scoring against hand-worked problems and the
pybullet verifier, bad actions, rendering."""
import gymnasium as gym
import numpy as np
import pytest
import torch

import raft_gym  # noqa: F401  (registers the id)
from raft_gym.engine import INFO_DTYPES, resolve_split
from raft_gym.envs import ENV_ID, PlanningEnv
from raft_gym.geometry.clearance import min_clearance
from raft_gym.geometry.spline import interpolate
from raft_gym.problems import PlanningProblem, matrix_to_quat, sample_problem
from raft_gym.robot import JOINT_LIMITS, NEUTRAL, RobotPointSampler, fk
from raft_gym.scene.primitives import Cuboid
from raft_gym.sim import BulletVerifier
from raft_gym.scene.camera import NoiseModel
from raft_gym.sim.render import default_camera, render_rgb, render_trajectory

# cheap problems covering the four families and three problem types (≈ 1.5 s to sample)
PROBLEM_SEEDS = [("tabletop", "neutral_goal", 0), ("tabletop", "neutral_start", 3), ("cubby", "task_oriented", 0),
                 ("cubby", "neutral_start", 1), ("merged_cubby", "neutral_goal", 2), ("tabletop", "task_oriented", 1),
                 ("dresser", "neutral_start", 1), ("cubby", "neutral_goal", 4)]


def make(problems_file, **kw):
    kw.setdefault("verify", "spheres")
    return PlanningEnv(split=problems_file, **kw)


def straight(problem, n=8):
    return np.linspace(problem.q_start, problem.q_goal, n).astype(np.float32)


def free_space_problem(q_goal, goal_pose=None, target_volume=None, negative_volumes=()):
    """A hand-made problem: one small box far behind the robot, start NEUTRAL, goal fk(q_goal)."""
    pose = fk(torch.as_tensor(q_goal)).numpy() if goal_pose is None else goal_pose
    if target_volume is None:
        target_volume = Cuboid(pose[:3, 3], [0.05] * 3, matrix_to_quat(pose[:3, :3]))
    return PlanningProblem(scene_type="tabletop", problem_type="neutral_goal", seed=0,
                           obstacles=[Cuboid([-1.2, 0.0, 0.1], [0.1, 0.1, 0.1])], q_start=NEUTRAL.numpy(),
                           goal_pose=pose, target_volume=target_volume, negative_volumes=list(negative_volumes),
                           q_goal=np.asarray(q_goal, dtype=np.float64))


Q_NEAR = NEUTRAL.numpy() + np.array([0.3, 0.2, -0.1, 0.3, 0.0, 0.1, 0.2])


# ---------------------------------------------------------------------------------------------- registration, kwargs
def test_registration():
    spec = gym.spec(ENV_ID)
    assert spec.entry_point == "raft_gym.envs.planning_env:PlanningEnv"
    assert spec.vector_entry_point == "raft_gym.envs.vector_env:PlanningVectorEnv"
    assert spec.max_episode_steps is None


def test_unknown_kwargs_and_values_list_valid_ones(problems_file):
    with pytest.raises(ValueError, match=r"unexpected keyword argument 'colour'.*valid kwargs: \['scene'"):
        PlanningEnv(colour="red")
    bad = {"scene": ("kitchen", "tabletop"), "problem_type": ("easy", "neutral_goal"),
           "problem_order": ("shuffled", "random"), "verify": ("fcl", "spheres"), "observation": ("rgb", "partial"),
           "render_mode": ("human", "rgb_array")}
    for kwarg, (value, valid) in bad.items():
        with pytest.raises(ValueError, match=rf"{kwarg} must be one of .*'{valid}'.*got '{value}'"):
            PlanningEnv(**{kwarg: value})
    for kwarg, value in (("num_anchors", 1), ("num_waypoints", 2.5), ("num_anchors", True)):
        with pytest.raises(ValueError, match=kwarg):
            PlanningEnv(**{kwarg: value})
    with pytest.raises(ValueError, match="target_points"):
        PlanningEnv(target_points="yes")
    with pytest.raises(ValueError, match="needs observation='partial'"):
        PlanningEnv(noise=NoiseModel())
    with pytest.raises(ValueError, match="NoiseModel"):
        PlanningEnv(observation="partial", noise=0.1)
    with pytest.raises(ValueError, match="no_such_split"):
        PlanningEnv(split="no_such_split")


def test_resolve_split(problems_file):
    assert resolve_split(problems_file) == problems_file
    assert resolve_split(str(problems_file)) == problems_file
    msg = r"^unknown split 'x'; bundled splits: \[.*\]; or pass a path to a problems file$"
    with pytest.raises(ValueError, match=msg):
        resolve_split("x")


def test_split_filter(problems_file, problems):
    env = make(problems_file, scene="cubby", problem_type="mixed")
    assert [p.scene_type for p in env.split_problems] == ["cubby"] * 3
    assert env.split_problems == [p for p in problems if p.scene_type == "cubby"]
    with pytest.raises(ValueError, match="has none with scene='dresser' and problem_type='task_oriented'"):
        make(problems_file, scene="dresser", problem_type="task_oriented")



@pytest.mark.parametrize("fmt", ["robometrics-extras", "mpinets-pickle"])
def test_problems_files_of_other_formats(problems_file, problems, tmp_path, fmt):
    """`problems=` (or `split=`) takes any format of raft_gym.formats, detected by content."""
    from raft_gym.formats import write_problem_file

    other = write_problem_file(tmp_path / "problems.other", problems, fmt)
    env = PlanningEnv(problems=other, verify="spheres")
    assert len(env.split_problems) == len(problems)
    if fmt == "robometrics-extras":
        assert env.split_problems == problems and make(other).split_problems == problems
    obs, _ = env.reset(seed=0)
    np.testing.assert_allclose(obs["q_start"], problems[0].q_start.astype(np.float32))
    with pytest.raises(ValueError, match="give split .* or problems .*, not both"):
        PlanningEnv(split=problems_file, problems=other)
    with pytest.raises(ValueError, match="problems must be a problems file"):
        PlanningEnv(problems="mini")


# ---------------------------------------------------------------------------------------------- spaces, reset
def test_spaces_and_observation(problems_file, problems):
    env = make(problems_file)
    obs, info = env.reset(seed=0)
    assert info == {}
    assert env.action_space.shape == (8, 7) and env.action_space.dtype == np.float32
    np.testing.assert_array_equal(env.action_space.low[3], JOINT_LIMITS[:, 0].float().numpy())
    np.testing.assert_array_equal(env.action_space.high[5], JOINT_LIMITS[:, 1].float().numpy())
    for key, space in env.observation_space.spaces.items():
        assert space.dtype == np.float32 and np.isfinite(space.low).all() and np.isfinite(space.high).all(), key
        assert obs[key].dtype == np.float32
    assert obs in env.observation_space
    p = env.problem
    assert p == problems[0]
    np.testing.assert_array_equal(obs["q_start"], p.q_start.astype(np.float32))
    np.testing.assert_allclose(obs["goal_pose"][:3], p.goal_pose[:3, 3], atol=1e-6)
    quat = obs["goal_pose"][3:].astype(np.float64)
    assert abs(np.linalg.norm(quat) - 1) < 1e-6 and quat[0] >= 0
    labels = obs["points"][:, 3]
    assert obs["points"].shape == (6144, 4)
    assert (labels[:2048] == 0).all() and (labels[2048:] == 1).all()
    # obstacle points lie on the obstacle surfaces
    from raft_gym.geometry.sdf import scene_sdf
    d = scene_sdf(torch.as_tensor(obs["points"][2048:, :3]).double(), p.primitives(torch.float64))
    assert d.abs().max() < 1e-5


def test_target_points(problems_file):
    env = make(problems_file, target_points=True)
    obs, _ = env.reset(seed=1)
    assert obs["points"].shape == (6272, 4) and obs in env.observation_space
    target = obs["points"][obs["points"][:, 3] == 2, :3]
    assert len(target) == 128
    # each is a point of the gripper cloud posed at the goal
    cloud = RobotPointSampler().gripper_points(torch.as_tensor(env.problem.goal_pose), None).numpy()
    assert np.linalg.norm(target[:, None] - cloud[None], axis=-1).min(1).max() < 1e-5


def test_reset_determinism_and_order(problems_file, problems):
    env = make(problems_file)
    a, _ = env.reset(seed=3)
    b, _ = env.reset(seed=3)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    assert env.problem_index == 0
    c, _ = env.reset(seed=4)
    assert env.problem_index == 0 and not np.array_equal(a["points"], c["points"])  # points redrawn
    seen = []
    for _ in range(9):
        env.reset()
        seen.append(env.problem_index)
    assert seen == [1, 2, 3, 4, 5, 6, 7, 0, 1]
    env.reset(options={"problem_index": 5})
    assert env.problem == problems[5] and env.problem_index == 5
    custom = free_space_problem(Q_NEAR)
    obs, _ = env.reset(options={"problem": custom})
    assert env.problem is custom and env.problem_index == -1
    np.testing.assert_array_equal(obs["q_start"], custom.q_start.astype(np.float32))
    rnd = make(problems_file, problem_order="random")
    draws = []
    for repeat in range(2):
        for s in range(12):
            rnd.reset(seed=s)
            draws.append(rnd.problem_index)
    assert len(set(draws)) > 3 and draws[:12] == draws[12:]


def test_reset_option_errors(problems_file):
    env = make(problems_file)
    for options, msg in (({"problem_index": 8}, "out of range"), ({"problem_index": -1}, "problem_index"),
                         ({"problem": "cubby"}, "PlanningProblem"), ({"seed": 1}, "options may hold"),
                         ({"problem": None, "problem_index": 0}, "options may name one of")):
        with pytest.raises(ValueError, match=msg):
            env.reset(options=options)
    out_of_limits = free_space_problem(Q_NEAR)
    out_of_limits.q_start = out_of_limits.q_start + np.array([0, 0, 0, 0, 0, 0, 5.0])
    with pytest.raises(ValueError, match="outside the joint limits"):
        env.reset(options={"problem": out_of_limits})
    with pytest.raises(ValueError, match="needs an env made with a split"):
        PlanningEnv(verify="spheres").reset(options={"problem_index": 0})


def test_procedural_problems_come_from_the_sampler():
    env = PlanningEnv(scene="cubby", problem_type="task_oriented", verify="spheres")
    env.reset(seed=11)
    p = env.problem
    assert (p.scene_type, p.problem_type) == ("cubby", "task_oriented") and env.split_problems is None
    assert p == sample_problem("cubby", "task_oriented", p.seed)
    env.reset(seed=11)
    assert env.problem == p


def test_returned_arrays_are_fresh_copies(problems_file):
    env = make(problems_file)
    obs, _ = env.reset(seed=0)
    kept = {k: v.copy() for k, v in obs.items()}
    for v in obs.values():
        v[...] = 0
    obs2, *_ = env.step(straight(env.problem))
    for k in obs2:
        np.testing.assert_array_equal(obs2[k], kept[k])  # the step returns the same problem's observation
        assert not np.shares_memory(obs2[k], obs[k])


# ---------------------------------------------------------------------------------------------- step
def test_step_pins_anchor_zero_and_rewards_clearance(problems_file, problems):
    env = make(problems_file)
    env.reset(seed=0, options={"problem_index": 2})
    p = env.problem
    action = straight(p)
    action[0] += np.array([0.3, 0, 0, 0.4, 0, 0, 0], np.float32)
    obs, reward, terminated, truncated, info = env.step(action)
    assert terminated is True and truncated is False
    assert set(info) == set(INFO_DTYPES)
    for k, dtype in INFO_DTYPES.items():
        assert isinstance(info[k], np.generic) and info[k].dtype == dtype, k
    assert info["start_pin_error"] == pytest.approx(0.5, abs=1e-6)
    pinned = torch.as_tensor(action, dtype=torch.float64)
    pinned[0] = torch.as_tensor(p.q_start)
    traj = interpolate(pinned, 50)
    np.testing.assert_allclose(env.unwrapped.trajectory, traj.numpy(), atol=1e-12)
    np.testing.assert_array_equal(env.trajectory[0], p.q_start)
    expected = float(min_clearance(traj[None].float(), p.primitives())[0])
    assert reward == pytest.approx(expected, abs=1e-6) and reward == info["min_clearance"]
    assert bool(info["collision"]) == (reward < 0)


def test_hand_worked_success_rule():
    """Free space, straight line NEUTRAL → q_goal: the MπNets rule decided by each term alone, both verifiers."""
    pose = fk(torch.as_tensor(Q_NEAR)).numpy()
    rot20 = pose.copy()
    c, s = np.cos(np.radians(20)), np.sin(np.radians(20))
    rot20[:3, :3] = pose[:3, :3] @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    moved = pose.copy()
    moved[:3, 3] += [0.0, 0.0, 0.03]
    cases = {  # name: (problem, success, robometrics, position error, orientation error, in target, in negative)
        "exact": (free_space_problem(Q_NEAR), True, True, 0.0, 0.0, True, False),
        "rotated 20°": (free_space_problem(Q_NEAR, goal_pose=rot20), False, True, 0.0, 20.0, True, False),
        "3 cm off": (free_space_problem(Q_NEAR, goal_pose=moved), False, False, 0.03, 0.0, False, False),
        "outside target volume": (free_space_problem(Q_NEAR, target_volume=Cuboid(pose[:3, 3] + 0.1, [0.02] * 3)),
                                  False, True, 0.0, 0.0, False, False),
        "inside negative volume": (free_space_problem(Q_NEAR, goal_pose=moved, negative_volumes=[
            Cuboid(pose[:3, 3], [0.04] * 3)]), False, False, 0.03, 0.0, False, True),
        "negative volume holding the target": (free_space_problem(Q_NEAR, negative_volumes=[
            Cuboid(pose[:3, 3], [0.2] * 3)]), True, True, 0.0, 0.0, True, False),
    }
    for verify in ("spheres", "bullet"):
        env = PlanningEnv(split=None, verify=verify)
        for name, (problem, success, robo, pos, ori, in_t, in_n) in cases.items():
            env.reset(seed=0, options={"problem": problem})
            _, reward, *_, info = env.step(straight(problem))
            where = f"{verify}: {name}"
            assert reward > 0.3 and not info["collision"] and not info["self_collision"], where
            assert not info["joint_limit_violation"], where
            assert info["success"] == success and info["success_robometrics"] == robo, where
            assert info["position_error"] == pytest.approx(pos, abs=2e-5), where
            assert info["orientation_error"] == pytest.approx(ori, abs=2e-3), where
            assert info["in_target_volume"] == in_t and info["in_negative_volume"] == in_n, where
            ee = fk(torch.as_tensor(env.trajectory))[:, :3, 3].numpy()
            assert info["ee_path_length"] == pytest.approx(np.linalg.norm(np.diff(ee, axis=0), axis=1).sum(), rel=1e-5)
        env.close()


def test_out_of_limit_anchors_are_flagged_not_errors():
    problem = free_space_problem(Q_NEAR)
    for verify in ("spheres", "bullet"):
        env = PlanningEnv(verify=verify)
        env.reset(seed=0, options={"problem": problem})
        action = straight(problem)
        action[3, 0] = 3.2  # beyond the 2.8973 limit of joint 1
        assert action not in env.action_space
        *_, info = env.step(action)
        assert info["joint_limit_violation"] and not info["success"] and not info["success_robometrics"], verify


def test_rule_reward_ranks_a_limit_violation_below_every_valid_plan():
    """reward="rule": d_min for a plan that keeps the limits and has no self collision, d_min − 10 m otherwise;
    reward="clearance" (the default) is d_min either way; info is the same in both modes."""
    from raft_gym.engine import RULE_PENALTY

    problem = free_space_problem(Q_NEAR)
    bad = straight(problem)
    bad[3, 0] = 3.2
    out = {}
    for mode in ("clearance", "rule"):
        env = PlanningEnv(verify="spheres", reward=mode)
        for name, action in (("valid", straight(problem)), ("limits", bad)):
            env.reset(seed=0, options={"problem": problem})
            _, reward, *_, info = env.step(action)
            out[mode, name] = (reward, info)
    for name in ("valid", "limits"):
        assert out["clearance", name][0] == pytest.approx(float(out["clearance", name][1]["min_clearance"]))
    assert out["rule", "valid"][0] == out["clearance", "valid"][0]
    assert out["rule", "limits"][1]["joint_limit_violation"]
    assert out["rule", "limits"][0] == pytest.approx(out["clearance", "limits"][0] - RULE_PENALTY)
    assert out["rule", "limits"][0] < out["rule", "valid"][0]
    with pytest.raises(ValueError, match=r"reward must be one of \['clearance', 'rule'\]"):
        PlanningEnv(reward="shaped")


def test_sphere_model_is_conservative_against_bullet(problems_file, problems):
    """Straight-line plans on sampled problems and random plans: a pybullet collision implies a sphere-model
    collision; FK-derived scores agree between the two verifiers."""
    spheres, bullet = make(problems_file), make(problems_file, verify="bullet")
    bullet.action_space.seed(0)
    for i, p in enumerate(problems):
        for action in (straight(p), bullet.action_space.sample() * 0.5 + straight(p) * 0.5):
            infos = []
            for env in (spheres, bullet):
                env.reset(seed=i, options={"problem_index": i})
                infos.append(env.step(action)[-1])
            s, b = infos
            assert s["min_clearance"] == b["min_clearance"]
            if b["collision"]:
                assert s["collision"], (i, float(s["min_clearance"]))
            for k in ("position_error", "orientation_error", "ee_path_length"):
                assert s[k] == pytest.approx(b[k], rel=1e-4, abs=1e-4), (i, k)
            for k in ("in_target_volume", "in_negative_volume", "joint_limit_violation"):
                assert s[k] == b[k], (i, k)


def test_self_collision_flag_matches_bullet():
    """A configuration deep in pybullet self collision (it and its ±0.05 rad neighbours on every joint collide;
    seeded search) → flagged by both verifiers."""
    rng = np.random.default_rng(0)
    lim = JOINT_LIMITS.numpy()
    with BulletVerifier() as v:
        for q in rng.uniform(lim[:, 0], lim[:, 1], (400, 7)):
            nearby = q + np.concatenate([np.eye(7), -np.eye(7)]) * 0.05
            if v.self_collision(q) and all(v.self_collision(x) for x in nearby):
                break
        else:
            pytest.fail("no deeply self-colliding configuration in 400 draws")
    problem = free_space_problem(Q_NEAR)
    for verify in ("spheres", "bullet"):
        env = PlanningEnv(verify=verify)
        env.reset(seed=0, options={"problem": problem})
        action = np.tile(q.astype(np.float32), (8, 1))
        *_, info = env.step(action)
        assert info["self_collision"] and not info["success"], verify


@pytest.mark.parametrize("action, msg", [
    (np.full((8, 7), np.nan, np.float32), "NaN or inf"),
    (np.where(np.eye(8, 7, dtype=bool), np.inf, 0.0).astype(np.float32), r"NaN or inf \(first at index \(0, 0\)"),
    (np.zeros((7, 8), np.float32), r"shape \(8, 7\)"),
    (np.zeros((8, 7), np.int64), "floating"),
    (np.zeros(56, np.float32), "shape"),
    ("anchors", "floating"),
    ([[0.0] * 7] * 7 + [[0.0] * 6], "not an array"),
])
def test_bad_actions_raise_and_env_keeps_working(problems_file, action, msg):
    env = make(problems_file)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=msg):
        env.step(action)
    _, reward, terminated, *_ = env.step(straight(env.problem))
    assert terminated and np.isfinite(reward)


def test_step_before_reset():
    with pytest.raises(ValueError, match="reset"):
        PlanningEnv(verify="spheres").step(np.zeros((8, 7), np.float32))


def test_num_anchors_and_waypoints(problems_file):
    env = make(problems_file, num_anchors=4, num_waypoints=20)
    env.reset(seed=0)
    assert env.action_space.shape == (4, 7)
    env.step(straight(env.problem, 4))
    assert env.trajectory.shape == (20, 7)


def test_bullet_end_to_end_matches_the_verifier(problems_file, problems):
    env = gym.make(ENV_ID, split=problems_file)  # verify="bullet" is the default
    env.reset(seed=0, options={"problem_index": 3})
    *_, info = env.step(straight(problems[3]))
    with BulletVerifier(problems[3].obstacles) as v:
        ref = v.evaluate(env.unwrapped.trajectory, problems[3].goal_pose, problems[3].target_volume,
                         problems[3].negative_volumes)
    for k, dtype in INFO_DTYPES.items():
        if k in ("min_clearance", "start_pin_error"):
            continue
        if dtype is np.bool_:
            assert info[k] == ref[k], k
        else:
            assert info[k] == pytest.approx(ref[k], rel=1e-6), k
    env.close()
    env.close()


# ---------------------------------------------------------------------------------------------- partial view, render
def test_partial_observation(problems_file):
    from raft_gym.geometry.sdf import scene_sdf
    env = make(problems_file, observation="partial")
    obs, _ = env.reset(seed=0, options={"problem_index": 2})
    assert obs in env.observation_space
    pts = obs["points"][obs["points"][:, 3] == 1, :3]
    assert len(pts) == 4096
    d = scene_sdf(torch.as_tensor(pts).double(), env.problem.primitives(torch.float64))
    assert d.abs().max() < 2e-3  # depth-buffer quantisation only
    noisy = make(problems_file, observation="partial", noise=NoiseModel(depth_sigma=0.01))
    obs_n, _ = noisy.reset(seed=0, options={"problem_index": 2})
    d = scene_sdf(torch.as_tensor(obs_n["points"][2048:, :3]).double(), env.problem.primitives(torch.float64))
    assert 0.003 < d.abs().median() < 0.02


def test_render(problems_file, problems):
    env = gym.make(ENV_ID, split=problems_file, verify="spheres", render_mode="rgb_array")
    env.reset(seed=0, options={"problem_index": 2})
    camera = default_camera(problems[2].scene_type)
    with BulletVerifier(problems[2].obstacles) as v:
        start = env.render()
        assert start.shape == (360, 480, 3) and start.dtype == np.uint8
        np.testing.assert_array_equal(start, render_rgb(v, problems[2].q_start, camera,
                                                        target_pose=problems[2].goal_pose))
        env.step(straight(problems[2]))
        overlay = env.render()
        np.testing.assert_array_equal(overlay, render_trajectory(v, env.unwrapped.trajectory, camera, mode="overlay",
                                                                 target_pose=problems[2].goal_pose))
    assert not np.array_equal(start, overlay)
    quiet = make(problems_file)
    quiet.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert quiet.render() is None

