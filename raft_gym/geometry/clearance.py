"""Signed clearance between the Panda's collision spheres and a scene of primitives.

For a configuration q with sphere centres c_i(q) and radii r_i (base spheres excluded: bullet never
reports the fixed base against static primitives, benchmark spec §6.2),

    clearance(q) = min_i  sdf_scene(c_i(q)) − r_i           (negative ≈ penetration depth)
    d_min(ξ)     = min_{h = 1..H} clearance(q_h)              (the paper's d_min of a trajectory ξ)

The spheres cover pybullet's collision shape of every link, so clearance(q) ≥ 0 ⇒ pybullet reports no
contact with the scene (the converse fails by the spheres' protrusion, a few mm to a few cm).
Work is tiled over configurations so memory stays bounded for any B·H; dtype and device follow q, and
results do not depend on the tiling.

Speed (2-core shared CPU, one torch thread, 51 non-base spheres vs 25 boxes + 5 cylinders): ≈ 90k configs/s
in float32 (shared scene, or one scene per trajectory with H = 50), ≈ 50k/s in float64; one configuration
against a PreparedScene ≈ 0.33 ms. On a shared CPU prefer ``torch.set_num_threads(1)`` (see geometry.sdf).
"""
from __future__ import annotations

import torch

from raft_gym.geometry.sdf import PreparedScene, prepare_scene, scene_sdf
from raft_gym.robot.franka import check_q
from raft_gym.robot.spheres import SphereModel, load_collision_spheres
from raft_gym.scene.primitives import Primitives
from raft_gym.validate import check_int

__all__ = ["config_clearance", "min_clearance", "scene_collision", "DEFAULT_CONFIG_CHUNK"]

#: Configurations per tile (sphere centres of a tile: chunk · S · 3 values).
DEFAULT_CONFIG_CHUNK = {"cpu": 2048, "cuda": 1 << 16}


def _scene(prims: Primitives | PreparedScene, q: torch.Tensor) -> PreparedScene:
    if isinstance(prims, Primitives):
        return prepare_scene(prims, q.dtype, q.device)
    if isinstance(prims, PreparedScene):
        return prims if (prims.w.dtype == q.dtype and prims.w.device == q.device) else prims.to(q.device, q.dtype)
    raise ValueError(f"prims must be a Primitives or PreparedScene, got {type(prims).__name__}")


def config_clearance(q: torch.Tensor, prims: Primitives | PreparedScene, spheres: SphereModel | None = None,
                     chunk_size: int | None = None) -> torch.Tensor:
    """Signed clearance (...,) of the robot at q (..., 7) to the scene ``prims`` (+inf for an empty scene).

    ``prims`` has batch shape () (one scene for every q) or (B,) with q of shape (B, ..., 7) (scene b for
    every configuration in q[b]); a :class:`PreparedScene` built once with ``prepare_scene`` skips the
    per-call frame set-up (useful for many small queries, e.g. a planner's validity checks).
    ``chunk_size``: configurations per tile (rows of q[b] stay together for per-row scenes).
    """
    check_q(q)
    model = load_collision_spheres() if spheres is None else spheres
    scene = _scene(prims, q)
    nb = len(scene.batch_shape)
    if nb > 1:
        raise ValueError(f"prims must have batch shape () or (B,), got {tuple(scene.batch_shape)}")
    if nb == 1 and (q.ndim < 2 or q.shape[0] != scene.batch_shape[0]):
        raise ValueError(f"q must have shape (B, ..., 7) with B = {scene.batch_shape[0]} scenes, "
                         f"got {tuple(q.shape)}")
    if chunk_size is None:
        chunk_size = DEFAULT_CONFIG_CHUNK.get(q.device.type, DEFAULT_CONFIG_CHUNK["cpu"])
    check_int("chunk_size", chunk_size, 1)
    radii = model.radii_like(q, include_base=False)
    S = radii.shape[0]
    if nb == 0:
        flat = q.reshape(-1, 7)
        out = q.new_empty(flat.shape[0])
        for s in range(0, flat.shape[0], chunk_size):
            c = model.centers(flat[s:s + chunk_size], include_base=False)  # (n, S, 3)
            d = scene_sdf(c.reshape(1, -1, 3), scene).reshape(-1, S) - radii
            out[s:s + chunk_size] = d.amin(-1)
        return out.reshape(q.shape[:-1])
    rows = q.reshape(q.shape[0], -1, 7)  # (B, M, 7)
    B, M = rows.shape[:2]
    out = q.new_empty(B, M)
    step = max(1, chunk_size // max(M, 1))
    for b in range(0, B, step):
        sub = scene._replace(w=scene.w[b:b + step], offset=scene.offset[:, b:b + step],
                             radius=scene.radius[:, b:b + step], valid=scene.valid[b:b + step],
                             batch_shape=torch.Size([min(step, B - b)]))
        c = model.centers(rows[b:b + step], include_base=False)  # (n, M, S, 3)
        d = scene_sdf(c.reshape(c.shape[0], M * S, 3), sub).reshape(-1, M, S) - radii
        out[b:b + step] = d.amin(-1)
    return out.reshape(q.shape[:-1])


def min_clearance(trajectory: torch.Tensor, prims: Primitives | PreparedScene, spheres: SphereModel | None = None,
                  chunk_size: int | None = None) -> torch.Tensor:
    """d_min (B,) of trajectories (B, H, 7): min over the H waypoints of :func:`config_clearance`.

    ``prims`` batch shape () (shared scene) or (B,) (one scene per trajectory).
    """
    check_q(trajectory, "trajectory")
    if trajectory.ndim != 3 or trajectory.shape[1] < 1:
        raise ValueError(f"trajectory must have shape (B, H, 7) with H >= 1, got {tuple(trajectory.shape)}")
    return config_clearance(trajectory, prims, spheres, chunk_size).amin(-1)


def scene_collision(q: torch.Tensor, prims: Primitives | PreparedScene, spheres: SphereModel | None = None,
                    chunk_size: int | None = None) -> torch.Tensor:
    """(...,) bool: some (non-base) sphere penetrates the scene, i.e. config_clearance(q) < 0."""
    return config_clearance(q, prims, spheres, chunk_size) < 0
