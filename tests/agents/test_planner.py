"""NeurRAFT planner: candidate counts per regime, exact endpoints on IK goals reaching the pose, the 1×1 goal,
the selection rule by hand, a filter that sees only the observed points (scene in the points ≠ scene in the env),
determinism, checkpoints, and the vector env."""
import gymnasium
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from agents.models.anchor_flow import AnchorFlowModel
from agents.planner import PlannerConfig, NeurRAFTPlanner, ee_path_length, select_candidate
from helpers import planner_config, save_model
from raft_gym.geometry.clearance import config_clearance
from raft_gym.geometry.reconstruct import PointCloudGeometry, endpoint_floor, trajectory_collision
from raft_gym.geometry.spline import interpolate
from raft_gym.problems import PlanningProblem
from raft_gym.robot import JOINT_LIMITS, NEUTRAL, fk
from raft_gym.scene.pointcloud import observation_points
from raft_gym.scene.primitives import Cuboid, Primitives

N = 8
TINY = planner_config(N)


def random_model(seed: int = 0) -> AnchorFlowModel:
    """Tiny model with every weight random (a fresh DiT init has a zero output layer: x̂₁ ≡ 0)."""
    model = AnchorFlowModel(TINY)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(0.3 * torch.randn(p.shape, generator=g))
    return model.eval()


@pytest.fixture(scope="module")
def venv():
    env = gymnasium.make_vec("RaftGym/FrankaPlanning-v0", num_envs=2, vectorization_mode="vector_entry_point",
                             num_anchors=N, split="mini", verify="spheres")
    yield env
    env.close()


@pytest.fixture(scope="module")
def obs(venv):
    observation, _ = venv.reset(seed=0)
    return observation


def one(obs, b=0):
    return {k: v[b:b + 1] for k, v in obs.items()}


def pose_errors(q: np.ndarray, pose7: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position (m) and rotation angle (deg) between FK of q (G, 7) and the observed pose (xyz + wxyz)."""
    T = fk(torch.as_tensor(q, dtype=torch.float64)).numpy()
    target = Rotation.from_quat(np.r_[pose7[4:], pose7[3]].astype(np.float64))
    ang = np.degrees((Rotation.from_matrix(T[:, :3, :3]) * target.inv()).magnitude())
    return np.linalg.norm(T[:, :3, 3] - pose7[:3], axis=-1), ang


def test_candidates_per_regime_and_exact_endpoints(obs):
    model = random_model()
    counts = {}
    for regime in ("1x1", "1x3", "Kx1", "Kx3"):
        planner = NeurRAFTPlanner(model, PlannerConfig(regime=regime), seed=0)
        r = planner.plan(one(obs))[0]
        counts[regime] = (len(r.candidates), len(r.goals))
        q_start = obs["q_start"][0].astype(np.float64)
        assert r.candidates.shape[1:] == (N, 7)
        assert (r.candidates[:, 0] == q_start).all()                      # exact, not approximately
        assert (r.candidates[:, -1] == r.goals[r.goal_index]).all()
        np.testing.assert_array_equal(r.anchors, r.candidates[r.chosen])
        pos, ang = pose_errors(r.goals, obs["goal_pose"][0])
        assert r.ik_found and (pos < 1e-3).all() and (ang < 1.0).all()
        assert set(r.timings) == {"ik", "encoder", "flow", "spline", "filter"} and min(r.timings.values()) >= 0
        lo, hi = JOINT_LIMITS[:, 0].numpy(), JOINT_LIMITS[:, 1].numpy()
        assert ((r.candidates >= lo) & (r.candidates <= hi)).all()
    G = counts["Kx1"][1]
    assert G >= 2
    assert counts == {"1x1": (1, 1), "1x3": (3, 1), "Kx1": (G, G), "Kx3": (3 * G, G)}


def test_single_goal_regimes_take_the_ik_goal_nearest_q_start(obs):
    model = random_model()
    q_start = obs["q_start"][0].astype(np.float64)
    all_goals = NeurRAFTPlanner(model, PlannerConfig(regime="Kx1"), seed=3).plan(one(obs))[0].goals
    dist = np.linalg.norm(all_goals - q_start, axis=-1)
    assert (np.diff(dist) >= 0).all()
    for regime in ("1x1", "1x5"):
        r = NeurRAFTPlanner(model, PlannerConfig(regime=regime), seed=3).plan(one(obs))[0]
        np.testing.assert_array_equal(r.goals, all_goals[:1])


def test_selection_rule_by_hand():
    ee = np.array([0.9, 0.3, 0.5, 0.4, 0.2])
    depth = np.array([0.0, 0.02, 0.0, 0.01, 0.05])
    feasible = np.array([True, False, True, False, False])
    assert select_candidate(feasible, depth, ee) == 2                     # shortest feasible, not shortest overall
    none = np.zeros(5, bool)
    assert select_candidate(none, depth, ee) == 2                         # least depth (0 at 0 and 2), then ee
    violation = np.array([True, False, True, False, False])
    assert select_candidate(none, depth, ee, violation) == 3              # least depth among clean ones
    assert select_candidate(none, depth, ee, np.ones(5, bool)) == 2       # all violate: least depth overall
    assert select_candidate(np.ones(3, bool), np.full(3, np.nan), np.array([0.4, 0.2, 0.2])) == 1   # tie → index
    assert select_candidate(torch.tensor([False, True]), torch.tensor([0.1, 0.0]), torch.tensor([1.0, 2.0])) == 1
    with pytest.raises(ValueError, match="M >= 1"):
        select_candidate(np.zeros(0, bool), np.zeros(0), np.zeros(0))
    with pytest.raises(ValueError, match="NaN"):
        select_candidate(none[:2], np.array([np.nan, 0.0]), np.array([1.0, 2.0]))


def _problem(obstacles, q_start, q_goal) -> PlanningProblem:
    pose = fk(q_goal).numpy()
    return PlanningProblem("tabletop", "neutral_start", 0, obstacles, q_start.numpy(), pose,
                           Cuboid(pose[:3, 3], [0.05, 0.05, 0.05]), q_goal=q_goal.numpy())


def test_filter_sees_only_the_observed_points(venv):
    """A fresh model predicts x̂₁ = 0: every candidate runs q_start → mid-limits configuration → its IK goal.
    Scene X = scene Y + a box at the mid configuration's gripper. The planner's flags follow the points it is
    given, whatever primitives the env holds (and the env's true verdict follows the primitives)."""
    fresh = AnchorFlowModel(TINY).eval()
    q_start, q_goal = NEUTRAL.double(), NEUTRAL.double().clone()
    q_goal[0] += 1.0
    far = [Cuboid([-0.5, -0.5, 0.05], [0.05, 0.05, 0.05])]
    only_in_points = Cuboid(fk(JOINT_LIMITS.mean(1))[:3, 3].numpy(), [0.08, 0.08, 0.08])
    Y, X = _problem(far, q_start, q_goal), _problem(far + [only_in_points], q_start, q_goal)
    points = {name: observation_points(p.obstacles, p.q_start, p.goal_pose, rng=0)[None] for name, p in
              (("X", X), ("Y", Y))}
    planner = NeurRAFTPlanner(fresh, PlannerConfig(regime="Kx1", early_exit=False), seed=0)
    results = {}
    for env_problem in ("X", "Y"):
        obs, _ = venv.reset(options={"problem": X if env_problem == "X" else Y})
        for seen in ("X", "Y"):
            planner.reset(0)
            r = planner.plan({**one(obs), "points": points[seen]})[0]
            results[env_problem, seen] = r
            if seen == "X":
                _, _, _, _, info = venv.step(np.repeat(r.anchors[None], 2, 0).astype(np.float32))
                assert info["collision"][0] == (env_problem == "X")       # the truth follows the env's primitives
    for seen in ("X", "Y"):
        a, b = results["X", seen], results["Y", seen]
        np.testing.assert_array_equal(a.candidates, b.candidates)
        np.testing.assert_array_equal(a.collision, b.collision)
        np.testing.assert_array_equal(a.depth, b.depth)
        assert a.chosen == b.chosen
    rx, ry = results["Y", "X"], results["Y", "Y"]
    mid = JOINT_LIMITS.mean(1).numpy()
    assert np.allclose(rx.candidates[:, 1:-1], mid, atol=1e-6)
    assert rx.collision.all() and not rx.feasible.any() and (rx.depth > 0).all()
    assert not ry.collision.any() and ry.feasible.any()
    dense = interpolate(torch.as_tensor(rx.candidates), 50)
    truth_y = config_clearance(dense, Primitives.from_scene(Y.obstacles, torch.float64)).amin(-1)
    truth_x = config_clearance(dense, Primitives.from_scene(X.obstacles, torch.float64)).amin(-1)
    assert (truth_y >= 0).all() and (truth_x < 0).all()
    ref = trajectory_collision(PointCloudGeometry.from_observation(points["X"][0]), dense.float(), max_clearance=0.0)
    np.testing.assert_array_equal(rx.collision, ref.collides.numpy())


def test_early_exit_gives_the_same_choice(obs):
    model = random_model(1)
    for b in range(2):
        full = NeurRAFTPlanner(model, PlannerConfig(early_exit=False), seed=5).plan(one(obs, b))[0]
        fast = NeurRAFTPlanner(model, PlannerConfig(early_exit=True), seed=5).plan(one(obs, b))[0]
        np.testing.assert_array_equal(full.candidates, fast.candidates)
        assert full.checked.all() and fast.checked.sum() <= full.checked.sum()
        if full.feasible.any():
            assert fast.chosen == full.chosen
        ok = fast.checked
        np.testing.assert_array_equal(fast.collision[ok], full.collision[ok])


@pytest.mark.parametrize("radius", [0.3, None])
def test_filter_floor_is_the_endpoint_relaxation(obs, radius):
    """Every candidate's cloud verdict and depth are trajectory_collision's with endpoint_floor at the planner's
    endpoint_radius (0.3 rad: per configuration; None: one floor for the whole path), on the planner's own margin."""
    model = random_model(1)
    for b in range(2):
        cfg = PlannerConfig(early_exit=False, endpoint_radius=radius)
        plan = NeurRAFTPlanner(model, cfg, seed=5).plan(one(obs, b))[0]
        dense = interpolate(torch.as_tensor(plan.candidates), 50).float()
        geo = PointCloudGeometry.from_observation(obs["points"][b], cfg.margin)
        ref = trajectory_collision(geo, dense, max_clearance=0.0, floor=endpoint_floor(geo, dense, radius))
        np.testing.assert_array_equal(plan.collision, ref.collides.numpy())
        np.testing.assert_array_equal(plan.depth, ref.depth.double().numpy())
    assert PlannerConfig().endpoint_radius == 0.3


def test_determinism_and_seeds(obs):
    model = random_model(2)
    planner = NeurRAFTPlanner(model, PlannerConfig(regime="Kx5"), seed=7)
    a = planner.predict_action(obs)
    b = planner.predict_action(obs)
    planner.reset(7)
    np.testing.assert_array_equal(planner.predict_action(obs), a)
    assert not np.array_equal(a, b)
    other = NeurRAFTPlanner(model, PlannerConfig(regime="Kx5"), seed=8).plan(one(obs))[0]
    planner.reset(7)
    assert not np.array_equal(planner.plan(one(obs))[0].candidates, other.candidates)


def test_vector_env_and_checkpoint(venv, tmp_path):
    obs, _ = venv.reset(seed=0)
    model = random_model(3)
    path = save_model(tmp_path / "ckpt.pt", model)
    planner = NeurRAFTPlanner.from_checkpoint(path, regime="Kx1", seed=4)
    actions = planner.predict_action(obs)
    assert actions.shape == (2, N, 7) and actions.dtype == np.float32
    assert venv.single_action_space.contains(actions[0]) and venv.single_action_space.contains(actions[1])
    np.testing.assert_array_equal(actions[:, 0], obs["q_start"])
    same = NeurRAFTPlanner(model, PlannerConfig(regime="Kx1"), seed=4).predict_action(obs)
    np.testing.assert_array_equal(actions, same)
    _, reward, terminated, _, info = venv.step(actions)
    assert terminated.all() and np.isfinite(reward).all()
    assert info["start_pin_error"].max() < 1e-6          # the float32 observation of q_start


def test_ee_path_length_matches_fk():
    traj = interpolate(torch.rand(3, N, 7, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) - 0.5, 20)
    p = fk(traj)[..., :3, 3]
    ref = torch.linalg.vector_norm(p[:, 1:] - p[:, :-1], dim=-1).sum(-1)
    torch.testing.assert_close(ee_path_length(traj), ref)


def test_bad_config_and_obs(obs):
    for bad in ({"regime": "2x2"}, {"regime": "Kx0"}, {"regime": "Kx05"}, {"num_ik": 0}, {"margin": -0.1}, {"eps": 0.0},
                {"backend": "grid"}, {"early_exit": 1}, {"max_clearance": float("nan")}, {"densify": 0},
                {"endpoint_radius": 0.0}, {"endpoint_radius": -0.3}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            PlannerConfig(**bad)
    with pytest.raises(ValueError, match="unknown PlannerConfig keys"):
        PlannerConfig.from_dict({"regimen": "Kx5"})
    with pytest.raises(ValueError, match="AnchorFlowModel"):
        NeurRAFTPlanner(torch.nn.Linear(2, 2))
    planner = NeurRAFTPlanner(random_model(), seed=0)
    with pytest.raises(ValueError, match="batched"):
        planner.plan({k: v[0] for k, v in obs.items()})
    with pytest.raises(ValueError, match="goal_pose"):
        planner.plan({k: v for k, v in obs.items() if k != "goal_pose"})
    with pytest.raises(ValueError, match="finite"):
        planner.plan({**obs, "q_start": np.full_like(obs["q_start"], np.nan)})
    with pytest.raises(ValueError, match="batch sizes"):
        planner.plan({**obs, "points": obs["points"][:1]})


def test_target_points_are_ignored(obs):
    """Label-2 (target gripper) rows change neither the encoder input nor the cloud geometry."""
    model = random_model(4)
    o = one(obs)
    extra = np.concatenate([o["points"], np.c_[np.random.default_rng(0).uniform(-1, 1, (128, 3)),
                                               np.full(128, 2.0)][None].astype(np.float32)], 1)
    a = NeurRAFTPlanner(model, seed=1).plan(o)[0]
    b = NeurRAFTPlanner(model, seed=1).plan({**o, "points": extra})[0]
    np.testing.assert_array_equal(a.candidates, b.candidates)
    np.testing.assert_array_equal(a.collision, b.collision)
    assert a.chosen == b.chosen


def test_unreachable_goal_falls_back_to_no_motion(obs):
    o = one(obs)
    far = o["goal_pose"].copy()
    far[0, :3] = [2.0, 0.0, 0.5]                                             # beyond the Panda's reach
    r = NeurRAFTPlanner(random_model(), PlannerConfig(regime="Kx2"), seed=0).plan(
        {**o, "goal_pose": far})[0]
    q_start = o["q_start"][0].astype(np.float64)
    assert not r.ik_found and not r.ik_scene_free
    np.testing.assert_array_equal(r.goals, q_start[None])
    assert len(r.candidates) == 2 and (r.candidates[:, [0, -1]] == q_start).all()
