"""Depth camera: pybullet matrices, metric depth vs analytic ray casting, back-projection, robot mask, noise."""
import numpy as np
import pybullet as p
import pytest
import torch

from raft_gym.geometry.sdf import scene_sdf
from raft_gym.robot import NEUTRAL, RobotPointSampler
from raft_gym.scene import Cuboid, Primitives
from raft_gym.sim import BulletVerifier
from raft_gym.scene.camera import (
    CameraConfig, NoiseModel, apply_depth_noise, depth_to_points, partial_view_points, render_depth,
)

BOX = Cuboid([0.3, -1.2, 0.4], [0.3, 0.5, 0.6], [np.cos(0.3), 0.0, 0.0, np.sin(0.3)])  # yawed 0.6 rad
CAMERA = CameraConfig(position=(1.6, -2.4, 1.0), target=(0.3, -1.2, 0.4))


@pytest.fixture(scope="module")
def verifier():
    with BulletVerifier() as v:
        yield v


def _ray_box(camera: CameraConfig, box: Cuboid) -> np.ndarray:
    """(H, W) depth z along the optical axis where each pixel-centre ray hits the box (slab method), +inf if not."""
    v, u = np.mgrid[0:camera.height, 0:camera.width]
    d_cam = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u, float)], -1)
    w, x, y, z = box.quat
    rot = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                    [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                    [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    d_box = d_cam @ (rot.T @ camera.rotation).T               # ray direction (z-scaled) in the box frame
    o_box = rot.T @ (np.asarray(camera.position) - box.center)
    half = box.dims / 2
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-half - o_box) / d_box, (half - o_box) / d_box
    t_near = np.minimum(t1, t2).max(-1)
    t_far = np.maximum(t1, t2).min(-1)
    return np.where((t_near <= t_far) & (t_near > 0), t_near, np.inf)   # t is z since d_cam has z = 1


def test_matrices_match_pybullet_helpers():
    cam = CameraConfig(position=(1.503, -1.817, 1.278), target=(0.5, 0.0, 0.3), width=640, height=480,
                       fx=500.0, fy=500.0, cx=320.0, cy=239.0)
    ref_view = p.computeViewMatrix(cam.position, cam.target, (0, 0, 1))
    np.testing.assert_allclose(cam.view_matrix(), ref_view, atol=1e-6)
    # centred principal point (cx = W/2, cy = H/2 − 1 with the renderer's row convention) = a plain FOV frustum
    fov = np.rad2deg(2 * np.arctan(cam.height / (2 * cam.fy)))
    ref_proj = p.computeProjectionMatrixFOV(fov, cam.width / cam.height, cam.near, cam.far)
    np.testing.assert_allclose(cam.projection_matrix(), ref_proj, atol=1e-6)
    np.testing.assert_allclose(cam.rotation @ cam.rotation.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(cam.rotation[:, 2], (np.array(cam.target) - cam.position)
                               / np.linalg.norm(np.array(cam.target) - cam.position), atol=1e-12)


def test_depth_of_known_box_matches_ray_casting(verifier):
    verifier.set_scene([BOX])
    depth, seg = render_depth(verifier.client_id, CAMERA, robot_id=verifier.robot_id)
    assert depth.shape == seg.shape == (480, 640)
    expected = _ray_box(CAMERA, BOX)
    rendered = seg == verifier.body_ids[0]
    hit = np.isfinite(expected)
    assert hit.sum() > 10_000
    # silhouette: pixel-centre rays and rasterised pixels agree up to rare ties on the boundary (a half-pixel
    # error in the principal point flips > 140 of the ~700 boundary pixels here)
    pad = np.pad(hit, 1)
    boundary = hit & ~(pad[:-2, 1:-1] & pad[2:, 1:-1] & pad[1:-1, :-2] & pad[1:-1, 2:])
    assert (rendered ^ hit).sum() <= 0.02 * boundary.sum()
    both = rendered & hit
    err = np.abs(depth[both] - expected[both])
    assert np.median(err) < 1e-4 and err.max() < 1e-3
    assert not np.isfinite(depth[seg == verifier.robot_id]).any()      # robot_id masks its pixels
    assert np.isinf(depth[seg == -1]).all()                             # background has no return


def test_back_projection_lies_on_the_box(verifier):
    verifier.set_scene([BOX])
    depth, seg = render_depth(verifier.client_id, CAMERA)
    pts = depth_to_points(depth, CAMERA, mask=seg == verifier.body_ids[0])
    assert len(pts) > 10_000
    sdf = scene_sdf(torch.as_tensor(pts), Primitives.from_scene([BOX], dtype=torch.float64))
    assert sdf.abs().max() < 0.01 and sdf.abs().median() < 1e-3
    # hand-worked pinhole: the pixel (v, u) of a back-projected point is recovered by K [R | t]⁻¹
    v, u, z = 101, 333, 2.5
    img = np.full((480, 640), np.inf)
    img[v, u] = z
    (pt,) = depth_to_points(img, CAMERA)
    cam = CAMERA.rotation.T @ (pt - np.asarray(CAMERA.position))
    np.testing.assert_allclose([CAMERA.fx * cam[0] / cam[2] + CAMERA.cx, CAMERA.fy * cam[1] / cam[2] + CAMERA.cy,
                                cam[2]], [u, v, z], atol=1e-9)


def test_robot_pixels_are_masked(verifier):
    camera = CameraConfig.mpinets("tabletop")
    box = Cuboid([0.6, 0.5, 0.2], [0.2, 0.2, 0.4])
    kept = partial_view_points([box], NEUTRAL, camera, verifier=verifier)
    unmasked = partial_view_points([box], NEUTRAL, camera, verifier=verifier, mask_robot=False)
    prims = Primitives.from_scene([box], dtype=torch.float64)
    robot = RobotPointSampler().robot_points(NEUTRAL.double(), None)
    near_robot = lambda x: torch.cdist(torch.as_tensor(x), robot).min(1).values  # noqa: E731
    assert len(kept) > 1000
    assert scene_sdf(torch.as_tensor(kept), prims).abs().max() < 0.01
    assert near_robot(kept).min() > 0.05
    off_box = unmasked[scene_sdf(torch.as_tensor(unmasked), prims).numpy() > 0.02]
    assert len(off_box) > 2000                                     # the robot is in view and now kept
    assert near_robot(off_box).median() < 0.01 and near_robot(off_box).quantile(0.99) < 0.03


def test_reuses_or_creates_a_client(verifier):
    camera = CameraConfig(position=(1.6, -2.4, 1.0), target=(0.3, -1.2, 0.4), width=160, height=120,
                          fx=154.0, fy=154.0, cx=80.0, cy=60.0)
    a = partial_view_points([BOX], NEUTRAL.numpy(), camera)
    b = partial_view_points([BOX], NEUTRAL, camera, verifier=verifier)
    np.testing.assert_array_equal(a, b)


def test_zero_noise_is_identity(verifier):
    verifier.set_scene([BOX])
    depth, _ = render_depth(verifier.client_id, CAMERA)
    np.testing.assert_array_equal(apply_depth_noise(depth, NoiseModel(), np.random.default_rng(0)), depth)
    np.testing.assert_array_equal(apply_depth_noise(depth, None, np.random.default_rng(0)), depth)
    cam = NoiseModel().jitter(CAMERA, np.random.default_rng(0))
    assert cam is CAMERA


def _step_image() -> np.ndarray:
    img = np.full((200, 300), 1.0)
    img[:, 150:] = 3.0                      # a vertical depth step between columns 149 and 150
    img[:20, :] = np.inf                    # a band without return
    return img


def test_noise_statistics():
    img = _step_image()
    finite = np.isfinite(img)
    rng = np.random.default_rng(1)
    out = apply_depth_noise(img, NoiseModel(dropout=0.3), rng)
    assert abs(np.isinf(out[finite]).mean() - 0.3) < 0.01
    np.testing.assert_array_equal(out[np.isfinite(out)], img[np.isfinite(out)])

    noise = NoiseModel(depth_sigma=0.002, depth_sigma_quadratic=0.001)
    out = apply_depth_noise(img, noise, rng)
    for z in (1.0, 3.0):
        resid = out[img == z] - z
        sigma = 0.002 + 0.001 * z * z
        assert abs(resid.std() / sigma - 1) < 0.03
        assert abs(resid.mean()) < 5 * sigma / np.sqrt(resid.size)
    assert np.isinf(out[~finite]).all()

    edge = np.zeros_like(finite)
    edge[20:, 149:151] = True               # both sides of the step
    edge[20, :] = True                      # next to the band without return
    dropped = apply_depth_noise(img, NoiseModel(edge_rate=1.0), rng)
    np.testing.assert_array_equal(np.isinf(dropped), ~finite | edge)
    half = apply_depth_noise(img, NoiseModel(edge_rate=0.5), rng)
    assert abs(np.isinf(half[edge]).mean() - 0.5) < 0.08 and np.isfinite(half[finite & ~edge]).all()
    smear = apply_depth_noise(img, NoiseModel(edge_rate=1.0, edge_mode="smear"), rng)
    step = smear[21:, 149:151]
    assert ((step >= 1.0) & (step <= 3.0)).all() and step.std() > 0.3       # flying pixels between the sides
    assert np.isinf(smear[20]).all()                                         # no smear into the void


def test_pose_jitter_statistics():
    noise = NoiseModel(position_jitter=0.01, rotation_jitter=0.02)
    rng = np.random.default_rng(2)
    cams = [noise.jitter(CAMERA, rng) for _ in range(2000)]
    dp = np.array([c.position for c in cams]) - CAMERA.position
    assert np.all(np.abs(dp.std(0) / 0.01 - 1) < 0.1)
    angles = np.array([np.arccos(np.clip((np.trace(c.rotation @ CAMERA.rotation.T) - 1) / 2, -1, 1)) for c in cams])
    # |rotation vector| of an isotropic 3-D Gaussian (σ per axis) is Maxwell: mean 2σ·sqrt(2/π)
    assert abs(angles.mean() / (0.02 * 2 * np.sqrt(2 / np.pi)) - 1) < 0.05


def test_noisy_partial_view_is_seeded(verifier):
    camera = CameraConfig(position=(1.6, -2.4, 1.0), target=(0.3, -1.2, 0.4), width=160, height=120,
                          fx=154.0, fy=154.0, cx=80.0, cy=60.0)
    noise = NoiseModel.realistic()
    a = partial_view_points([BOX], NEUTRAL, camera, noise=noise, rng=5, verifier=verifier)
    b = partial_view_points([BOX], NEUTRAL, camera, noise=noise, rng=5, verifier=verifier)
    c = partial_view_points([BOX], NEUTRAL, camera, noise=noise, rng=6, verifier=verifier)
    clean = partial_view_points([BOX], NEUTRAL, camera, verifier=verifier)
    np.testing.assert_array_equal(a, b)
    assert a.shape != c.shape or not np.array_equal(a, c)
    assert len(a) < len(clean)                                   # dropout and edge loss
    sdf = scene_sdf(torch.as_tensor(a), Primitives.from_scene([BOX], dtype=torch.float64))
    assert 0.002 < sdf.abs().median() < 0.05                     # noisy, but still around the box


def test_presets():
    cam = CameraConfig.mpinets("tabletop")
    assert (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy, cam.near, cam.far) == \
        (640, 480, 616.365, 616.203, 310.259, 310.259, 0.01, 10.0)
    assert cam.position == (1.503, -1.817, 1.278)
    for scene in ("cubby", "merged_cubby", "dresser"):
        assert CameraConfig.mpinets(scene).position == (0.083, 1.987, 1.0)
    look = cam.rotation.T @ (np.array([0.5, 0.0, 0.3]) - cam.position)
    np.testing.assert_allclose(look[:2], 0, atol=1e-9)
    assert CameraConfig.mpinets("dresser", width=320).width == 320
    with pytest.raises(ValueError, match="scene_type"):
        CameraConfig.mpinets("kitchen")


def test_bad_input(verifier):
    with pytest.raises(ValueError, match="exactly one"):
        CameraConfig(position=(0, 0, 1))
    with pytest.raises(ValueError, match="exactly one"):
        CameraConfig(position=(0, 0, 1), target=(1, 0, 0), quat=(1, 0, 0, 0))
    with pytest.raises(ValueError, match="near < far"):
        CameraConfig(position=(0, 0, 1), target=(1, 0, 0), near=2.0, far=1.0)
    with pytest.raises(ValueError, match="parallel"):
        CameraConfig(position=(0, 0, 1), target=(0, 0, 0))
    with pytest.raises(ValueError, match="position"):
        CameraConfig(position=(0, np.nan, 1), target=(1, 0, 0))
    with pytest.raises(ValueError, match="dropout"):
        NoiseModel(dropout=1.5)
    with pytest.raises(ValueError, match="edge_mode"):
        NoiseModel(edge_mode="blur")
    with pytest.raises(ValueError, match="depth_sigma"):
        NoiseModel(depth_sigma=-1.0)
    with pytest.raises(ValueError, match="shape"):
        depth_to_points(np.ones((10, 10)), CAMERA)
    with pytest.raises(ValueError, match="NaN"):
        apply_depth_noise(np.full((4, 4), np.nan), None, np.random.default_rng(0))
    with pytest.raises(ValueError, match="mask"):
        depth_to_points(np.ones((480, 640)), CAMERA, mask=np.ones((480, 640)))
    with pytest.raises(ValueError, match="q must be"):
        partial_view_points([BOX], np.zeros(6), CAMERA, verifier=verifier)
    with pytest.raises(ValueError, match="CameraConfig"):
        render_depth(verifier.client_id, "tabletop")
