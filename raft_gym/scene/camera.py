"""Simulated depth camera: pybullet TINY-renderer depth images, back-projection, robot masking, sensor noise.

Benchmark spec §5.2 (``run_inference.py --use-depth``): 640×480, fx 616.365, fy 616.203, cx = cy = 310.259,
near 0.01, far 10, robot pixels masked. The spec's cy equals its cx (a RealSense D435 has cy ≈ 236.6); the
presets keep the spec's value, every field is configurable.

Conventions. The camera frame is OpenCV's (x right, y down, z forward). Pixel (row v, column u) looks along
``K⁻¹ (u, v, 1)``: ``X = (u − cx) z / fx``, ``Y = (v − cy) z / fy``, with ``z`` the depth along the optical axis
(not the ray length). Images are (H, W), row 0 at the top. A pixel without a return has depth ``+inf``.

Projection. pybullet takes OpenGL matrices (column-major). The TINY renderer samples column u at window
x = u and row v at window y = H − 1 − v (measured on box silhouettes: edges land on the predicted pixel to
< 0.1 px), so with NDC ``x = 2x_w/W − 1``, ``y = 2y_w/H − 1`` the intrinsics map exactly to

    P = [[2fx/W, 0, 1 − 2cx/W, 0], [0, 2fy/H, 2(cy + 1)/H − 1, 0],
         [0, 0, −(f + n)/(f − n), −2fn/(f − n)], [0, 0, −1, 0]],

and the view matrix is ``diag(1, −1, −1, 1) · camera_T_world``. The depth buffer b ∈ [0, 1] gives
``z = f n / (f − (f − n) b)``; b = 1 (nothing hit) is no return.

Noise (:class:`NoiseModel`, applied to the clean depth image in this order, each step off at rate 0):
camera pose jitter (render from a perturbed pose, back-project with the nominal one: an extrinsic
calibration error); edge artefacts at depth discontinuities (a pixel whose depth differs from a
4-neighbour's by more than ``edge_threshold``; with probability ``edge_rate`` it is dropped, or in
"smear" mode moved to ``z + w (z_nb − z)``, w ~ U[0, 1], towards the neighbour across its largest
jump — a flying pixel; next to a pixel without return it is dropped); pixel dropout with probability ``dropout``;
Gaussian depth noise ``σ(z) = depth_sigma + depth_sigma_quadratic · z²``. Points beyond [near, far] are
dropped after the noise.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Sequence

import numpy as np

from raft_gym.robot import URDF_PATH
from raft_gym.scene.bullet_world import BulletWorld
from raft_gym.scene.primitives import Cuboid, Cylinder, quat_to_rotation
from raft_gym.validate import check_int

__all__ = ["CameraConfig", "NoiseModel", "render_depth", "depth_to_points", "apply_depth_noise",
           "partial_view_points", "MPINETS_CAMERA_POSITIONS", "WORKSPACE_TARGET"]

#: Camera positions of the MπNets depth mode (spec §5.2); orientation here looks at WORKSPACE_TARGET.
MPINETS_CAMERA_POSITIONS = {
    "tabletop": (1.503, -1.817, 1.278),
    "cubby": (0.083, 1.987, 1.000),
    "merged_cubby": (0.083, 1.987, 1.000),
    "dresser": (0.083, 1.987, 1.000),
}
WORKSPACE_TARGET = (0.5, 0.0, 0.3)
_ARM_JOINTS = tuple(range(7))


def _vec3(x, name: str) -> np.ndarray:
    v = np.asarray(x, dtype=np.float64)
    if v.shape != (3,) or not np.isfinite(v).all():
        raise ValueError(f"{name} must be 3 finite numbers, got {x!r}")
    return v


def _look_at(position: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """World ← camera rotation (OpenCV axes) looking from ``position`` at ``target``."""
    forward = target - position
    if np.linalg.norm(forward) < 1e-9:
        raise ValueError("camera target coincides with its position")
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9:
        raise ValueError(f"camera up {up.tolist()} is parallel to the viewing direction")
    right /= np.linalg.norm(right)
    return np.stack([right, np.cross(forward, right), forward], axis=1)


@dataclass(frozen=True)
class CameraConfig:
    """A pinhole depth camera: image size, intrinsics (pixels), clip planes (m) and pose in the world frame.

    The pose is ``position`` plus either a look-at ``target`` (with ``up``) or ``quat`` (w, x, y, z) of the
    world ← camera rotation in OpenCV axes; exactly one of the two.
    """

    position: tuple
    target: tuple | None = None
    quat: tuple | None = None
    up: tuple = (0.0, 0.0, 1.0)
    width: int = 640
    height: int = 480
    fx: float = 616.365
    fy: float = 616.203
    cx: float = 310.259
    cy: float = 310.259
    near: float = 0.01
    far: float = 10.0
    rotation: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        pos = _vec3(self.position, "position")
        object.__setattr__(self, "position", tuple(pos.tolist()))
        if (self.target is None) == (self.quat is None):
            raise ValueError("CameraConfig needs exactly one of target (look-at) or quat (orientation)")
        for name in ("width", "height"):
            check_int(name, getattr(self, name), 1)
        for name in ("fx", "fy", "cx", "cy", "near", "far"):
            if not np.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be finite, got {getattr(self, name)!r}")
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"focal lengths must be > 0, got fx={self.fx}, fy={self.fy}")
        if not 0 < self.near < self.far:
            raise ValueError(f"need 0 < near < far, got near={self.near}, far={self.far}")
        if self.target is not None:
            target = _vec3(self.target, "target")
            object.__setattr__(self, "target", tuple(target.tolist()))
            rot = _look_at(pos, target, _vec3(self.up, "up"))
        else:
            q = np.asarray(self.quat, dtype=np.float64)
            if q.shape != (4,) or not np.isfinite(q).all() or np.linalg.norm(q) < 1e-12:
                raise ValueError(f"quat must be 4 finite numbers (w, x, y, z), not all zero; got {self.quat!r}")
            q = q / np.linalg.norm(q)
            object.__setattr__(self, "quat", tuple(q.tolist()))
            rot = quat_to_rotation(q)
        rot.setflags(write=False)
        object.__setattr__(self, "rotation", rot)

    @classmethod
    def mpinets(cls, scene_type: str = "tabletop", **overrides) -> "CameraConfig":
        """The spec's depth camera for a scene family, looking at the workspace centre WORKSPACE_TARGET."""
        if scene_type not in MPINETS_CAMERA_POSITIONS:
            raise ValueError(f"scene_type must be one of {tuple(MPINETS_CAMERA_POSITIONS)}, got {scene_type!r}")
        kwargs = {"position": MPINETS_CAMERA_POSITIONS[scene_type], "target": WORKSPACE_TARGET, **overrides}
        return cls(**kwargs)

    @property
    def world_T_camera(self) -> np.ndarray:
        """(4, 4) pose of the camera (OpenCV axes) in the world frame."""
        out = np.eye(4)
        out[:3, :3], out[:3, 3] = self.rotation, self.position
        return out

    def with_pose(self, position: np.ndarray, rotation: np.ndarray) -> "CameraConfig":
        """The same camera at another pose (rotation (3, 3), world ← camera)."""
        return replace(self, position=tuple(np.asarray(position, float).tolist()), target=None,
                       quat=tuple(_matrix_quat(rotation).tolist()))

    def view_matrix(self) -> list[float]:
        """OpenGL view matrix for pybullet (16 floats, column-major)."""
        cam_T_world = np.linalg.inv(self.world_T_camera)
        return (np.diag([1.0, -1.0, -1.0, 1.0]) @ cam_T_world).T.reshape(-1).tolist()

    def projection_matrix(self) -> list[float]:
        """OpenGL projection matrix for pybullet (16 floats, column-major) from the intrinsics (module doc)."""
        W, H, n, f = self.width, self.height, self.near, self.far
        proj = np.zeros((4, 4))
        proj[0, 0], proj[0, 2] = 2 * self.fx / W, 1 - 2 * self.cx / W
        proj[1, 1], proj[1, 2] = 2 * self.fy / H, 2 * (self.cy + 1) / H - 1
        proj[2, 2], proj[2, 3] = -(f + n) / (f - n), -2 * f * n / (f - n)
        proj[3, 2] = -1.0
        return proj.T.reshape(-1).tolist()


def _matrix_quat(rot: np.ndarray) -> np.ndarray:
    """(3, 3) rotation → unit quaternion (w, x, y, z)."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(np.asarray(rot, dtype=np.float64)).as_quat()
    return np.array([w, x, y, z])


@dataclass(frozen=True)
class NoiseModel:
    """Depth-sensor artefacts (module doc); every rate 0 (the default) is the noiseless sensor.

    depth_sigma (m) + depth_sigma_quadratic (1/m) · z²: std of the Gaussian depth noise; dropout: probability
    a pixel returns nothing; edge_rate: probability a discontinuity pixel is affected, edge_mode "drop" or
    "smear", edge_threshold (m): the depth jump that makes an edge; position_jitter (m, per axis) and
    rotation_jitter (rad, per axis of a rotation vector): std of the camera pose error.
    """

    depth_sigma: float = 0.0
    depth_sigma_quadratic: float = 0.0
    dropout: float = 0.0
    edge_rate: float = 0.0
    edge_mode: str = "drop"
    edge_threshold: float = 0.03
    position_jitter: float = 0.0
    rotation_jitter: float = 0.0

    def __post_init__(self):
        for name in ("depth_sigma", "depth_sigma_quadratic", "position_jitter", "rotation_jitter"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"NoiseModel.{name} must be finite and >= 0, got {v!r}")
        for name in ("dropout", "edge_rate"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"NoiseModel.{name} must be a probability in [0, 1], got {v!r}")
        if self.edge_mode not in ("drop", "smear"):
            raise ValueError(f"NoiseModel.edge_mode must be 'drop' or 'smear', got {self.edge_mode!r}")
        if not (np.isfinite(self.edge_threshold) and self.edge_threshold > 0):
            raise ValueError(f"NoiseModel.edge_threshold must be > 0, got {self.edge_threshold!r}")

    @classmethod
    def realistic(cls) -> "NoiseModel":
        """An illustrative RealSense-like setting (not a calibration): σ = 1 mm + 2 mm·z², 2 % dropout,
        half the edge pixels smeared, 5 mm / 0.5° extrinsic error."""
        return cls(depth_sigma=0.001, depth_sigma_quadratic=0.002, dropout=0.02, edge_rate=0.5,
                   edge_mode="smear", position_jitter=0.005, rotation_jitter=np.deg2rad(0.5))

    def jitter(self, camera: CameraConfig, rng: np.random.Generator) -> CameraConfig:
        """The camera at a randomly perturbed pose (itself when both jitters are 0)."""
        if self.position_jitter == 0 and self.rotation_jitter == 0:
            return camera
        from scipy.spatial.transform import Rotation

        dp = rng.normal(0.0, self.position_jitter, 3)
        dr = Rotation.from_rotvec(rng.normal(0.0, self.rotation_jitter, 3)).as_matrix()
        return camera.with_pose(np.asarray(camera.position) + dp, dr @ camera.rotation)


def _edge_pixels(depth: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """(edge mask, smear target) of a depth image with +inf = no return. An edge pixel has a return and a
    4-neighbour without one or more than ``threshold`` away in depth; its smear target is the depth across
    its largest jump, +inf when it borders a pixel without a return."""
    padded = np.pad(depth, 1, mode="edge")
    neighbours = np.stack([padded[:-2, 1:-1], padded[2:, 1:-1], padded[1:-1, :-2], padded[1:-1, 2:]])
    finite, finite_nb = np.isfinite(depth), np.isfinite(neighbours)
    nb = np.where(finite_nb, neighbours, 0.0)
    jump = np.where(finite_nb, np.abs(nb - np.where(finite, depth, 0.0)), 0.0)
    void = ~finite_nb.all(0)
    edge = finite & (void | (jump > threshold).any(0))
    across = np.take_along_axis(nb, jump.argmax(0)[None], 0)[0]
    return edge, np.where(void, np.inf, across)


def apply_depth_noise(depth: np.ndarray, noise: NoiseModel | None, rng: np.random.Generator) -> np.ndarray:
    """A noisy copy of a metric depth image (H, W) (+inf = no return): edge artefacts, dropout, Gaussian noise."""
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth must be an (H, W) image, got shape {depth.shape}")
    if np.isnan(depth).any():
        raise ValueError("depth contains NaN (use +inf for pixels without a return)")
    out = depth.copy()
    if noise is None:
        return out
    if noise.edge_rate > 0:
        edge, across = _edge_pixels(depth, noise.edge_threshold)
        hit = edge & (rng.random(depth.shape) < noise.edge_rate)
        if noise.edge_mode == "drop":
            out[hit] = np.inf
        else:
            w = rng.random(depth.shape)[hit]
            out[hit] = depth[hit] + w * (across[hit] - depth[hit])  # +inf (dropped) next to no return
    if noise.dropout > 0:
        out[rng.random(depth.shape) < noise.dropout] = np.inf
    if noise.depth_sigma > 0 or noise.depth_sigma_quadratic > 0:
        finite = np.isfinite(out)
        z = out[finite]
        out[finite] = z + rng.normal(0.0, 1.0, z.shape) * (noise.depth_sigma + noise.depth_sigma_quadratic * z * z)
    return out


def render_depth(client_id: int, camera: CameraConfig, robot_id: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Render (depth (H, W) float64 metres along the optical axis, +inf = no return; segmentation (H, W) int
    pybullet body ids, −1 = background) with the TINY renderer. With ``robot_id``, its pixels have no return."""
    import pybullet as p

    if not isinstance(camera, CameraConfig):
        raise ValueError(f"camera must be a CameraConfig, got {type(camera).__name__}")
    W, H = camera.width, camera.height
    _, _, _, buffer, seg = p.getCameraImage(W, H, viewMatrix=camera.view_matrix(),
                                            projectionMatrix=camera.projection_matrix(),
                                            renderer=p.ER_TINY_RENDERER, physicsClientId=client_id)
    buffer = np.asarray(buffer, dtype=np.float64).reshape(H, W)
    seg = np.asarray(seg, dtype=np.int64).reshape(H, W)
    n, f = camera.near, camera.far
    with np.errstate(divide="ignore"):
        depth = np.where(buffer < 1.0, f * n / (f - (f - n) * buffer), np.inf)
    if robot_id is not None:
        depth[seg == robot_id] = np.inf
    return depth, seg


def depth_to_points(depth: np.ndarray, camera: CameraConfig, mask: np.ndarray | None = None) -> np.ndarray:
    """Back-project a depth image (H, W) to world-frame points (N, 3) float64, row-major pixel order.

    Kept: pixels with ``mask`` True (all if None) and near ≤ z ≤ far (so +inf / no return is dropped).
    """
    depth = np.asarray(depth, dtype=np.float64)
    H, W = camera.height, camera.width
    if depth.shape != (H, W):
        raise ValueError(f"depth has shape {depth.shape}, the camera's image is ({H}, {W})")
    if np.isnan(depth).any():
        raise ValueError("depth contains NaN (use +inf for pixels without a return)")
    keep = (depth >= camera.near) & (depth <= camera.far)
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != (H, W) or mask.dtype != bool:
            raise ValueError(f"mask must be a bool ({H}, {W}) array, got {mask.dtype} {mask.shape}")
        keep &= mask
    v, u = np.nonzero(keep)
    z = depth[v, u]
    cam = np.stack([(u - camera.cx) * z / camera.fx, (v - camera.cy) * z / camera.fy, z], axis=1)
    return cam @ camera.rotation.T + np.asarray(camera.position)


def partial_view_points(obstacles: Sequence[Cuboid | Cylinder], q, camera: CameraConfig,
                        noise: NoiseModel | None = None, rng: np.random.Generator | int | None = None,
                        verifier=None, mask_robot: bool = True) -> np.ndarray:
    """World-frame points (N, 3) float64 of what the camera sees of the scene with the robot at ``q`` (7,).

    The scene and robot are set in ``verifier``'s pybullet client (a :class:`raft_gym.sim.BulletVerifier`: its
    scene is replaced and its arm moved) or in a temporary low-detail :class:`BulletWorld` (the world of a
    verifier's ``client_id``). The depth image is rendered (from the jittered pose
    if the noise model asks), noised, the robot's pixels removed by segmentation (``mask_robot``) and
    back-projected with the nominal camera pose; points outside [near, far] are dropped.
    """
    import pybullet as p

    q = np.asarray(q.detach().cpu() if hasattr(q, "detach") else q, dtype=np.float64)
    if q.shape != (7,) or not np.isfinite(q).all():
        raise ValueError(f"q must be 7 finite joint angles, got shape {q.shape}")
    rng = np.random.default_rng(rng)
    world = BulletWorld(URDF_PATH) if verifier is None else None
    try:
        if world is not None:
            world.set_scene(obstacles)
            client, robot = world.client, world.robot
        else:
            verifier.set_scene(obstacles)
            client, robot = verifier.client_id, verifier.robot_id
        p.resetJointStatesMultiDof(robot, list(_ARM_JOINTS), [[x] for x in q.tolist()], physicsClientId=client)
        seen_from = noise.jitter(camera, rng) if noise is not None else camera
        depth, seg = render_depth(client, seen_from)
    finally:
        if world is not None:
            world.close()
    depth = apply_depth_noise(depth, noise, rng)
    return depth_to_points(depth, camera, mask=(seg != robot) if mask_robot else None)
