"""The cheaper expert / sampler (issue 16): what each shortcut assumes, checked against the rule, and the exactness
of the lazy IK acceptance (same answer and same generator draws as solve_ik on every pose)."""
import numpy as np
import pytest
import torch

from raft_gym.experts import GlobalExpert
from raft_gym.experts.config_checker import RIGID_SELF_PAIR, SceneAndSelfSpheres
from raft_gym.geometry.sdf import prepare_scene
from raft_gym.problems import sample_problem
from raft_gym.problems.poses import drawer_poses, tabletop_poses
from raft_gym.problems.sampling import IK_Q7_SAMPLES, IK_RETRY_Q7_SAMPLES, SceneChecker, first_candidate
from raft_gym.robot import JOINT_LIMITS, NEUTRAL, link_poses, solve_ik
from raft_gym.robot.spheres import load_self_collision_spheres
from raft_gym.scene.primitives import Cuboid, Primitives
from raft_gym.scene.scenes import generate_scene
from raft_gym.sim.verifier import BulletVerifier

LIM = JOINT_LIMITS.numpy()


@pytest.fixture(scope="module")
def verifier():
    with BulletVerifier() as v:
        yield v


def test_rigid_self_pair_is_never_a_bullet_contact(verifier):
    """link6 ↔ hand depends on q7 alone: over the whole q7 range neither bullet model reports that pair, while
    MπNets' spheres of the pair are always within 6.2 mm (so the pair alone would send every state to bullet)."""
    q = np.tile(NEUTRAL.numpy(), (1200, 1))
    q[:, 6] = np.linspace(LIM[6, 0], LIM[6, 1], len(q))
    for x in q:
        for model in ("low", "high"):
            assert set(RIGID_SELF_PAIR) not in [set(p) for p in verifier.self_contact_pairs(x, model)]
    spheres = load_self_collision_spheres()
    names = [spheres.link_names[k] for k in spheres.link_index.tolist()]
    i, j = spheres.self_pairs.unbind(1)
    rigid = torch.tensor([{names[a], names[b]} == set(RIGID_SELF_PAIR) for a, b in zip(i.tolist(), j.tolist())])
    c = spheres.centers(torch.as_tensor(q))
    gap = (c[:, i[rigid]] - c[:, j[rigid]]).norm(dim=-1) - spheres.radii[i[rigid]] - spheres.radii[j[rigid]]
    assert gap.min(1).values.max() < 0.0065


def test_band_distance_is_the_self_distance_without_the_rigid_pair():
    spheres = load_self_collision_spheres()
    prims = Primitives.from_scene(sample_problem("cubby", "task_oriented", 0).obstacles)
    model = SceneAndSelfSpheres(prepare_scene(prims, torch.float64), torch.float64, torch.device("cpu"))
    rng = np.random.default_rng(0)
    q = torch.as_tensor(LIM[:, 0] + (LIM[:, 1] - LIM[:, 0]) * rng.random((300, 7)))
    clear, gap, band = model.clearance_self_and_band(q)
    torch.testing.assert_close(gap, spheres.self_distance(q))
    assert (band >= gap).all() and (band > gap).any()
    names = [spheres.link_names[k] for k in spheres.link_index.tolist()]
    i, j = spheres.self_pairs.unbind(1)
    keep = torch.tensor([{names[a], names[b]} != set(RIGID_SELF_PAIR) for a, b in zip(i.tolist(), j.tolist())])
    c = spheres.centers(q)
    expect = ((c[:, i[keep]] - c[:, j[keep]]).norm(dim=-1) - spheres.radii[i[keep]] - spheres.radii[j[keep]]).amin(1)
    torch.testing.assert_close(band, expect)


@pytest.mark.parametrize("key", [("dresser", "task_oriented", 0), ("cubby", "neutral_goal", 1),
                                 ("tabletop", "task_oriented", 1)])
def test_hull_screen_rejects_only_low_detail_contacts(key):
    problem = sample_problem(*key)
    checker = SceneChecker(problem.obstacles)
    rng = np.random.default_rng(1)
    q = np.concatenate([LIM[:, 0] + (LIM[:, 1] - LIM[:, 0]) * rng.random((250, 7)),
                        np.clip(problem.q_goal + rng.normal(scale=0.3, size=(250, 7)), LIM[:, 0], LIM[:, 1])])
    surely = checker.surely_in_collision(q)
    flags = checker.verifier.config_flags(q)
    assert surely.sum() >= 10
    assert not (surely & ~flags.low_contact).any()
    assert checker.in_collision(torch.as_tensor(q)).numpy().tolist() == (~checker.verifier.generator_valid(q)).tolist()


def _reference_first_candidate(checker, poses, generator):
    """The sampler's IK acceptance before the lazy version: solve_ik over chunks of 8 screened poses."""
    for start in range(0, len(poses), 8):
        chunk = [k for k in range(start, min(start + 8, len(poses))) if checker.gripper_clear(poses[k:k + 1])[0]]
        if not chunk:
            continue
        res = solve_ik(torch.as_tensor(poses[chunk]), num_solutions=1,
                       collision_fn=lambda q: ~torch.as_tensor(checker.verifier.generator_valid(q.double().numpy())),
                       num_q7_samples=IK_Q7_SAMPLES, retry_q7_samples=IK_RETRY_Q7_SAMPLES, seed=generator)
        ok = np.flatnonzero(res.valid[:, 0].numpy())
        if len(ok):
            return poses[chunk[ok[0]]], res.q[ok[0], 0].double().numpy()
    return None


@pytest.mark.parametrize("scene_type,seed", [("tabletop", 3), ("dresser", 5), ("dresser", 8)])
def test_lazy_ik_acceptance_matches_solve_ik(scene_type, seed):
    """Same pose, same configuration and the same generator state afterwards (later draws depend on it)."""
    scene = generate_scene(scene_type, seed)
    rng = np.random.default_rng(seed)
    if scene_type == "tabletop":
        poses = tabletop_poses(rng, scene)[:24]
    else:
        poses = drawer_poses(rng, scene.support_volumes[scene.metadata["drawers"][0]["volume_index"]])[:24]
    checker = SceneChecker(scene.obstacles)
    # the reference pose order: a real chunk of 8 may span gripper-screened poses, so compare on the clear ones
    clear = poses[checker.gripper_clear(poses)]
    got_gen, ref_gen = torch.Generator().manual_seed(seed), torch.Generator().manual_seed(seed)
    got, ref = first_candidate(checker, clear, got_gen), _reference_first_candidate(checker, clear, ref_gen)
    assert (got is None) == (ref is None)
    if got is not None:
        np.testing.assert_array_equal(got[0], ref[0])
        np.testing.assert_array_equal(got[1], ref[1])
    assert torch.equal(got_gen.get_state(), ref_gen.get_state())


def test_kept_demos_pass_the_rule():
    """Whatever the expert returns passes MπNets' generator rule at a resolution finer than its own check."""
    with GlobalExpert(time_limit=5.0) as expert, BulletVerifier() as verifier:
        for key in [("dresser", "neutral_goal", 1), ("merged_cubby", "task_oriented", 3)]:
            problem = sample_problem(*key)
            result = expert.plan(problem, seed=1)
            assert result is not None, expert.last_result.reason
            verifier.set_scene(problem.obstacles)
            check = verifier.check_trajectory(result.trajectory, resolution=0.0025)
            assert not check.generator_violation and not check.physical_violation


def test_merged_state_checks_give_the_same_plans(monkeypatch):
    """RRT-Connect's isValid(s) && checkMotion(s, t) as one motion check with its start: the same verdicts, so the
    same raw path and trajectory as the two separate checks."""
    import raft_gym.experts.global_expert as global_expert

    problem = sample_problem("cubby", "task_oriented", 0)
    results = {}
    for merged in (False, True):
        monkeypatch.setattr(global_expert, "MERGE_STATE_CHECKS", merged)
        with GlobalExpert(time_limit=20.0) as expert:
            results[merged] = expert.solve(problem, seed=3)
        assert results[merged].success, results[merged].reason
    np.testing.assert_array_equal(results[False].raw_path, results[True].raw_path)
    np.testing.assert_array_equal(results[False].trajectory, results[True].trajectory)


@pytest.mark.parametrize("key", [("dresser", "task_oriented", 0), ("cubby", "neutral_start", 1),
                                 ("merged_cubby", "task_oriented", 2)])
def test_far_self_spheres_mean_no_high_detail_self_contact(key):
    """Where MπNets' self spheres (the rigid pair left out) are ≥ the checker's self_margin apart, the high-detail
    model reports no self contact, so the checker lets the generator's rule skip that query there: on
    configurations around the problem's start and goal (most in the checker's scene band), the verdicts with
    and without the skip are equal."""
    from raft_gym.experts.config_checker import ConfigChecker

    problem = sample_problem(*key)
    rng = np.random.default_rng(0)
    q = np.concatenate([x + rng.normal(0, 0.25, (150, 7)) for x in (problem.q_start, problem.q_goal)])
    q = np.clip(q, LIM[:, 0], LIM[:, 1])
    with BulletVerifier(problem.obstacles) as verifier:
        checker = ConfigChecker(problem.obstacles, verifier=verifier)
        _, gap, band = checker.spheres.clearance_self_and_band(torch.as_tensor(q, dtype=torch.float32))
        far = ((band >= checker.self_margin) & (gap >= 0)).numpy()
        assert far.sum() >= 100 and (~far).any()
        np.testing.assert_array_equal(checker.self_clear(q), far)
        assert not any(verifier._high_self.contacts(x)[2] for x in q[far])
        np.testing.assert_array_equal(verifier.generator_valid(q, self_clear=far), verifier.generator_valid(q))
        with pytest.raises(ValueError, match="self_clear"):
            verifier.generator_valid(q, self_clear=far[:3])
        # a margin below the measured one vouches for nothing
        assert not ConfigChecker(problem.obstacles, verifier=verifier, self_margin=0.01).self_clear(q).any()


def test_skipping_vouched_self_queries_gives_the_same_plans(monkeypatch):
    """The global expert with the checker's self_clear honoured and ignored: the same raw path and trajectory,
    with fewer high-detail self queries when honoured."""
    problem = sample_problem("dresser", "neutral_goal", 1)
    results, queries = {}, {}
    for honoured in (True, False):
        if not honoured:
            plain = BulletVerifier.generator_valid
            monkeypatch.setattr(BulletVerifier, "generator_valid", lambda self, q, self_clear=None: plain(self, q))
        with GlobalExpert(time_limit=20.0) as expert:
            world, count = expert.verifier._high_self, [0]
            contacts = world.contacts
            world.contacts = lambda q: (count.__setitem__(0, count[0] + 1), contacts(q))[1]
            results[honoured], queries[honoured] = expert.solve(problem, seed=3), count
        assert results[honoured].success, results[honoured].reason
    np.testing.assert_array_equal(results[False].raw_path, results[True].raw_path)
    np.testing.assert_array_equal(results[False].trajectory, results[True].trajectory)
    assert queries[True][0] < queries[False][0] / 2


def test_final_verification_agrees_with_the_per_term_check():
    """The expert's final check (one generator-rule pass over waypoints and interpolated configurations, vouched
    self queries skipped) accepts the expert's trajectory and rejects, with the per-term reason, the same
    trajectory moved into an obstacle and one with a joint outside its limits."""
    from raft_gym.experts.config_checker import ConfigChecker

    problem = sample_problem("cubby", "task_oriented", 0)
    with GlobalExpert(time_limit=20.0) as expert:
        result = expert.solve(problem, seed=3)
        assert result.success, result.reason
        checker = ConfigChecker(problem.obstacles, verifier=expert.verifier)
        traj = result.trajectory
        assert expert._verify(checker, traj) is None
        assert not expert.verifier.check_trajectory(traj, resolution=expert.verify_resolution).generator_violation
        mid = len(traj) // 2
        bumped = traj.copy()
        bumped[mid] = problem.q_goal + np.array([0.0, 0.6, 0.0, 0.0, 0.0, 0.0, 0.0])  # the arm into the cubby
        reason = expert._verify(checker, bumped)
        check = expert.verifier.check_trajectory(bumped, resolution=expert.verify_resolution)
        assert check.generator_violation and reason is not None and reason.startswith("verification failed")
        beyond = traj.copy()
        beyond[mid, 0] = LIM[0, 1] + 0.1
        assert "joint limit violation" in expert._verify(checker, beyond)
        # free waypoints, a segment through a box that the arm's forearm fills at NEUTRAL
        q0 = NEUTRAL.numpy()
        pose = link_poses(torch.as_tensor(q0))["panda_link5"].numpy()
        box = Cuboid(pose[:3, 3] + pose[:3, :3] @ np.array([0.0, 0.05, -0.12]), [0.15] * 3)
        lean, fold = q0.copy(), q0.copy()
        lean[1], fold[3] = 0.5, -0.5
        expert.verifier.set_scene([box])
        checker = ConfigChecker([box], verifier=expert.verifier)
        assert expert.verifier.generator_valid(np.stack([lean, fold])).all()
        assert expert._verify(checker, np.stack([lean, fold])) == "verification failed: scene collision"
