"""Observation point clouds: obstacle surface samples and the labelled (P, 4) observation (benchmark spec §5).

Obstacles (spec §5.2, [MPN] ``construct_mixed_point_cloud``, [GEO] ``geometrout`` samplers): zero-volume
primitives are dropped; obstacle i of surface area Aᵢ (cuboid 2(xy + xz + yz), cylinder 2πrh + 2πr²) gets
``nᵢ = ⌊Aᵢ / ΣA · N⌋ + 500`` surface samples; the pool is concatenated and N points are picked without
replacement. A cuboid sample picks a face ∝ its area, uniform on the face; a cylinder sample picks the side
(∝ 2πrh, uniform) or a cap (∝ πr² each) where, as upstream, the radius is ~U[0, r] and the angle ~U[0, 2π):
caps are denser near the axis (density ∝ 1/ρ), not area-uniform.

:func:`sample_obstacle_points` draws exactly that distribution without building the pool: a uniform
N-subset of the Σnᵢ pool slots fixes how many points each obstacle keeps (multivariate hypergeometric),
and pool samples are i.i.d. per obstacle, so only the N kept points are sampled.
:func:`surface_points` builds the pool itself (counts from :func:`obstacle_point_counts`).

Observation (spec §5.1): rows robot (label 0, ``RobotPointSampler`` at ``q_start``) → obstacles (1) →
target gripper (2, with ``target_points``), float32 xyz + label. With ``partial_view`` (a
:class:`~raft_gym.scene.camera.CameraConfig`) the obstacle rows are the camera's back-projected depth points
instead (robot pixels masked), resampled to ``num_obstacle``: without replacement when the camera saw at
least that many points, with replacement otherwise.
"""
from __future__ import annotations

import math
from dataclasses import fields
from functools import lru_cache
from typing import Sequence

import numpy as np
import torch

from raft_gym.robot.points import RobotPointSampler
from raft_gym.scene.camera import partial_view_points
from raft_gym.scene.primitives import Cuboid, Cylinder, Primitives, quat_to_matrix, quat_to_rotation
from raft_gym.validate import check_int

__all__ = ["POINTS_PER_OBSTACLE", "LABEL_ROBOT", "LABEL_OBSTACLE", "LABEL_TARGET", "surface_area",
           "obstacle_point_counts", "surface_points", "sample_obstacle_points", "sample_obstacle_points_batch",
           "observation_points", "observation_points_batch"]

POINTS_PER_OBSTACLE = 500  # the upstream floor added to every obstacle's area share
LABEL_ROBOT, LABEL_OBSTACLE, LABEL_TARGET = 0, 1, 2


def _as_obstacles(obstacles) -> list[Cuboid | Cylinder]:
    if isinstance(obstacles, Primitives):
        if obstacles.batch_ndim != 0:
            raise ValueError(f"expected one scene, got Primitives of batch shape {tuple(obstacles.batch_shape)}")
        return obstacles.to_obstacles()
    obstacles = list(obstacles)
    bad = sorted({type(o).__name__ for o in obstacles if not isinstance(o, (Cuboid, Cylinder))})
    if bad:
        raise ValueError(f"obstacles must be Cuboid or Cylinder, got {bad}")
    return obstacles


def surface_area(o: Cuboid | Cylinder) -> float:
    """Cuboid 2(xy + xz + yz); cylinder 2πrh + 2πr²."""
    if isinstance(o, Cuboid):
        x, y, z = o.dims
        return float(2 * (x * y + x * z + y * z))
    return float(2 * np.pi * o.radius * (o.height + o.radius))


def obstacle_point_counts(obstacles: Sequence[Cuboid | Cylinder], num_points: int = 4096
                          ) -> tuple[list[Cuboid | Cylinder], np.ndarray]:
    """(non-zero-volume obstacles in order, their pool counts ⌊Aᵢ/ΣA · N⌋ + 500 (int64))."""
    num_points = check_int("num_points", num_points, 1)
    kept = [o for o in _as_obstacles(obstacles) if not o.is_zero_volume]
    if not kept:
        raise ValueError("the scene has no obstacle with non-zero volume to sample points on")
    areas = np.array([surface_area(o) for o in kept])
    return kept, np.floor(areas / areas.sum() * num_points).astype(np.int64) + POINTS_PER_OBSTACLE


def _local_samples(xp, is_cyl, dims, radius, height, u):
    """Surface samples (..., 3) in primitive frames from uniforms u (..., 5) and per-point parameters; ``xp`` is
    numpy or torch (same code for both).

    Cuboid (full ``dims``): axis k with probability ∝ the area of its two faces, side by u₁, the other two
    coordinates uniform. Cylinder: side with probability h/(h + r) (= 2πrh / A), else a cap (side by u₁),
    angle 2πu₂, cap radius r·u₃.
    """
    dx, dy, dz = dims[..., 0], dims[..., 1], dims[..., 2]
    a0, a1 = dy * dz, dy * dz + dx * dz
    x = u[..., 0] * (a1 + dx * dy)
    axis = (x >= a0) * 1 + (x >= a1) * 1
    sign = xp.where(u[..., 1] < 0.5, -1.0, 1.0)
    box = [xp.where(axis == k, sign * dims[..., k] / 2, (u[..., 2 + k] - 0.5) * dims[..., k]) for k in range(3)]
    side = u[..., 0] * (height + radius) < height
    theta = 2 * math.pi * u[..., 2]
    rho = xp.where(side, radius, radius * u[..., 3])
    z = xp.where(side, (u[..., 4] - 0.5) * height, sign * height / 2)
    cyl = [rho * xp.cos(theta), rho * xp.sin(theta), z]
    return xp.stack([xp.where(is_cyl, c, b) for c, b in zip(cyl, box)], -1)


def _obstacle_arrays(obstacles: list[Cuboid | Cylinder]) -> dict[str, np.ndarray]:
    """Per-obstacle float64 parameters (K, …) for :func:`_local_samples` and the pose."""
    cyl = np.array([isinstance(o, Cylinder) for o in obstacles])
    return {
        "is_cyl": cyl,
        "dims": np.array([np.zeros(3) if c else o.dims for o, c in zip(obstacles, cyl)]),
        "radius": np.array([o.radius if c else 0.0 for o, c in zip(obstacles, cyl)]),
        "height": np.array([o.height if c else 0.0 for o, c in zip(obstacles, cyl)]),
        "rot": quat_to_rotation(np.array([o.quat for o in obstacles])),
        "center": np.array([o.center for o in obstacles]),
    }


def _sample_owned(xp, params: dict, owner, u):
    """World-frame surface points, point j on obstacle owner[j] (numpy or torch, per ``xp``)."""
    g = {k: v[owner] for k, v in params.items()}
    local = _local_samples(xp, g["is_cyl"], g["dims"], g["radius"], g["height"], u)
    return (g["rot"] @ local[..., None])[..., 0] + g["center"]


def surface_points(obstacles: Sequence[Cuboid | Cylinder], counts, rng: np.random.Generator | int | None = None
                   ) -> np.ndarray:
    """(Σ counts, 3) float64: counts[i] samples on obstacle i's surface, grouped by obstacle in order."""
    obstacles = _as_obstacles(obstacles)
    counts = np.asarray(counts)
    if counts.shape != (len(obstacles),) or not np.issubdtype(counts.dtype, np.integer) or (counts < 0).any():
        raise ValueError(f"counts must be {len(obstacles)} non-negative ints, got {counts!r}")
    if any(o.is_zero_volume for o, n in zip(obstacles, counts) if n > 0):
        raise ValueError("cannot sample the surface of a zero-volume primitive")
    rng = np.random.default_rng(rng)
    if counts.sum() == 0:
        return np.zeros((0, 3))
    owner = np.repeat(np.arange(len(obstacles)), counts)
    return _sample_owned(np, _obstacle_arrays(obstacles), owner, rng.random((len(owner), 5)))


def sample_obstacle_points(obstacles: Sequence[Cuboid | Cylinder], num_points: int = 4096,
                           rng: np.random.Generator | int | None = None) -> np.ndarray:
    """(num_points, 3) float64 obstacle surface points, the upstream pool-and-subsample rule (module doc)."""
    kept, counts = obstacle_point_counts(obstacles, num_points)
    rng = np.random.default_rng(rng)
    slots = rng.choice(int(counts.sum()), size=num_points, replace=False)
    owner = np.searchsorted(np.cumsum(counts), slots, side="right")
    return _sample_owned(np, _obstacle_arrays(kept), owner, rng.random((num_points, 5)))


def sample_obstacle_points_batch(prims: Primitives, num_points: int = 4096,
                                 generator: torch.Generator | None = None) -> torch.Tensor:
    """(..., num_points, 3) obstacle points for a batch of scenes (same rule as :func:`sample_obstacle_points`),
    dtype and device of ``prims``. Pool counts are computed in float64; the random draws use ``generator``."""
    if not isinstance(prims, Primitives):
        raise ValueError(f"prims must be a Primitives, got {type(prims).__name__}")
    num_points = check_int("num_points", num_points, 1)
    batch = prims.batch_shape
    p = Primitives.stack([prims]) if prims.batch_ndim == 0 else Primitives(
        **{f.name: getattr(prims, f.name).flatten(0, prims.batch_ndim - 1) for f in fields(prims)})
    B, C, Y = p.cuboid_mask.shape[0], p.cuboid_mask.shape[1], p.cylinder_mask.shape[1]
    dev, dt = p.device, p.dtype
    rand_dev = generator.device if generator is not None else dev
    zeros3, zeros = p.cuboid_dims.new_zeros(B, Y, 3), p.cuboid_dims.new_zeros(B, C)
    params = {
        "is_cyl": torch.cat([torch.zeros(B, C, dtype=torch.bool, device=dev),
                             torch.ones(B, Y, dtype=torch.bool, device=dev)], 1),
        "dims": torch.cat([p.cuboid_dims, zeros3], 1),
        "radius": torch.cat([zeros, p.cylinder_radii], 1),
        "height": torch.cat([zeros, p.cylinder_heights], 1),
        "rot": quat_to_matrix(torch.nn.functional.normalize(torch.cat([p.cuboid_quats, p.cylinder_quats], 1), dim=-1)),
        "center": torch.cat([p.cuboid_centers, p.cylinder_centers], 1),
    }
    d, r, h = params["dims"].double(), params["radius"].double(), params["height"].double()
    cub_area = 2 * (d[..., 0] * d[..., 1] + d[..., 0] * d[..., 2] + d[..., 1] * d[..., 2])
    area = torch.where(params["is_cyl"], 2 * torch.pi * r * (h + r), cub_area)
    volume = torch.where(params["is_cyl"], r * r * h, d.prod(-1))
    valid = torch.cat([p.cuboid_mask, p.cylinder_mask], 1) & (volume > 0)
    area = torch.where(valid, area, torch.zeros_like(area))
    total = area.sum(1, keepdim=True)
    if (total <= 0).any():
        raise ValueError("a scene of the batch has no obstacle with non-zero volume to sample points on")
    counts = torch.where(valid, torch.floor(area / total * num_points).long() + POINTS_PER_OBSTACLE, 0)
    ends = counts.cumsum(1)                                                       # (B, K)
    slots = torch.arange(int(ends[:, -1].max()), device=dev)
    keys = torch.rand(B, len(slots), generator=generator, device=rand_dev).to(dev)
    keys = torch.where(slots < ends[:, -1:], keys, torch.full_like(keys, -1.0))
    chosen = keys.topk(num_points, dim=1).indices                                  # uniform subset of each pool
    owner = torch.searchsorted(ends, chosen, right=True)                           # (B, N)
    u = torch.rand(B, num_points, 5, generator=generator, device=rand_dev)
    flat = {k: v.flatten(0, 1) for k, v in params.items()}
    offset = (torch.arange(B, device=dev) * (C + Y)).unsqueeze(1)
    pts = _sample_owned(torch, flat, owner + offset, u.to(device=dev, dtype=dt))
    return pts.reshape(*batch, num_points, 3)


@lru_cache(maxsize=1)
def _default_sampler() -> RobotPointSampler:
    return RobotPointSampler()


def _pose_matrix(goal_pose, dtype: torch.dtype, device) -> torch.Tensor:
    """(4, 4) or (7,) = xyz + quaternion (w, x, y, z) → (4, 4) tensor."""
    g = torch.as_tensor(np.asarray(goal_pose.detach().cpu() if isinstance(goal_pose, torch.Tensor) else goal_pose,
                                   dtype=np.float64))
    if g.shape == (7,):
        if not torch.isfinite(g).all() or g[3:].norm() < 1e-12:
            raise ValueError("goal_pose (7,) must be finite with a non-zero quaternion (w, x, y, z)")
        m = torch.eye(4, dtype=torch.float64)
        m[:3, :3], m[:3, 3] = quat_to_matrix(g[3:] / g[3:].norm()), g[:3]
        g = m
    elif g.shape != (4, 4):
        raise ValueError(f"goal_pose must be a (4, 4) matrix or (7,) xyz + wxyz, got shape {tuple(g.shape)}")
    return g.to(dtype=dtype, device=device)


def _labelled(parts: list[tuple[torch.Tensor, int]]) -> torch.Tensor:
    return torch.cat([torch.cat([x, x.new_full((*x.shape[:-1], 1), float(lab))], -1) for x, lab in parts], -2)


def observation_points(obstacles: Sequence[Cuboid | Cylinder], q_start, goal_pose=None, *, num_robot: int = 2048,
                       num_obstacle: int = 4096, num_target: int = 128, target_points: bool = False,
                       rng: np.random.Generator | int | None = None, sampler: RobotPointSampler | None = None,
                       partial_view=None, noise=None, verifier=None) -> np.ndarray:
    """(num_robot + num_obstacle [+ num_target], 4) float32 observation: xyz + label, robot → obstacles → target.

    ``q_start`` (7,) rad; ``goal_pose`` (4, 4) or (7,) (needed with ``target_points``); ``partial_view`` a
    CameraConfig for the depth-camera obstacle rows, with optional ``noise`` (NoiseModel) and a reusable
    ``verifier`` (BulletVerifier). Deterministic in ``rng`` (robot and target subsets use a torch generator
    seeded from it).
    """
    sampler = _default_sampler() if sampler is None else sampler
    rng = np.random.default_rng(rng)
    num_robot, num_obstacle = check_int("num_robot", num_robot, 1), check_int("num_obstacle", num_obstacle, 1)
    q = torch.as_tensor(np.asarray(q_start.detach().cpu() if isinstance(q_start, torch.Tensor) else q_start,
                                   dtype=np.float64), device=sampler.device)
    if q.shape != (7,):
        raise ValueError(f"q_start must have shape (7,), got {tuple(q.shape)}")
    if target_points and goal_pose is None:
        raise ValueError("target_points=True needs a goal_pose")
    gen = torch.Generator(device=sampler.device).manual_seed(int(rng.integers(0, 2**63 - 1)))
    robot = sampler.robot_points(q, num_robot, generator=gen)
    if partial_view is None:
        obstacle = sample_obstacle_points(obstacles, num_obstacle, rng)
    else:
        seen = partial_view_points(_as_obstacles(obstacles), q.cpu().numpy(), partial_view, noise=noise, rng=rng,
                                   verifier=verifier)
        if len(seen) == 0:
            raise ValueError("the camera sees no obstacle point (check its pose and the scene)")
        obstacle = seen[rng.choice(len(seen), num_obstacle, replace=len(seen) < num_obstacle)]
    parts = [(robot, LABEL_ROBOT), (torch.as_tensor(obstacle, dtype=torch.float64, device=sampler.device),
                                    LABEL_OBSTACLE)]
    if target_points:
        pose = _pose_matrix(goal_pose, torch.float64, sampler.device)
        target = sampler.gripper_points(pose, check_int("num_target", num_target, 1), generator=gen)
        parts.append((target, LABEL_TARGET))
    return _labelled(parts).to(torch.float32).cpu().numpy()


def observation_points_batch(prims: Primitives, q_start: torch.Tensor, goal_pose: torch.Tensor | None = None, *,
                             num_robot: int = 2048, num_obstacle: int = 4096, num_target: int = 128,
                             target_points: bool = False, generator: torch.Generator | None = None,
                             sampler: RobotPointSampler | None = None) -> torch.Tensor:
    """Batched full-view observation (B, P, 4) for scenes ``prims`` (B,), ``q_start`` (B, 7), ``goal_pose``
    (B, 4, 4); dtype / device follow ``q_start`` (the sampler must live on that device)."""
    sampler = _default_sampler() if sampler is None else sampler
    if not isinstance(q_start, torch.Tensor) or q_start.ndim != 2 or q_start.shape[-1] != 7:
        raise ValueError(f"q_start must be a (B, 7) tensor, got {getattr(q_start, 'shape', type(q_start))}")
    if prims.batch_ndim != 1 or prims.batch_shape[0] != q_start.shape[0]:
        raise ValueError(f"prims batch shape {tuple(prims.batch_shape)} must be ({q_start.shape[0]},)")
    parts = [(sampler.robot_points(q_start, check_int("num_robot", num_robot, 1), generator=generator), LABEL_ROBOT),
             (sample_obstacle_points_batch(prims.to(q_start.device, q_start.dtype), num_obstacle, generator),
              LABEL_OBSTACLE)]
    if target_points:
        if goal_pose is None or tuple(goal_pose.shape) != (q_start.shape[0], 4, 4):
            raise ValueError(f"target_points=True needs goal_pose of shape ({q_start.shape[0]}, 4, 4)")
        parts.append((sampler.gripper_points(goal_pose.to(q_start.dtype), check_int("num_target", num_target, 1),
                                             generator=generator), LABEL_TARGET))
    return _labelled(parts)
