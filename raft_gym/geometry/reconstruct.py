"""Collision geometry reconstructed from an observed point cloud only (no primitives, no privileged model).

The observed obstacle points p_j (label 1 of the env's observation; robot points, label 0, and target-gripper
points, label 2, are not obstacles) are the whole scene model. For a robot collision sphere (c, r)

    clearance(c, r) = min_j ‖c − p_j‖ − r − margin                (negative = the sphere reaches the cloud)

and for a configuration q the minimum over the robot's non-base collision spheres
(:func:`raft_gym.robot.spheres.load_collision_spheres`, centres from the link poses as in
:mod:`raft_gym.geometry.clearance`); for a trajectory the minimum over its waypoints.

**Why distance to surface points suffices.** Samples lie on the obstacle surfaces, so the distance to the nearest
sample is never below the true distance to the surface: for a sphere outside every obstacle, the cloud clearance
is ≥ the true clearance (with ``margin = 0`` a truly free configuration is never flagged, up to the observation's
noise). The cloud has no inside, so a sphere centre deep inside an obstacle can look free; but trajectories start
free (q_start is a collision-free observation), and a continuous motion into an obstacle must first bring some
sphere onto its surface. Let ε be the covering radius of the samples (every surface point within ε of a sample;
a few cm for the env's 4096 points, see below) and δ the largest displacement of a sphere centre between checked
configurations. A centre crossing the surface is within δ/2 of the crossing point at the nearest checked
configuration, hence within ε + δ/2 of a sample, and is flagged when ε + δ/2 < r + margin. A shallow contact
(the centre stays outside, penetration depth t, locally flat surface) has a sample within √((r − t)² + ε²) of the
centre, so it is flagged once t > r − √((r + margin)² − ε²) ≈ (ε² − 2 r·margin) / 2r (≈ 4 mm for ε = 2 cm,
r = 5 cm, margin 0; every contact for margin ≥ ε² / 2r). ``margin`` thus trades missed grazes for false alarms
near surfaces, and ``densify`` (sub-steps per waypoint interval) bounds δ.
Thin obstacles are covered the same way: their two faces are sampled.

Measured on the bundled ``mini`` split (4096 obstacle points): nearest-neighbour spacing of the samples has median
≈ 1.2-1.9 cm and 90th percentile ≈ 2-4.5 cm depending on the scene family.

**Backends** (exact nearest-neighbour distance, both):

* ``"kdtree"`` — scipy ``cKDTree`` on the CPU (built once per cloud, < 2 ms for 4096 points; queries use
  ``torch.get_num_threads()`` workers), queried with a distance upper bound when the caller only needs
  clearances up to ``max_clearance``: the search then prunes everything farther. Measured on the 102k sphere
  centres of 40 candidate trajectories (50 waypoints × 51 spheres) of mini-split problems, one thread:
  15-37 ms CPU with the bound r_max + margin (≈ 0.2-0.4 µs per far query, 0.5-0.75 µs per near one),
  3-10× that without a bound;
* ``"cdist"`` — chunked ``torch.cdist`` against all points on the points' device (the choice on CUDA), followed by
  an exact recomputation of the distance to the arg-min point (the matmul form loses precision near zero).
  On this CPU it is 40-100× slower than the bounded kd-tree (400M distances for the workload above).

``"auto"`` picks kdtree on CPU and cdist on CUDA. Measured alternatives that lost on this 2-core CPU: a voxel
distance grid (scipy ``distance_transform_edt`` at 2 cm over the swept region: 30-120 ms to build, and only
voxel-accurate), an exact truncated grid splatted in torch (0.4 s to build) and a two-level sphere hierarchy
(link bounding spheres first: ~10 % faster, not worth the code). A dilated-occupancy pre-cull was not built:
from the per-query costs above, its build and lookup would cost about what skipping the cheap far queries saves.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from raft_gym.robot.franka import check_q
from raft_gym.robot.spheres import SphereModel, load_collision_spheres
from raft_gym.scene.pointcloud import LABEL_OBSTACLE, LABEL_ROBOT, LABEL_TARGET
from raft_gym.validate import check_choice, check_int, check_number, check_positive

__all__ = ["BACKENDS", "PointCloudGeometry", "TrajectoryCollision", "configuration_clearance", "endpoint_floor",
           "trajectory_collision", "densify_trajectories"]

BACKENDS = ("auto", "kdtree", "cdist")
CDIST_CHUNK = {"cpu": 4096, "cuda": 1 << 16}  # query points per cdist tile (a tile holds chunk · P distances)


def _as_tensor(x, name: str, trailing: int | None, device=None, dtype=None) -> torch.Tensor:
    if isinstance(x, np.ndarray):
        x = torch.from_numpy(x)
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name} must be a numpy array or torch tensor, got {type(x).__name__}")
    if not x.is_floating_point():
        raise ValueError(f"{name} must be floating point, got {x.dtype}")
    if trailing is not None and (x.ndim < 1 or x.shape[-1] != trailing):
        raise ValueError(f"{name} must have shape (..., {trailing}), got {tuple(x.shape)}")
    if not torch.isfinite(x).all():
        raise ValueError(f"{name} contains NaN or inf")
    return x.to(device=device if device is not None else x.device, dtype=dtype or x.dtype)


def _check_distance(name: str, value, allow_none: bool = True) -> float | None:
    if value is None and allow_none:
        return None
    return check_number(name, value, minimum=0)


class PointCloudGeometry:
    """Obstacle geometry = the observed obstacle points (P, 3), nothing else.

    ``points`` (P ≥ 1, 3) obstacle surface samples (numpy or torch, finite); ``margin`` (m, ≥ 0) a surface
    thickness subtracted from every clearance; ``backend`` in :data:`BACKENDS`; ``device`` where the points (and
    the cdist backend) live (default: the points' device). Build it from an env observation with
    :meth:`from_observation`.
    """

    def __init__(self, points, margin: float = 0.0, backend: str = "auto", device=None):
        pts = _as_tensor(points, "points", 3)
        if pts.ndim != 2 or pts.shape[0] < 1:
            raise ValueError(f"points must have shape (P, 3) with P >= 1 obstacle points, got {tuple(pts.shape)}")
        self.margin = _check_distance("margin", margin, allow_none=False)
        check_choice("backend", backend, BACKENDS)
        self.device = torch.device(device) if device is not None else pts.device
        self.points = pts.to(self.device)
        self.backend = ("cdist" if self.device.type == "cuda" else "kdtree") if backend == "auto" else backend
        self._tree = None
        if self.backend == "kdtree":
            from scipy.spatial import cKDTree

            self._tree = cKDTree(self.points.detach().cpu().double().numpy())

    @classmethod
    def from_observation(cls, points, margin: float = 0.0, backend: str = "auto", device=None
                         ) -> "PointCloudGeometry":
        """Geometry from one observation (P, 4) = xyz + label: only the label-1 (obstacle) rows are used."""
        obs = _as_tensor(points, "points", 4)
        if obs.ndim != 2:
            raise ValueError(f"observation points must have shape (P, 4), got {tuple(obs.shape)}")
        labels = obs[:, 3]
        known = (labels == LABEL_ROBOT) | (labels == LABEL_OBSTACLE) | (labels == LABEL_TARGET)
        if not known.all():
            raise ValueError(f"point labels must be {LABEL_ROBOT} (robot), {LABEL_OBSTACLE} (obstacle) or "
                             f"{LABEL_TARGET} (target), got {sorted(set(labels[~known].tolist()))[:5]}")
        obstacle = obs[labels == LABEL_OBSTACLE, :3]
        if obstacle.shape[0] == 0:
            raise ValueError("the observation holds no obstacle points (label 1)")
        return cls(obstacle, margin=margin, backend=backend, device=device)

    @property
    def num_points(self) -> int:
        return self.points.shape[0]

    def distance(self, x, max_distance: float | None = None) -> torch.Tensor:
        """(...,) Euclidean distance from x (..., 3) to the nearest obstacle point, min(d, max_distance) when a
        bound is given (the kdtree search then prunes everything farther). dtype / device follow x."""
        x = _as_tensor(x, "x", 3)
        bound = _check_distance("max_distance", max_distance)
        d = self._nearest(x, bound)
        return d if bound is None else d.clamp(max=bound)

    def _nearest(self, x: torch.Tensor, bound: float | None) -> torch.Tensor:
        """(...,) nearest-point distance in x's dtype / device; +inf where it is ≥ ``bound`` (if given)."""
        flat = x.reshape(-1, 3)
        if flat.shape[0] == 0:
            return x.new_empty(x.shape[:-1])
        if self.backend == "kdtree":
            d, _ = self._tree.query(flat.detach().cpu().double().numpy(), workers=torch.get_num_threads(),
                                    distance_upper_bound=np.inf if bound is None else bound)
            out = torch.from_numpy(d).to(device=x.device, dtype=x.dtype)
        else:
            out = self._cdist(flat.to(self.device, self.points.dtype)).to(device=x.device, dtype=x.dtype)
        if bound is not None:
            out = torch.where(out < bound, out, torch.inf)
        return out.reshape(x.shape[:-1])

    def _cdist(self, q: torch.Tensor) -> torch.Tensor:
        step = CDIST_CHUNK.get(q.device.type, CDIST_CHUNK["cpu"])
        out = q.new_empty(q.shape[0])
        for s in range(0, q.shape[0], step):
            chunk = q[s:s + step]
            nearest = torch.cdist(chunk, self.points).argmin(-1)
            out[s:s + step] = torch.linalg.vector_norm(chunk - self.points[nearest], dim=-1)
        return out

    def clearance(self, centers, radii, max_clearance: float | None = None) -> torch.Tensor:
        """(...,) ‖c − nearest point‖ − r − margin for spheres with centres (..., 3) and radii broadcastable to
        (...,). With ``max_clearance`` values above it are reported as max_clearance (faster: bounded search)."""
        centers = _as_tensor(centers, "centers", 3)
        if isinstance(radii, (int, float, np.floating, np.integer)) and not isinstance(radii, bool):
            radii = torch.tensor(float(radii))
        radii = _as_tensor(radii, "radii", None, centers.device, centers.dtype)
        if (radii < 0).any():
            raise ValueError("radii must be >= 0")
        try:
            radii = torch.broadcast_to(radii, centers.shape[:-1])
        except RuntimeError:
            raise ValueError(f"radii of shape {tuple(radii.shape)} do not broadcast to the centres' "
                             f"{tuple(centers.shape[:-1])}") from None
        return self._clearance(centers, radii, _check_distance("max_clearance", max_clearance))

    def _clearance(self, centers: torch.Tensor, radii: torch.Tensor, cap: float | None) -> torch.Tensor:
        """clearance() on checked inputs (radii already broadcast to the centres' shape)."""
        if cap is None:
            return self._nearest(centers, None) - radii - self.margin
        bound = cap + self.margin + (float(radii.max()) if radii.numel() else 0.0)
        # beyond the bound a sphere is free by more than cap: exactly cap (no rounding of bound − r − margin)
        return (self._nearest(centers, bound) - radii - self.margin).clamp(max=cap)


class TrajectoryCollision(NamedTuple):
    """Per trajectory (M,): ``collides`` bool (min_clearance < floor), ``depth`` = max(0, floor − min_clearance) m
    (how far the deepest sphere reaches into the cloud beyond the tolerated floor, incl. the margin; floor = 0
    unless given), ``min_clearance`` m (capped at max_clearance when one was given)."""

    collides: torch.Tensor
    depth: torch.Tensor
    min_clearance: torch.Tensor


def densify_trajectories(trajectories: torch.Tensor, densify: int) -> torch.Tensor:
    """(..., (H − 1)·k + 1, 7): ``densify`` = k − 1 configurations inserted linearly (in joint space) into every
    waypoint interval of (..., H, 7); k = 1 returns the input."""
    densify = check_int("densify", densify, 1)
    if densify == 1 or trajectories.shape[-2] < 2:
        return trajectories
    s = torch.arange(densify, dtype=trajectories.dtype, device=trajectories.device) / densify   # (k,)
    a, b = trajectories[..., :-1, None, :], trajectories[..., 1:, None, :]
    inner = (a + s[:, None] * (b - a)).flatten(-3, -2)                                          # (..., (H−1)k, 7)
    return torch.cat([inner, trajectories[..., -1:, :]], -2)


def configuration_clearance(geometry: PointCloudGeometry, q: torch.Tensor, spheres: SphereModel | None = None,
                            max_clearance: float | None = None) -> torch.Tensor:
    """(...,) min over the non-base collision spheres of ``geometry.clearance`` at configurations q (..., 7)."""
    if not isinstance(geometry, PointCloudGeometry):
        raise ValueError(f"geometry must be a PointCloudGeometry, got {type(geometry).__name__}")
    check_q(q)
    model = load_collision_spheres() if spheres is None else spheres
    centers = model.centers(q, include_base=False)                            # (..., S, 3)
    radii = model.radii_like(q, include_base=False).expand(centers.shape[:-1])
    return geometry._clearance(centers, radii, _check_distance("max_clearance", max_clearance)).amin(-1)


def endpoint_floor(geometry: PointCloudGeometry, trajectories: torch.Tensor, radius: float | None = None
                   ) -> torch.Tensor:
    """The ``floor`` of :func:`trajectory_collision` for trajectories (M, H, 7) whose given start and goal are
    declared free, from f_e = min(0, cloud clearance at endpoint e), e ∈ {q_0, q_H}:

    * ``radius`` None — (M,) min(f_0, f_H): one floor for the whole path;
    * ``radius`` r (rad) — (M, H) per configuration, min_e f_e · max(0, 1 − ‖q_t − e‖ / r): an endpoint's
      reading excuses only configurations within r of it, recovering linearly (the endpoint relaxation of
      :class:`raft_gym.experts.pointcloud_expert.PointCloudChecker`, with no tolerance cap: the start is given).

    Only clearances below 0 are resolved (a bounded search), once per distinct endpoint (a planner's candidates
    share their start and, per goal, their goal)."""
    ends, inverse = torch.unique(trajectories[:, [0, -1]].reshape(-1, 7), dim=0, return_inverse=True)
    f = configuration_clearance(geometry, ends, max_clearance=0.0)[inverse].reshape(-1, 2)        # (M, 2)
    if radius is None:
        return f.amin(-1)
    radius = check_positive("radius", radius)
    near = (1 - (trajectories[:, :, None] - trajectories[:, None, [0, -1]]).norm(dim=-1) / radius).clamp(min=0)
    return (f[:, None] * near).amin(-1)                                                            # (M, H)


def trajectory_collision(geometry: PointCloudGeometry, trajectories: torch.Tensor,
                         spheres: SphereModel | None = None, densify: int = 1,
                         max_clearance: float | None = None, floor: torch.Tensor | None = None
                         ) -> TrajectoryCollision:
    """Collision of trajectories (M, H, 7) (rad) with the cloud geometry (module doc): checks every waypoint
    (plus ``densify`` − 1 linear sub-steps per interval) with the robot's non-base collision spheres. With
    ``max_clearance`` the clearance is only resolved up to that value (flags and depth stay exact).

    ``floor`` ≤ 0, optional: the clearance each trajectory (M,) — or each of its checked configurations
    (M, (H − 1)·densify + 1) — may go down to without counting as a collision (:func:`endpoint_floor`), since a
    start or goal configuration that the problem declares free can read slightly negative against a sampled
    cloud (the spheres over-cover the robot); without it every path from such a start would be flagged. Depth is
    measured below the floor: max_t (floor_t − c_t)⁺."""
    check_q(trajectories, "trajectories")
    if trajectories.ndim != 3 or trajectories.shape[1] < 1:
        raise ValueError(f"trajectories must have shape (M, H, 7) with H >= 1, got {tuple(trajectories.shape)}")
    dense = densify_trajectories(trajectories, densify)
    per_config = configuration_clearance(geometry, dense, spheres, max_clearance)             # (M, H')
    if floor is None:
        floor = torch.zeros_like(per_config[:, 0])
    elif tuple(floor.shape) not in (per_config.shape[:1], tuple(per_config.shape)) or not bool((floor <= 0).all()):
        raise ValueError(f"floor must be a ({len(per_config)},) or {tuple(per_config.shape)} tensor of values <= 0, "
                         f"got {tuple(getattr(floor, 'shape', ()))}")
    floor = floor.to(per_config)
    gap = (per_config - (floor[:, None] if floor.ndim == 1 else floor)).amin(-1)             # (M,)
    return TrajectoryCollision(gap < 0, (-gap).clamp(min=0), per_config.amin(-1))
