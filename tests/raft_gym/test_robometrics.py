"""robometrics / cuRobo YAML: exact round trip of a bundled split with our extras, the plain format (frames,
quaternion order, obstacle order), the frame constant against FK, scoring unchanged, and one-line errors."""
import numpy as np
import pytest
import torch
import yaml

from raft_gym.engine import resolve_split, score_anchors
from raft_gym.formats.robometrics import HAND_TO_RIGHT_GRIPPER, read_robometrics, write_robometrics
from raft_gym.problems import load_problems
from raft_gym.robot import JOINT_LIMITS, fk
from raft_gym.scene.primitives import Cuboid


@pytest.fixture(scope="module")
def mini():
    return load_problems(resolve_split("mini"))


def test_hand_to_right_gripper_is_the_fk_offset():
    g = torch.Generator().manual_seed(0)
    q = JOINT_LIMITS[:, 0] + torch.rand(16, 7, generator=g, dtype=torch.float64) * (JOINT_LIMITS[:, 1] - JOINT_LIMITS[:, 0])
    hand, right = fk(q, "panda_hand").numpy(), fk(q, "right_gripper").numpy()
    # 1e-7: the URDF's panda_hand_joint rpy is −0.785398, the right_gripper offset uses 3π/4 exactly
    np.testing.assert_allclose(hand @ HAND_TO_RIGHT_GRIPPER, right, atol=2e-7)


def test_round_trip_with_extras_gives_the_same_problems(mini, tmp_path):
    write_robometrics(tmp_path / "mini.yaml", mini, extras=True)
    assert read_robometrics(tmp_path / "mini.yaml") == mini


@pytest.mark.parametrize("frame", ["panda_hand", "right_gripper"])
def test_plain_format_keeps_scene_start_and_goal(mini, tmp_path, frame):
    path = write_robometrics(tmp_path / "plain.yaml", mini, goal_frame=frame)
    raw = yaml.safe_load(path.read_text())
    first = raw["tabletop_task_oriented"][0]
    assert set(first) == {"start", "goal_pose", "goal_ik", "collision_buffer_ik", "obstacles", "world_frame"}
    assert set(first["goal_pose"]) == {"position_xyz", "quaternion_wxyz"}
    expected = mini[0].goal_pose if frame == "right_gripper" else fk(torch.as_tensor(mini[0].q_goal), "panda_hand").numpy()
    np.testing.assert_allclose(first["goal_pose"]["position_xyz"], expected[:3, 3], atol=2e-3)
    back = read_robometrics(path)  # auto frame, from goal_ik
    for a, b in zip(mini, back):
        assert (a.scene_type, a.problem_type) == (b.scene_type, b.problem_type)
        assert b.info["goal_frame"] == frame and b.info["source"] == "robometrics"
        np.testing.assert_array_equal(a.q_start, b.q_start)
        np.testing.assert_allclose(a.goal_pose, b.goal_pose, atol=1e-12)
        assert [type(o) for o in a.obstacles] == [type(o) for o in b.obstacles]
        for oa, ob in zip(a.obstacles, b.obstacles):
            np.testing.assert_array_equal(oa.center, ob.center)
            np.testing.assert_allclose(oa.quat, ob.quat, atol=1e-15)
        assert isinstance(b.target_volume, Cuboid) and b.negative_volumes == []
    named = read_robometrics(path, goal_frame=frame)
    np.testing.assert_allclose(named[5].goal_pose, back[5].goal_pose, atol=1e-15)


def test_a_problem_read_from_yaml_is_scored_as_the_original(mini, tmp_path):
    """Tabletop problems keep their region (the 5 cm cube) in the plain format: identical env scores."""
    tabletop = [p for p in mini if p.scene_type == "tabletop"][:6]
    back = read_robometrics(write_robometrics(tmp_path / "t.yaml", tabletop))
    anchors = np.stack([np.linspace(p.q_start, p.q_goal, 4) for p in tabletop])
    a, b = score_anchors(tabletop, anchors), score_anchors(back, anchors)
    for key in a:
        np.testing.assert_allclose(a[key], b[key], atol=1e-9, err_msg=key)
    assert len(np.unique(a["min_clearance"])) == len(tabletop)  # six different scores, each reproduced


CUROBO_STYLE = """
cubby_neutral_goal:
- start: [0.0, -0.5, 0.0, -2.0, 0.0, 1.6, 0.8]
  goal_pose: [0.5, 0.0, 0.4, 0.0, 1.0, 0.0, 0.0]
  goal_ik: []
  collision_buffer_ik: 0.01
  obstacles:
    cuboid:
      table: {dims: [1.0, 1.0, 0.05], pose: [0.8, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]}
    cylinder:
      can: {radius: 0.04, height: 0.2, pose: [0.6, 0.2, 0.13, 1.0, 0.0, 0.0, 0.0]}
"""


def test_older_list_goal_pose_and_named_frame(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text(CUROBO_STYLE)
    with pytest.raises(ValueError, match="needs a goal_ik solution"):
        read_robometrics(path)
    (p,) = read_robometrics(path, goal_frame="right_gripper")
    np.testing.assert_allclose(p.goal_pose[:3, 3], [0.5, 0.0, 0.4])
    np.testing.assert_allclose(p.goal_pose[:3, :3], np.diag([1.0, -1.0, -1.0]), atol=1e-15)  # quaternion (w, x, y, z)
    assert [type(o).__name__ for o in p.obstacles] == ["Cuboid", "Cylinder"]
    assert p.info["collision_buffer_ik"] == 0.01 and p.seed == 0
    (h,) = read_robometrics(path, goal_frame="panda_hand")
    np.testing.assert_allclose(h.goal_pose, p.goal_pose @ HAND_TO_RIGHT_GRIPPER, atol=1e-12)


@pytest.mark.parametrize("edit, message", [
    (lambda t: t.replace("goal_pose: [0.5, 0.0, 0.4, 0.0, 1.0, 0.0, 0.0]", "goal_pose: [0.5, 0.0, 0.4, 0.0, 2.0, 0.0, 0.0]"),
     r"set 'cubby_neutral_goal', problem 0: goal_pose\[3:\] is not a unit quaternion"),
    (lambda t: t.replace("start: [0.0, -0.5, 0.0, -2.0, 0.0, 1.6, 0.8]", "start: [0.0, 1.0]"),
     r"problem 0: start must be a list of 7 finite numbers"),
    (lambda t: t.replace("  goal_pose: [0.5, 0.0, 0.4, 0.0, 1.0, 0.0, 0.0]\n", ""), r"problem 0: missing field\(s\) \['goal_pose'\]"),
    (lambda t: t.replace("dims: [1.0, 1.0, 0.05]", "dims: [1.0, 1.0]"), r"obstacles.cuboid.table.dims must be a list of 3"),
    (lambda t: t.replace("cubby_neutral_goal", "cage_panda"), r"problem set 'cage_panda': not <scene type>_<problem type>"),
    (lambda t: t + "  - [unclosed", r"not a readable YAML file"),
    (lambda t: "just: text", r"not a robometrics problem file"),
])
def test_bad_input_is_one_line_naming_problem_and_field(tmp_path, edit, message):
    path = tmp_path / "bad.yaml"
    path.write_text(edit(CUROBO_STYLE))
    with pytest.raises(ValueError, match=message) as e:
        read_robometrics(path, goal_frame="right_gripper")
    assert "\n" not in str(e.value) and str(path) in str(e.value)
