"""Colour images of a scene and the Franka along a trajectory: pybullet's TINY renderer (headless, CPU).

Rendering happens in a :class:`~raft_gym.sim.verifier.BulletVerifier`'s own pybullet client, on its robot and
obstacle bodies. Each call sets visual colours (the robot :data:`ROBOT_COLOR`, obstacle i
``OBSTACLE_COLORS[i % 4]``), poses the arm, renders and puts the arm back where it was. Colours are visual
only, so collision, distance and depth / segmentation queries of the verifier are unchanged.

What the image shows beyond the bodies is drawn in image space, never added to the pybullet world (that would
put returns in the verifier's depth images): pixels the renderer leaves empty get a floor — a checkerboard of
``FLOOR_TILE`` m tiles on the plane z = 0, fading into the sky colour with distance from the robot base — and
an optional target pose is a set of axes (x red, y green, z blue, ``TARGET_AXIS_LENGTH`` m) with a dark
outline, drawn solid where it is in front of the rendered surfaces and faint (``OCCLUDED_ALPHA``) behind them.

A trajectory is shown as a filmstrip (``num_frames`` evenly spaced waypoints, the first and the last included,
side by side) or an overlay: the last frame with the robot of each earlier frame alpha-composited where its
pixels (segmentation mask) are in front of the last frame's depth, earlier frames fainter
(alpha from ``GHOST_ALPHA[0]`` for the first to ``GHOST_ALPHA[1]`` for the one before the last).
"""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np
import torch

from raft_gym.scene.scenes import SCENE_TYPES
from raft_gym.scene.camera import CameraConfig
from raft_gym.files import atomic_path
from raft_gym.sim.verdicts import as_configs, target_matrix
from raft_gym.sim.verifier import BulletVerifier
from raft_gym.validate import check_int

__all__ = ["render_rgb", "render_trajectory", "frame_indices", "save_png", "default_camera", "ROBOT_COLOR",
           "OBSTACLE_COLORS", "DEFAULT_VIEW_POSITIONS", "DEFAULT_VIEW_TARGET"]

ROBOT_COLOR = (1.0, 0.55, 0.15)
OBSTACLE_COLORS = ((0.30, 0.50, 0.80), (0.25, 0.62, 0.68), (0.45, 0.55, 0.75), (0.35, 0.68, 0.85))
SKY_COLOR = (238, 241, 245)
FLOOR_COLORS = ((214, 216, 221), (202, 205, 211))
FLOOR_TILE = 0.25
FLOOR_FADE = (1.5, 3.0)  # floor fades into the sky between these distances (m) from the base
TARGET_AXIS_LENGTH = 0.1
OCCLUDED_ALPHA = 0.35
GHOST_ALPHA = (0.25, 0.6)
_AXIS_COLORS = ((230, 40, 40), (40, 185, 60), (40, 90, 255))
_LIGHT = dict(lightDirection=[0.6, -0.4, 1.0], lightAmbientCoeff=0.5, lightDiffuseCoeff=0.6,
              lightSpecularCoeff=0.1)
_ARM_JOINTS = list(range(7))
_ROBOT_LINKS = range(-1, 12)

#: 3/4 views of the workspace for :func:`default_camera`: behind-left for the shelf families (looking into
#: the openings past the arm), behind-right for tabletops.
DEFAULT_VIEW_POSITIONS = {
    "tabletop": (-0.6, -1.5, 1.6),
    "cubby": (-0.3, 1.6, 1.5),
    "merged_cubby": (-0.3, 1.6, 1.5),
    "dresser": (-0.3, 1.6, 1.5),
}
DEFAULT_VIEW_TARGET = (0.55, 0.0, 0.35)
_SPEC_WIDTH, _SPEC_FX, _SPEC_FY = 640, 616.365, 616.203


def default_camera(scene_type: str = "tabletop", width: int = 480, height: int = 360) -> CameraConfig:
    """The env's view camera: a 3/4 view of the workspace, the spec's focal lengths scaled by width / 640
    (the spec camera's horizontal field of view, ≈ 55°), principal point at the image centre."""
    if scene_type not in DEFAULT_VIEW_POSITIONS:
        raise ValueError(f"scene_type must be one of {SCENE_TYPES}, got {scene_type!r}")
    for name, v in (("width", width), ("height", height)):
        check_int(name, v, 1)
    scale = width / _SPEC_WIDTH
    return CameraConfig(position=DEFAULT_VIEW_POSITIONS[scene_type], target=DEFAULT_VIEW_TARGET,
                        width=int(width), height=int(height), fx=_SPEC_FX * scale, fy=_SPEC_FY * scale,
                        cx=(width - 1) / 2, cy=(height - 1) / 2)


# ---------------------------------------------------------------------- rendering
def _check_inputs(verifier, camera) -> None:
    if not isinstance(verifier, BulletVerifier):
        raise ValueError(f"verifier must be a BulletVerifier, got {type(verifier).__name__}")
    if not isinstance(camera, CameraConfig):
        raise ValueError(f"camera must be a CameraConfig, got {type(camera).__name__}")


def _render_frames(verifier: BulletVerifier, qs: np.ndarray, camera: CameraConfig, shadow: bool):
    """[(rgb (H, W, 3) uint8 with floor / sky, depth (H, W) m, +inf = nothing, segmentation (H, W) body ids)]
    for configurations (N, 7); the arm is put back to its previous joint positions afterwards."""
    import pybullet as p

    client, robot = verifier.client_id, verifier.robot_id
    for link in _ROBOT_LINKS:
        p.changeVisualShape(robot, link, rgbaColor=[*ROBOT_COLOR, 1.0], physicsClientId=client)
    for i, body in enumerate(verifier.body_ids):
        p.changeVisualShape(body, -1, rgbaColor=[*OBSTACLE_COLORS[i % len(OBSTACLE_COLORS)], 1.0],
                            physicsClientId=client)
    W, H, n, f = camera.width, camera.height, camera.near, camera.far
    view, proj = camera.view_matrix(), camera.projection_matrix()
    background = _background(camera)
    previous = [s[0] for s in p.getJointStates(robot, _ARM_JOINTS, physicsClientId=client)]
    frames = []
    try:
        for q in qs:
            p.resetJointStatesMultiDof(robot, _ARM_JOINTS, [[x] for x in q.tolist()], physicsClientId=client)
            _, _, rgba, buffer, seg = p.getCameraImage(W, H, viewMatrix=view, projectionMatrix=proj,
                                                       shadow=int(shadow), renderer=p.ER_TINY_RENDERER,
                                                       physicsClientId=client, **_LIGHT)
            rgb = np.array(np.reshape(rgba, (H, W, 4))[..., :3], dtype=np.uint8)
            seg = np.reshape(seg, (H, W)).astype(np.int64)
            buffer = np.reshape(buffer, (H, W)).astype(np.float64)
            with np.errstate(divide="ignore"):
                depth = np.where(buffer < 1.0, f * n / (f - (f - n) * buffer), np.inf)
            empty = seg < 0
            rgb[empty] = background[empty]
            frames.append((rgb, depth, seg))
    finally:
        p.resetJointStatesMultiDof(robot, _ARM_JOINTS, [[x] for x in previous], physicsClientId=client)
    return frames


def _background(camera: CameraConfig) -> np.ndarray:
    key = (camera.width, camera.height, camera.fx, camera.fy, camera.cx, camera.cy, camera.position,
           tuple(camera.rotation.reshape(-1).tolist()))
    return _background_cached(key)


@lru_cache(maxsize=8)
def _background_cached(key: tuple) -> np.ndarray:
    """(H, W, 3) uint8: each pixel's ray hits the floor z = 0 (checkerboard, faded by distance) or the sky."""
    W, H, fx, fy, cx, cy, position, rotation = key
    v, u = np.mgrid[0:H, 0:W]
    rays = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones((H, W))], -1) @ np.reshape(rotation, (3, 3)).T
    origin = np.asarray(position)
    down = rays[..., 2] < 0
    t = np.where(down, -origin[2] / np.where(down, rays[..., 2], -1.0), np.inf)
    hits = down & (origin[2] > 0)
    xy = origin[:2] + np.where(hits, t, 0.0)[..., None] * rays[..., :2]
    tile = (np.floor(xy[..., 0] / FLOOR_TILE) + np.floor(xy[..., 1] / FLOOR_TILE)) % 2
    floor = np.where(tile[..., None] > 0, np.array(FLOOR_COLORS[1], float), np.array(FLOOR_COLORS[0], float))
    lo, hi = FLOOR_FADE
    fade = np.clip((np.linalg.norm(xy, axis=-1) - lo) / (hi - lo), 0.0, 1.0)[..., None]
    sky = np.array(SKY_COLOR, float)
    image = np.where(hits[..., None], floor * (1 - fade) + sky * fade, sky)
    image = np.round(image).astype(np.uint8)
    image.setflags(write=False)
    return image


# ---------------------------------------------------------------------- target marker
def _project(camera: CameraConfig, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World points (N, 3) → (column u, row v, depth z along the optical axis), pinhole with the intrinsics."""
    cam = (points - np.asarray(camera.position)) @ camera.rotation
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        return camera.cx + camera.fx * cam[:, 0] / z, camera.cy + camera.fy * cam[:, 1] / z, z


def _disk(radius: int) -> np.ndarray:
    dv, du = np.mgrid[-radius:radius + 1, -radius:radius + 1]
    keep = dv ** 2 + du ** 2 <= radius ** 2 + radius
    return np.stack([dv[keep], du[keep]], 1)


def _stamp(image: np.ndarray, depth: np.ndarray, camera: CameraConfig, points: np.ndarray, color,
           radius: int) -> None:
    """Blend disks of ``radius`` px at the projections of ``points`` (N, 3) into ``image`` in place: opaque
    where the point is in front of the rendered depth (1 cm tolerance), ``OCCLUDED_ALPHA`` behind it."""
    u, v, z = _project(camera, points)
    front = (z > camera.near) & np.isfinite(u) & np.isfinite(v)
    u, v, z = np.round(u[front]).astype(np.int64), np.round(v[front]).astype(np.int64), z[front]
    offsets = _disk(radius)
    rows = (v[:, None] + offsets[None, :, 0]).reshape(-1)
    cols = (u[:, None] + offsets[None, :, 1]).reshape(-1)
    zs = np.repeat(z, len(offsets))
    inside = (rows >= 0) & (rows < camera.height) & (cols >= 0) & (cols < camera.width)
    rows, cols, zs = rows[inside], cols[inside], zs[inside]
    flat = rows * camera.width + cols
    alpha = np.zeros(depth.size)
    np.maximum.at(alpha, flat, np.where(zs <= depth[rows, cols] + 0.01, 1.0, OCCLUDED_ALPHA))
    touched = np.unique(flat)
    a = alpha[touched, None]
    pixels = image.reshape(-1, 3)
    pixels[touched] = np.round(pixels[touched] * (1 - a) + np.asarray(color, float) * a).astype(np.uint8)


def _draw_target(image: np.ndarray, depth: np.ndarray, camera: CameraConfig, pose: np.ndarray) -> None:
    """Axes of a (4, 4) pose, outlines first so that each coloured axis stays whole where they cross."""
    radius = max(1, round(camera.width / 240))
    origin, axes = pose[:3, 3], pose[:3, :3].T * TARGET_AXIS_LENGTH
    u, v, _ = _project(camera, np.vstack([origin, origin + axes]))
    length_px = np.hypot(u[1:] - u[0], v[1:] - v[0])
    samples = [int(np.clip(np.nan_to_num(2 * n, nan=2000.0, posinf=2000.0), 2, 2000)) for n in length_px]
    lines = [origin + np.linspace(0.0, 1.0, s)[:, None] * axis for s, axis in zip(samples, axes)]
    outline = np.vstack(lines)
    _stamp(image, depth, camera, outline, (20, 20, 20), radius + 1)
    _stamp(image, depth, camera, origin[None], (20, 20, 20), radius + 2)
    for line, color in zip(lines, _AXIS_COLORS):
        _stamp(image, depth, camera, line, color, radius)
    _stamp(image, depth, camera, origin[None], (255, 255, 255), radius + 1)


# ---------------------------------------------------------------------- public API
def render_rgb(verifier: BulletVerifier, q, camera: CameraConfig, *, target_pose=None,
               shadow: bool = False) -> np.ndarray:
    """(H, W, 3) uint8 image of the verifier's scene with the arm at ``q`` (7,) seen by ``camera``.

    ``target_pose``: a (4, 4) pose or (position (3,), quaternion wxyz (4,)) drawn as axes. ``shadow``: cast
    shadows (about twice the rendering time). The arm is left where it was.
    """
    _check_inputs(verifier, camera)
    qs = as_configs(q)
    if qs.shape[0] != 1:
        raise ValueError(f"render_rgb takes one configuration (7,), got shape {tuple(np.shape(q))}")
    target = None if target_pose is None else target_matrix(target_pose)
    rgb, depth, _ = _render_frames(verifier, qs, camera, shadow)[0]
    if target is not None:
        _draw_target(rgb, depth, camera, target)
    return rgb


def frame_indices(num_waypoints: int, num_frames: int) -> np.ndarray:
    """``num_frames`` evenly spaced waypoint indices of a trajectory, first and last included (the last
    alone for one frame)."""
    for name, v in (("num_waypoints", num_waypoints), ("num_frames", num_frames)):
        check_int(name, v, 1)
    if num_frames > num_waypoints:
        raise ValueError(f"num_frames ({num_frames}) exceeds the trajectory's {num_waypoints} waypoints")
    if num_frames == 1:
        return np.array([num_waypoints - 1])
    return np.round(np.linspace(0, num_waypoints - 1, num_frames)).astype(np.int64)


def render_trajectory(verifier: BulletVerifier, trajectory, camera: CameraConfig, *, num_frames: int = 5,
                      mode: str = "filmstrip", target_pose=None, shadow: bool = False) -> np.ndarray:
    """Image of a trajectory (T, 7) at ``num_frames`` evenly spaced waypoints (first and last included).

    ``mode="filmstrip"``: the frames side by side, (H, num_frames · W, 3) uint8. ``mode="overlay"``: one
    (H, W, 3) uint8 frame, the last configuration opaque and the earlier robots blended in front of it
    (module doc). ``target_pose`` is drawn in every frame (filmstrip) or once (overlay).
    """
    _check_inputs(verifier, camera)
    ndim = trajectory.ndim if isinstance(trajectory, torch.Tensor) else np.ndim(trajectory)
    if ndim != 2:
        raise ValueError(f"trajectory must have shape (T, 7), got {ndim} dimensions")
    traj = as_configs(trajectory, "trajectory")
    if mode not in ("filmstrip", "overlay"):
        raise ValueError(f"mode must be 'filmstrip' or 'overlay', got {mode!r}")
    picks = frame_indices(len(traj), num_frames)
    target = None if target_pose is None else target_matrix(target_pose)
    frames = _render_frames(verifier, traj[picks], camera, shadow)
    if mode == "filmstrip":
        if target is not None:
            for rgb, depth, _ in frames:
                _draw_target(rgb, depth, camera, target)
        return np.concatenate([rgb for rgb, _, _ in frames], axis=1)
    image, last_depth, _ = frames[-1]
    out = image.astype(np.float64)
    robot = verifier.robot_id
    alphas = np.linspace(*GHOST_ALPHA, len(frames) - 1) if len(frames) > 2 else [GHOST_ALPHA[1]]
    for (rgb, depth, seg), alpha in zip(frames[:-1], alphas):
        ghost = (seg == robot) & (depth < last_depth)
        out[ghost] = (1 - alpha) * out[ghost] + alpha * rgb[ghost]
    image = np.round(out).astype(np.uint8)
    if target is not None:
        _draw_target(image, last_depth, camera, target)
    return image


def save_png(image: np.ndarray, path) -> Path:
    """Write an (H, W, 3) or (H, W, 4) uint8 image as PNG at ``path`` (parent folders created; written to a
    temporary file in the same folder and renamed, so readers never see a partial file). Returns the path."""
    from PIL import Image

    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] not in (3, 4) or 0 in image.shape:
        raise ValueError(f"image must be a non-empty (H, W, 3) or (H, W, 4) uint8 array, got {image.dtype} "
                         f"{image.shape}")
    path = Path(path)
    with atomic_path(path) as tmp:
        Image.fromarray(np.ascontiguousarray(image)).save(tmp, format="PNG")
    return path
