"""Scene primitives: single cuboids / cylinders for scene building, and a batched padded tensor form.

Conventions (benchmark spec §4.1): metres, quaternions (w, x, y, z), cuboid ``dims`` are full side
lengths, a cylinder's axis is its local z. Zero-volume primitives (merged-cubby boards, padding) are
kept in storage but masked out of every geometric query (spec §11.3).
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Sequence

import numpy as np
import torch

__all__ = ["Cuboid", "Cylinder", "Primitives", "quat_to_matrix", "quat_to_rotation", "yaw_quat", "yaw_matrix"]


def _unit_quat(q) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64).reshape(4)
    n = np.linalg.norm(q)
    if not np.isfinite(q).all() or n < 1e-12:
        raise ValueError(f"quaternion must be finite and non-zero, got {q.tolist()}")
    return q / n


def quat_to_rotation(quat) -> np.ndarray:
    """(..., 4) quaternions (w, x, y, z), normalised here, → (..., 3, 3) rotation matrices (numpy float64)."""
    q = np.asarray(quat, dtype=np.float64)
    if q.ndim == 0 or q.shape[-1] != 4:
        raise ValueError(f"quaternion must have shape (..., 4), got {q.shape}")
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if not np.isfinite(q).all() or (n < 1e-12).any():
        raise ValueError(f"quaternion must be finite and non-zero, got {q.tolist()}")
    w, x, y, z = np.moveaxis(q / n, -1, 0)
    return np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                     2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                     2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1).reshape(*q.shape[:-1], 3, 3)


def yaw_quat(theta: float) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of Rz(theta), returned as a fixed point of ``Cuboid``'s
    normalisation so that a primitive rebuilt from its own stored quaternion is bit-identical."""
    q = np.array([np.cos(theta / 2.0), 0.0, 0.0, np.sin(theta / 2.0)])
    for _ in range(8):
        q_next = q / np.linalg.norm(q)
        if np.array_equal(q_next, q):
            break
        q = q_next
    return q


def yaw_matrix(theta: float) -> np.ndarray:
    """(3, 3) rotation about the world z axis."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _box_sdf(q: np.ndarray) -> float:
    """sdf = ‖max(q, 0)‖ + min(max_i q_i, 0), with q = |p_local| − half extents."""
    return float(np.linalg.norm(np.maximum(q, 0.0)) + min(q.max(), 0.0))


@dataclass(frozen=True)
class Cuboid:
    """A box: ``center`` (3,), full ``dims`` (3,), orientation ``quat`` (w, x, y, z)."""

    center: np.ndarray
    dims: np.ndarray
    quat: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))

    def __post_init__(self):
        object.__setattr__(self, "center", np.asarray(self.center, dtype=np.float64).reshape(3))
        object.__setattr__(self, "dims", np.asarray(self.dims, dtype=np.float64).reshape(3))
        object.__setattr__(self, "quat", _unit_quat(self.quat))
        if (self.dims < 0).any() or not np.isfinite(self.dims).all() or not np.isfinite(self.center).all():
            raise ValueError(f"cuboid needs finite centre and dims >= 0, got {self.center}, {self.dims}")

    @property
    def is_zero_volume(self) -> bool:
        return bool(np.prod(self.dims) <= 0.0)

    def local(self, point) -> np.ndarray:
        """A world point (3,) in this primitive's frame."""
        return quat_to_rotation(self.quat).T @ (np.asarray(point, dtype=np.float64).reshape(3) - self.center)

    def sdf(self, point) -> float:
        """Exact signed distance (m, negative inside) from a world point (3,); the batched kernel is
        ``raft_gym.geometry.sdf``."""
        return _box_sdf(np.abs(self.local(point)) - self.dims / 2)


@dataclass(frozen=True)
class Cylinder:
    """A cylinder along its local z: ``center`` (3,), ``radius``, ``height``, orientation ``quat`` (w, x, y, z)."""

    center: np.ndarray
    radius: float
    height: float
    quat: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))

    def __post_init__(self):
        object.__setattr__(self, "center", np.asarray(self.center, dtype=np.float64).reshape(3))
        object.__setattr__(self, "radius", float(self.radius))
        object.__setattr__(self, "height", float(self.height))
        object.__setattr__(self, "quat", _unit_quat(self.quat))
        if not (self.radius >= 0 and self.height >= 0) or not np.isfinite(self.center).all():
            raise ValueError(f"cylinder needs finite centre, radius >= 0, height >= 0; got {self}")

    @property
    def is_zero_volume(self) -> bool:
        return self.radius <= 0.0 or self.height <= 0.0

    local = Cuboid.local

    def sdf(self, point) -> float:
        """Exact signed distance (m, negative inside) from a world point (3,): q = (‖p_xy‖ − r, |p_z| − h/2)."""
        p = self.local(point)
        return _box_sdf(np.array([np.hypot(p[0], p[1]) - self.radius, abs(p[2]) - self.height / 2]))


def quat_to_matrix(quat: torch.Tensor) -> torch.Tensor:
    """(..., 4) unit quaternions (w, x, y, z) → (..., 3, 3) rotation matrices."""
    w, x, y, z = quat.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=-1).reshape(*quat.shape[:-1], 3, 3)


@dataclass
class Primitives:
    """A batch of scenes as padded tensors, leading shape (B,) (or () for one scene).

    cuboid_centers (B, C, 3), cuboid_dims (B, C, 3), cuboid_quats (B, C, 4), cuboid_mask (B, C);
    cylinder_centers (B, Y, 3), cylinder_radii (B, Y), cylinder_heights (B, Y), cylinder_quats (B, Y, 4),
    cylinder_mask (B, Y). ``mask`` is False for padding and zero-volume primitives.
    """

    cuboid_centers: torch.Tensor
    cuboid_dims: torch.Tensor
    cuboid_quats: torch.Tensor
    cuboid_mask: torch.Tensor
    cylinder_centers: torch.Tensor
    cylinder_radii: torch.Tensor
    cylinder_heights: torch.Tensor
    cylinder_quats: torch.Tensor
    cylinder_mask: torch.Tensor

    def __post_init__(self):
        self.validate()

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_scene(cls, obstacles: Sequence[Cuboid | Cylinder], dtype=torch.float32, device="cpu",
                   num_cuboids: int | None = None, num_cylinders: int | None = None) -> "Primitives":
        """One scene (leading shape ()) from a list of Cuboid / Cylinder, padded to the given counts."""
        cubs = [o for o in obstacles if isinstance(o, Cuboid)]
        cyls = [o for o in obstacles if isinstance(o, Cylinder)]
        if len(cubs) + len(cyls) != len(obstacles):
            bad = {type(o).__name__ for o in obstacles} - {"Cuboid", "Cylinder"}
            raise TypeError(f"obstacles must be Cuboid or Cylinder, got {sorted(bad)}")
        C = len(cubs) if num_cuboids is None else num_cuboids
        Y = len(cyls) if num_cylinders is None else num_cylinders
        if len(cubs) > C or len(cyls) > Y:
            raise ValueError(f"scene has {len(cubs)} cuboids / {len(cyls)} cylinders, more than the padding {C} / {Y}")
        cc, cd, cq = np.zeros((C, 3)), np.zeros((C, 3)), np.tile([1.0, 0, 0, 0], (C, 1))
        cm = np.zeros(C, dtype=bool)
        for i, c in enumerate(cubs):
            cc[i], cd[i], cq[i], cm[i] = c.center, c.dims, c.quat, not c.is_zero_volume
        yc, yr, yh, yq = np.zeros((Y, 3)), np.zeros(Y), np.zeros(Y), np.tile([1.0, 0, 0, 0], (Y, 1))
        ym = np.zeros(Y, dtype=bool)
        for i, c in enumerate(cyls):
            yc[i], yr[i], yh[i], yq[i], ym[i] = c.center, c.radius, c.height, c.quat, not c.is_zero_volume
        t = lambda a: torch.as_tensor(a, dtype=dtype, device=device)  # noqa: E731
        b = lambda a: torch.as_tensor(a, dtype=torch.bool, device=device)  # noqa: E731
        return cls(t(cc), t(cd), t(cq), b(cm), t(yc), t(yr), t(yh), t(yq), b(ym))

    @classmethod
    def stack(cls, scenes: Sequence["Primitives"]) -> "Primitives":
        """Stack single scenes (leading shape ()) into a batch, padding to the largest counts."""
        if not scenes:
            raise ValueError("cannot stack an empty list of scenes")
        C = max(s.cuboid_mask.shape[-1] for s in scenes)
        Y = max(s.cylinder_mask.shape[-1] for s in scenes)
        return cls(**{f.name: torch.stack([s._padded(C, Y)[f.name] for s in scenes]) for f in fields(cls)})

    def _padded(self, C: int, Y: int) -> dict[str, torch.Tensor]:
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            n = C if f.name.startswith("cuboid") else Y
            pad = n - v.shape[self.batch_ndim]
            if pad:
                shape = list(v.shape)
                shape[self.batch_ndim] = pad
                filler = torch.zeros(shape, dtype=v.dtype, device=v.device)
                if f.name.endswith("quats"):
                    filler[..., 0] = 1.0
                v = torch.cat([v, filler], dim=self.batch_ndim)
            out[f.name] = v
        return out

    # ------------------------------------------------------------------ access
    @property
    def batch_ndim(self) -> int:
        return self.cuboid_mask.ndim - 1

    @property
    def batch_shape(self) -> torch.Size:
        return self.cuboid_mask.shape[:-1]

    @property
    def device(self) -> torch.device:
        return self.cuboid_centers.device

    @property
    def dtype(self) -> torch.dtype:
        return self.cuboid_centers.dtype

    def to(self, device=None, dtype=None) -> "Primitives":
        kw = {}
        for f in fields(self):
            v = getattr(self, f.name)
            kw[f.name] = v.to(device=device) if v.dtype == torch.bool else v.to(device=device, dtype=dtype)
        return Primitives(**kw)

    def __getitem__(self, idx) -> "Primitives":
        if self.batch_ndim == 0:
            raise IndexError("cannot index a single scene")
        return Primitives(**{f.name: getattr(self, f.name)[idx] for f in fields(self)})

    def validate(self) -> None:
        """Raise ValueError naming the field on a wrong shape, non-finite value or negative size."""
        lead = self.cuboid_mask.shape[:-1]
        C, Y = self.cuboid_mask.shape[-1], self.cylinder_mask.shape[-1]
        expected = {
            "cuboid_centers": (*lead, C, 3), "cuboid_dims": (*lead, C, 3), "cuboid_quats": (*lead, C, 4),
            "cylinder_centers": (*lead, Y, 3), "cylinder_radii": (*lead, Y), "cylinder_heights": (*lead, Y),
            "cylinder_quats": (*lead, Y, 4), "cylinder_mask": (*lead, Y),
        }
        for name, shape in expected.items():
            v = getattr(self, name)
            if tuple(v.shape) != tuple(shape):
                raise ValueError(f"Primitives.{name} has shape {tuple(v.shape)}, expected {tuple(shape)}")
        for f in fields(self):
            v = getattr(self, f.name)
            if v.dtype != torch.bool and not torch.isfinite(v).all():
                raise ValueError(f"Primitives.{f.name} contains NaN or inf")
        for name in ("cuboid_dims", "cylinder_radii", "cylinder_heights"):
            if (getattr(self, name) < 0).any():
                raise ValueError(f"Primitives.{name} has negative entries")

    def to_obstacles(self) -> list[Cuboid | Cylinder]:
        """One scene back to a list of Cuboid / Cylinder (masked-out primitives dropped)."""
        if self.batch_ndim != 0:
            raise ValueError("to_obstacles() needs a single scene; index the batch first")
        out: list[Cuboid | Cylinder] = []
        for i in torch.nonzero(self.cuboid_mask).flatten().tolist():
            out.append(Cuboid(self.cuboid_centers[i].cpu().numpy(), self.cuboid_dims[i].cpu().numpy(),
                              self.cuboid_quats[i].cpu().numpy()))
        for i in torch.nonzero(self.cylinder_mask).flatten().tolist():
            out.append(Cylinder(self.cylinder_centers[i].cpu().numpy(), float(self.cylinder_radii[i]),
                                float(self.cylinder_heights[i]), self.cylinder_quats[i].cpu().numpy()))
        return out
