"""Colour rendering: image shape / content vs the segmentation mask, filmstrip tiles, overlay compositing by
hand, the target marker at its pinhole projection, PNG round trip, and no side effects on the verifier."""
import numpy as np
import pybullet as p
import pytest
import torch
from PIL import Image

from raft_gym.robot import NEUTRAL, fk
from raft_gym.scene import Cuboid
from raft_gym.scene.scenes import SCENE_TYPES, generate_scene
from raft_gym.sim import BulletVerifier
from raft_gym.scene.camera import CameraConfig, render_depth
from raft_gym.sim.render import (
    GHOST_ALPHA, OBSTACLE_COLORS, ROBOT_COLOR, TARGET_AXIS_LENGTH, default_camera, render_rgb, render_trajectory,
    save_png,
)

Q0 = np.asarray(NEUTRAL, dtype=np.float64)
Q1 = Q0 + np.array([0.7, 0.35, 0.0, 0.45, 0.0, -0.3, 0.4])
SMALL = default_camera("tabletop", width=200, height=150)


@pytest.fixture(scope="module")
def verifier():
    with BulletVerifier(generate_scene("tabletop", 3).obstacles) as v:
        yield v


def _seg_depth(verifier, q, camera):
    """Independent segmentation / depth of the scene at q, by the depth camera module."""
    p.resetJointStatesMultiDof(verifier.robot_id, list(range(7)), [[x] for x in q], physicsClientId=verifier.client_id)
    depth, seg = render_depth(verifier.client_id, camera)
    return seg, depth


def _chroma(pixels):
    pixels = pixels.astype(np.float64)
    bright = pixels.sum(1) > 200  # the Panda's black joint rings and deep shade carry no hue
    return np.median(pixels[bright] / pixels[bright].sum(1, keepdims=True), axis=0)


def test_shape_dtype_and_colours_follow_segmentation(verifier):
    cam = default_camera("tabletop")
    img = render_rgb(verifier, Q0, cam)
    assert img.shape == (360, 480, 3) and img.dtype == np.uint8
    seg, _ = _seg_depth(verifier, Q0, cam)
    robot = seg == verifier.robot_id
    assert robot.sum() > 2000, "the robot is barely visible in the default view"
    want = np.asarray(ROBOT_COLOR) / sum(ROBOT_COLOR)
    np.testing.assert_allclose(_chroma(img[robot]), want, atol=0.04)
    seen = 0
    for i, body in enumerate(verifier.body_ids):
        mask = seg == body
        if mask.sum() < 200:
            continue
        seen += 1
        color = np.asarray(OBSTACLE_COLORS[i % len(OBSTACLE_COLORS)])
        np.testing.assert_allclose(_chroma(img[mask]), color / color.sum(), atol=0.04)
        assert np.abs(_chroma(img[mask]) - want).max() > 0.2, "obstacle coloured like the robot"
    assert seen >= 3
    empty = seg < 0
    assert (img[empty].astype(int).sum(1) > 550).all(), "floor / sky should be light"
    assert len(np.unique(img[empty], axis=0)) > 2, "floor checkerboard missing"


def test_moving_the_robot_changes_only_what_the_masks_change(verifier):
    a, b = render_rgb(verifier, Q0, SMALL), render_rgb(verifier, torch.tensor(Q1), SMALL)
    seg_a, _ = _seg_depth(verifier, Q0, SMALL)
    seg_b, _ = _seg_depth(verifier, Q1, SMALL)
    robot_anywhere = (seg_a == verifier.robot_id) | (seg_b == verifier.robot_id)
    changed = (a != b).any(-1)
    assert changed.sum() > 300
    # without shadows, pixels the robot covers in neither frame do not change
    assert not changed[~robot_anywhere].any()
    assert render_rgb(verifier, Q0, SMALL).tobytes() == a.tobytes(), "rendering is not deterministic"


def test_rendering_leaves_collision_answers_and_arm_state_unchanged():
    gripper = fk(torch.tensor(Q0)).numpy()[:3, 3]
    q_free = Q0 + np.array([1.6, 0, 0, 0, 0, 0, 0])
    with BulletVerifier([Cuboid(gripper, [0.1, 0.1, 0.1])]) as v:
        before = (v.scene_collision(Q0), v.scene_collision(q_free), v.collision_depth(Q0), v.min_clearance(q_free))
        assert before[0] and not before[1] and before[3] > 0
        p.resetJointStatesMultiDof(v.robot_id, list(range(7)), [[x] for x in q_free], physicsClientId=v.client_id)
        render_rgb(v, Q0, SMALL, target_pose=fk(torch.tensor(Q1)).numpy(), shadow=True)
        render_trajectory(v, np.stack([q_free, Q0, Q1]), SMALL, num_frames=3, mode="overlay")
        arm = [s[0] for s in p.getJointStates(v.robot_id, list(range(7)), physicsClientId=v.client_id)]
        np.testing.assert_allclose(arm, q_free, atol=1e-12)
        after = (v.scene_collision(Q0), v.scene_collision(q_free), v.collision_depth(Q0), v.min_clearance(q_free))
        assert after == before


def test_filmstrip_tiles_are_the_evenly_spaced_frames(verifier):
    traj = np.linspace(Q0, Q1, 9)
    strip = render_trajectory(verifier, traj, SMALL, num_frames=5)
    W = SMALL.width
    assert strip.shape == (SMALL.height, 5 * W, 3) and strip.dtype == np.uint8
    for k, h in enumerate([0, 2, 4, 6, 8]):  # evenly spaced, first and last included
        np.testing.assert_array_equal(strip[:, k * W:(k + 1) * W], render_rgb(verifier, traj[h], SMALL))
    single = render_trajectory(verifier, traj, SMALL, num_frames=1)
    np.testing.assert_array_equal(single, render_rgb(verifier, traj[-1], SMALL))


def test_overlay_composites_earlier_robots_over_the_last_frame(verifier):
    traj = np.linspace(Q0, Q1, 7)
    picks = [0, 3, 6]
    over = render_trajectory(verifier, traj, SMALL, num_frames=3, mode="overlay")
    last = render_rgb(verifier, traj[6], SMALL)
    assert over.shape == last.shape and over.dtype == np.uint8
    _, last_depth = _seg_depth(verifier, traj[6], SMALL)
    ghosts = []
    for h in picks[:-1]:
        seg, depth = _seg_depth(verifier, traj[h], SMALL)
        ghosts.append((seg == verifier.robot_id) & (depth < last_depth))
    covered = ghosts[0] | ghosts[1]
    assert covered.sum() > 100
    np.testing.assert_array_equal(over[~covered], last[~covered])
    # a pixel under exactly one ghost is (1 − α) · last + α · that frame, α fainter for the earlier frame
    for i, (h, alpha) in enumerate(zip(picks[:-1], GHOST_ALPHA)):
        only = ghosts[i] & ~ghosts[1 - i]
        assert only.sum() > 20
        frame = render_rgb(verifier, traj[h], SMALL).astype(float)
        expected = (1 - alpha) * last.astype(float) + alpha * frame
        assert np.abs(over[only] - expected[only]).max() <= 1.0
    assert (over != last).any(-1).sum() > 100


def test_target_axes_drawn_at_the_pinhole_projection():
    cam = default_camera("cubby", width=240, height=180)
    with BulletVerifier() as v:
        target = np.eye(4)
        target[:3, 3] = [0.3, 0.6, 0.9]  # free space above the left of the robot
        plain = render_rgb(v, Q0, cam)
        marked = render_rgb(v, Q0, cam, target_pose=target)
        seg, _ = _seg_depth(v, Q0, cam)
        cam_pt = cam.rotation.T @ (target[:3, 3] - np.asarray(cam.position))
        u, v_ = cam.fx * cam_pt[0] / cam_pt[2] + cam.cx, cam.fy * cam_pt[1] / cam_pt[2] + cam.cy
        row, col = int(round(v_)), int(round(u))
        assert seg[row, col] == -1
        np.testing.assert_array_equal(marked[row, col], [255, 255, 255])
        rows, cols = np.nonzero((marked != plain).any(-1))
        reach = cam.fx * TARGET_AXIS_LENGTH / cam_pt[2] + 6  # axis length in pixels + outline radius, generous
        assert np.hypot(rows - v_, cols - u).max() < reach
        # the x axis (red) 3/4 along its length
        tip = cam.rotation.T @ (target[:3, 3] + [0.75 * TARGET_AXIS_LENGTH, 0, 0] - np.asarray(cam.position))
        r_tip = int(round(cam.fy * tip[1] / tip[2] + cam.cy))
        c_tip = int(round(cam.fx * tip[0] / tip[2] + cam.cx))
        np.testing.assert_array_equal(marked[r_tip, c_tip], [230, 40, 40])
        # behind a box the marker is faint: changed, but not painted over
        centre = np.asarray(cam.position) + 0.5 * (target[:3, 3] - np.asarray(cam.position))
        v.set_scene([Cuboid(centre, [0.15, 0.15, 0.15])])
        hidden_plain = render_rgb(v, Q0, cam)
        hidden = render_rgb(v, Q0, cam, target_pose=(target[:3, 3], [1.0, 0.0, 0.0, 0.0]))
        seg, _ = _seg_depth(v, Q0, cam)
        assert seg[row, col] == v.body_ids[0]
        diff = np.abs(hidden[row, col].astype(int) - hidden_plain[row, col])
        assert diff.max() > 10 and (hidden[row, col] != 255).any()


def test_default_camera_views_every_family():
    for scene_type in SCENE_TYPES:
        cam = default_camera(scene_type)
        assert (cam.width, cam.height) == (480, 360)
        np.testing.assert_allclose(2 * np.arctan(cam.width / 2 / cam.fx), 2 * np.arctan(320 / 616.365))
        with BulletVerifier(generate_scene(scene_type, 0).obstacles) as v:
            small = default_camera(scene_type, width=160, height=120)
            img = render_rgb(v, Q0, small)
            seg, _ = _seg_depth(v, Q0, small)
            assert img.shape == (120, 160, 3)
            assert (seg == v.robot_id).mean() > 0.01, scene_type
            assert np.isin(seg, v.body_ids).mean() > 0.05, scene_type
    with pytest.raises(ValueError, match="scene_type"):
        default_camera("kitchen")
    with pytest.raises(ValueError, match="width"):
        default_camera("tabletop", width=0)


def test_save_png_round_trip(tmp_path, verifier):
    img = render_rgb(verifier, Q1, SMALL)
    path = save_png(img, tmp_path / "a" / "b" / "frame.png")
    with Image.open(path) as read:
        assert read.format == "PNG"
        np.testing.assert_array_equal(np.asarray(read), img)
    assert sorted(x.name for x in path.parent.iterdir()) == ["frame.png"], "temporary file left behind"
    save_png(np.zeros((4, 5, 3), np.uint8), path)  # overwrite in place
    with Image.open(path) as read:
        assert read.size == (5, 4)
    for bad in (img.astype(np.float32), img[..., 0], np.zeros((0, 4, 3), np.uint8)):
        with pytest.raises(ValueError, match="uint8"):
            save_png(bad, tmp_path / "bad.png")


def test_bad_inputs_raise(verifier):
    traj = np.linspace(Q0, Q1, 4)
    with pytest.raises(ValueError, match="shape"):
        render_rgb(verifier, Q0[:6], SMALL)
    with pytest.raises(ValueError, match="one configuration"):
        render_rgb(verifier, traj, SMALL)
    with pytest.raises(ValueError, match="NaN"):
        render_rgb(verifier, np.full(7, np.nan), SMALL)
    with pytest.raises(ValueError, match="CameraConfig"):
        render_rgb(verifier, Q0, "camera")
    with pytest.raises(ValueError, match="BulletVerifier"):
        render_rgb(None, Q0, SMALL)
    with pytest.raises(ValueError, match="target_pose"):
        render_rgb(verifier, Q0, SMALL, target_pose=np.ones((4, 4)))
    with pytest.raises(ValueError, match="mode"):
        render_trajectory(verifier, traj, SMALL, mode="gif")
    with pytest.raises(ValueError, match="exceeds"):
        render_trajectory(verifier, traj, SMALL, num_frames=5)
    with pytest.raises(ValueError, match="num_frames"):
        render_trajectory(verifier, traj, SMALL, num_frames=0)
    with pytest.raises(ValueError, match=r"\(T, 7\)"):
        render_trajectory(verifier, Q0, SMALL)
    closed = BulletVerifier()
    closed.close()
    with pytest.raises(ValueError, match="closed"):
        render_rgb(closed, Q0, CameraConfig(position=(2, 0, 1), target=(0, 0, 0.5), width=32, height=24))
