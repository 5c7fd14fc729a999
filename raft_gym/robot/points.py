"""Fixed surface points on the Panda, posed by batched FK: the robot and target-gripper point clouds.

Benchmark spec §5.2 (robofin ``FrankaSampler``): 4096 points are sampled once on the *visual* meshes of the 11
links with geometry (link0 … link7, hand, both fingers; the base link is included), each stored in its link's
frame. Every call poses them with :func:`raft_gym.robot.link_poses` (fingers at ``FINGER_OPENING``) and keeps a
random subset (2048 by default). The target cloud is the hand + finger subset expressed in the ``right_gripper``
frame, moved to the target pose (128 points by default): a gripper-shaped cloud.

The points live in ``data/robot_surface_points.npz``, made by ``scripts/sample_robot_points.py`` with
:func:`sample_surface_points` (seeded). Points are allotted to links ∝ the area of each mesh's oriented bounding
box, as robofin does (this reproduces robofin's per-link counts to within a few points), and drawn uniformly by
area on the mesh triangles (trimesh). pybullet_data ships no visual mesh for link0 and link7: its URDF uses the
collision meshes as their visuals, and so do we. The URDF visual ``<origin>`` (only the right finger has one,
a π turn about z) is applied, so every point is in its link's frame.
"""
from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch

from raft_gym.robot.franka import FINGER_OPENING, LINK_NAMES, NEUTRAL, URDF_PATH, check_q, fk, link_poses
from raft_gym.validate import check_int

__all__ = ["DATA_PATH", "SURFACE_LINK_NAMES", "GRIPPER_LINK_NAMES", "RobotPointSampler", "link_visual_meshes",
           "sample_surface_points", "load_surface_points"]

DATA_PATH = Path(__file__).parent / "data" / "robot_surface_points.npz"
SURFACE_LINK_NAMES = tuple(name for name in LINK_NAMES if name != "panda_link8")  # link8 has no geometry
GRIPPER_LINK_NAMES = ("panda_hand", "panda_leftfinger", "panda_rightfinger")


def _origin_matrix(origin: ET.Element | None) -> np.ndarray:
    """4×4 of a URDF ``<origin xyz rpy>``: Trans(xyz) · Rz(yaw) Ry(pitch) Rx(roll)."""
    m = np.eye(4)
    if origin is None:
        return m
    x, y, z = (float(v) for v in origin.get("xyz", "0 0 0").split())
    r, p, w = (float(v) for v in origin.get("rpy", "0 0 0").split())
    cr, sr, cp, sp, cw, sw = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(w), math.sin(w)
    m[:3, :3] = [[cw * cp, cw * sp * sr - sw * cr, cw * sp * cr + sw * sr],
                 [sw * cp, sw * sp * sr + cw * cr, sw * sp * cr - cw * sr],
                 [-sp, cp * sr, cp * cr]]
    m[:3, 3] = (x, y, z)
    return m


def link_visual_meshes() -> dict:
    """``{link name: trimesh.Trimesh}`` of each link's URDF visual mesh, in the link's frame (origin applied)."""
    import trimesh

    root = ET.parse(URDF_PATH).getroot()
    meshes = {}
    for link in root.findall("link"):
        name, visual = link.get("name"), link.find("visual")
        if name not in SURFACE_LINK_NAMES or visual is None:
            continue
        geometry = visual.find("geometry/mesh")
        path = URDF_PATH.parent / geometry.get("filename").replace("package://", "")
        mesh = trimesh.load(path, force="mesh", process=False)
        if geometry.get("scale"):
            mesh.apply_scale([float(v) for v in geometry.get("scale").split()])
        mesh.apply_transform(_origin_matrix(visual.find("origin")))
        meshes[name] = mesh
    missing = set(SURFACE_LINK_NAMES) - set(meshes)
    if missing:
        raise RuntimeError(f"no visual mesh in {URDF_PATH} for {sorted(missing)}")
    return {name: meshes[name] for name in SURFACE_LINK_NAMES}


def _largest_remainder(weights: np.ndarray, total: int) -> np.ndarray:
    """Integer counts summing to ``total``, ∝ weights (floor, then +1 to the largest fractional parts)."""
    share = weights / weights.sum() * total
    counts = np.floor(share).astype(np.int64)
    order = np.argsort(-(share - counts), kind="stable")
    counts[order[: total - counts.sum()]] += 1
    return counts


def sample_surface_points(num_points: int = 4096, seed: int = 0) -> dict[str, np.ndarray]:
    """Sample the stored point set (what ``scripts/sample_robot_points.py`` saves), deterministic in ``seed``.

    Returns ``points`` (P, 3) float32 in link frames, grouped by link in SURFACE_LINK_NAMES order;
    ``link_index`` (P,) uint8 into ``link_names``; ``gripper_points`` (M, 3) float32, the hand + finger points
    in the right_gripper frame (fingers at FINGER_OPENING); ``gripper_source`` (M,) int64, their rows in
    ``points``; and ``counts``, ``seed``, ``finger_opening``.
    """
    import trimesh

    meshes = link_visual_meshes()
    obb_area = np.array([m.bounding_box_oriented.area for m in meshes.values()])
    counts = _largest_remainder(obb_area, num_points)
    rng = np.random.default_rng(seed)
    points, link_index = [], []
    for i, (mesh, count) in enumerate(zip(meshes.values(), counts)):
        pts, _ = trimesh.sample.sample_surface(mesh, int(count), seed=rng)
        points.append(pts)
        link_index.append(np.full(int(count), i, dtype=np.uint8))
    points64, link_index = np.concatenate(points), np.concatenate(link_index)

    # right_gripper ← link transforms are constant (hand rigid on link8, fingers fixed): read them at NEUTRAL.
    poses = link_poses(NEUTRAL)
    gripper_inv = torch.linalg.inv(fk(NEUTRAL))
    gripper_pts, source = [], []
    for name in GRIPPER_LINK_NAMES:
        rows = np.flatnonzero(link_index == SURFACE_LINK_NAMES.index(name))
        rel = (gripper_inv @ poses[name]).numpy()
        gripper_pts.append(points64[rows] @ rel[:3, :3].T + rel[:3, 3])
        source.append(rows)
    return {
        "points": points64.astype(np.float32), "link_index": link_index,
        "link_names": np.array(SURFACE_LINK_NAMES), "counts": counts,
        "gripper_points": np.concatenate(gripper_pts).astype(np.float32),
        "gripper_source": np.concatenate(source), "seed": np.int64(seed),
        "finger_opening": np.float64(FINGER_OPENING),
    }


@lru_cache(maxsize=4)
def load_surface_points(path: str | Path = DATA_PATH) -> dict[str, np.ndarray]:
    """The stored arrays (read once per path; treat them as read-only)."""
    with np.load(path, allow_pickle=False) as data:
        out = {key: data[key] for key in data.files}
    if tuple(out["link_names"]) != SURFACE_LINK_NAMES:
        raise ValueError(f"{path}: link_names {tuple(out['link_names'])} != {SURFACE_LINK_NAMES}")
    if np.any(np.diff(out["link_index"].astype(np.int64)) < 0):
        raise ValueError(f"{path}: points must be grouped by link")
    return out


def _check_count(value, total: int, name: str) -> int | None:
    if value is None:
        return None
    return check_int(name, value, 1, total)


def _check_pose(pose: torch.Tensor, name: str = "target_pose") -> torch.Tensor:
    """Validate (..., 4, 4) rigid transforms: floating, finite, rotation orthonormal with det +1, last row 0 0 0 1."""
    if not isinstance(pose, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(pose).__name__}")
    if pose.ndim < 2 or pose.shape[-2:] != (4, 4):
        raise ValueError(f"{name} must have shape (..., 4, 4), got {tuple(pose.shape)}")
    if not pose.is_floating_point():
        raise ValueError(f"{name} must be a floating tensor, got dtype {pose.dtype}")
    if not torch.isfinite(pose).all():
        raise ValueError(f"{name} contains NaN or inf")
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=pose.dtype, device=pose.device)
    if not torch.allclose(pose[..., 3, :], bottom.expand_as(pose[..., 3, :]), atol=1e-6):
        raise ValueError(f"{name} must have last row (0, 0, 0, 1)")
    rot = pose[..., :3, :3]
    eye = torch.eye(3, dtype=pose.dtype, device=pose.device)
    if (rot @ rot.transpose(-1, -2) - eye).abs().max() > 1e-3 or (torch.linalg.det(rot) < 0).any():
        raise ValueError(f"{name} rotation block must be orthonormal with determinant +1")
    return pose


class RobotPointSampler:
    """Robot and target-gripper point clouds from the stored surface points (loaded once, kept on ``device``).

    Inputs must be on ``device``; outputs follow the input's dtype. With a seeded ``torch.Generator`` (on any
    device) the random subsets are reproducible; each batch element gets its own subset, without replacement.
    """

    def __init__(self, device: torch.device | str = "cpu", path: str | Path = DATA_PATH):
        data = load_surface_points(path)
        self.points = torch.as_tensor(data["points"]).to(device)  # (P, 3) float32, link frames
        self.device = self.points.device
        self.link_index = torch.as_tensor(data["link_index"].astype(np.int64), device=self.device)
        self.gripper_points_rg = torch.as_tensor(data["gripper_points"]).to(self.device)  # (M, 3), right_gripper
        counts = np.bincount(data["link_index"], minlength=len(SURFACE_LINK_NAMES))
        stops = np.cumsum(counts)
        self.link_slices = {name: slice(int(stop - n), int(stop)) for name, n, stop in
                            zip(SURFACE_LINK_NAMES, counts, stops)}

    @property
    def num_robot_points(self) -> int:
        return self.points.shape[0]

    @property
    def num_gripper_points(self) -> int:
        return self.gripper_points_rg.shape[0]

    def _check_device(self, x: torch.Tensor, name: str) -> None:
        if x.device != self.device:
            raise ValueError(f"{name} is on {x.device} but the sampler's points are on {self.device}")

    def _subset(self, cloud: torch.Tensor, num_points: int | None, generator: torch.Generator | None) -> torch.Tensor:
        """``num_points`` distinct random rows of ``cloud`` (..., P, 3) per batch element (all rows if None)."""
        if num_points is None:
            return cloud
        batch, total = cloud.shape[:-2], cloud.shape[-2]
        rand_device = generator.device if generator is not None else cloud.device
        keys = torch.rand(*batch, total, generator=generator, device=rand_device)
        idx = keys.topk(num_points, dim=-1).indices.to(cloud.device)  # uniform subset, in random order
        return torch.gather(cloud, -2, idx[..., None].expand(*idx.shape, 3))

    def robot_points(self, q: torch.Tensor, num_points: int | None = 2048,
                     generator: torch.Generator | None = None) -> torch.Tensor:
        """(..., num_points, 3) surface points of the robot at ``q`` (..., 7) in the base frame, a random subset
        of the stored points per batch element (``num_points=None``: all of them, in stored order)."""
        check_q(q)
        self._check_device(q, "q")
        num_points = _check_count(num_points, self.num_robot_points, "num_points")
        poses = link_poses(q)
        local = self.points.to(q.dtype)
        parts = []
        for name, rows in self.link_slices.items():
            pose = poses[name]
            parts.append(torch.matmul(local[rows], pose[..., :3, :3].transpose(-1, -2)) + pose[..., None, :3, 3])
        return self._subset(torch.cat(parts, dim=-2), num_points, generator)

    def gripper_points(self, target_pose: torch.Tensor, num_points: int | None = 128,
                       generator: torch.Generator | None = None) -> torch.Tensor:
        """(..., num_points, 3) gripper-shaped cloud (hand + fingers at FINGER_OPENING) with its right_gripper frame
        at ``target_pose`` (..., 4, 4), a random subset per batch element (``None``: all, in stored order)."""
        _check_pose(target_pose)
        self._check_device(target_pose, "target_pose")
        num_points = _check_count(num_points, self.num_gripper_points, "num_points")
        local = self.gripper_points_rg.to(target_pose.dtype)
        cloud = torch.matmul(local, target_pose[..., :3, :3].transpose(-1, -2)) + target_pose[..., None, :3, 3]
        return self._subset(cloud, num_points, generator)
