"""Tabletop scenes (benchmark spec §1.1; [MPN] ``tabletop_environment.py``, ``gen_data.py``).

Tables are axis-aligned cuboids spanning z ∈ [−0.02, h], h = U[0, 0.4] with p = 0.65 else 0:
- front table x ∈ [U[0.275, 0.375], U[1.275, 1.375]], y ∈ [y_min, U[1.5, 1.65]],
  y_min = U[−1, −0.75] with a side table (p = 0.5) else U[−0.75, −0.55]; split along y into a
  "task" part (low-y fraction U[0.55, 0.65]) and a "free" part;
- side table (−y side) x ∈ [x_task_min − U[0, 1.375], x_task_min], y ∈ [y_min, U[−0.325, −0.275]],
  split along x into a task part (high-x fraction U[0.55, 0.65]) and a free part;
- mount plate centred (U[±0.02], U[±0.02], −0.01), z-dim 0.02, x-dim 2·(x_task_min − c_x),
  y-dim U[0.9, 0.94], or 2·(c_y − y_side_task_max) with a side table (abutting both tables).
  The upstream also draws jittered mount dims it never uses; those draws are not made here.
Objects: target count n = integers(3, 15) ∈ 3..14; 10·n candidate centres uniform on the task
table tops (table ∝ x·y area); a candidate is dropped when some placed object has SDF ≤ 0.05 there;
footprint cap c = min(min SDF to placed objects, 0.15); p = 0.3 vertical cylinder r = U[0.05, c],
height U[0.05, 0.35]; else cuboid x, y = U[0.05, c], z = U[0.05, 0.35], yaw U[0, π/2]; both stand on
the table. Fewer than n objects result when candidates run out. Since the candidate lies on the plane
of the other objects' bases, its SDF is the horizontal gap, so a new object can at most touch an old
one (the upstream calls the rule a heuristic).

Obstacle order (upstream): task tables, free tables (front free, side free, mount), objects.
Support volumes: one per task table, its top footprint over heights [h + 0.01, h + 0.12] (the band
the upstream target heights are drawn from over a bare table top; over an object the same band is
added to the object's top). Metadata: ``table_height``, ``has_side_table``, ``task_tables``,
``free_tables``, ``objects`` (obstacle indices), ``target_band`` = [0.01, 0.12].
"""
from __future__ import annotations

import numpy as np

from raft_gym.scene.primitives import Cuboid, Cylinder, yaw_quat

__all__ = ["sample_tabletop", "OBJECT_SPACING", "MAX_FOOTPRINT", "TARGET_BAND"]

OBJECT_SPACING = 0.05  # candidate rejected if SDF to a placed object ≤ this
MAX_FOOTPRINT = 0.15  # cap on cylinder radius / cuboid x, y side
OBJECT_HEIGHT = (0.05, 0.35)
TARGET_BAND = (0.01, 0.12)  # target height above the supporting surface (spec §2.2)
TABLE_BOTTOM = -0.02


def _box(x0: float, x1: float, y0: float, y1: float, z0: float, z1: float) -> Cuboid:
    return Cuboid([(x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2], [x1 - x0, y1 - y0, z1 - z0])


def _tables(rng: np.random.Generator):
    """(task tables, free tables incl. mount, table height, has side table)."""
    u = rng.uniform(0.0, 0.4)
    h = u if rng.uniform() < 0.65 else 0.0
    fx0, fx1, fy1 = rng.uniform(0.275, 0.375), rng.uniform(1.275, 1.375), rng.uniform(1.5, 1.65)
    has_side = bool(rng.uniform() < 0.5)
    fy0 = rng.uniform(-1.0, -0.75) if has_side else rng.uniform(-0.75, -0.55)
    split_y = fy0 + rng.uniform(0.55, 0.65) * (fy1 - fy0)
    task = [_box(fx0, fx1, fy0, split_y, TABLE_BOTTOM, h)]
    free = [_box(fx0, fx1, split_y, fy1, TABLE_BOTTOM, h)]
    if has_side:
        sy1 = rng.uniform(-0.325, -0.275)
        sx0 = fx0 - rng.uniform(0.0, 1.375)
        split_x = fx0 - rng.uniform(0.55, 0.65) * (fx0 - sx0)
        task.append(_box(split_x, fx0, fy0, sy1, TABLE_BOTTOM, h))
        free.append(_box(sx0, split_x, fy0, sy1, TABLE_BOTTOM, h))
    cx, cy = rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02)
    ydim = rng.uniform(0.9, 0.94)
    if has_side:
        ydim = 2 * (cy - sy1)
    free.append(Cuboid([cx, cy, -0.01], [2 * (fx0 - cx), ydim, 0.02]))
    return task, free, h, has_side


def _points_on_tables(rng: np.random.Generator, tables: list[Cuboid], n: int) -> np.ndarray:
    """(n, 3) points uniform on the tables' top faces, each table chosen ∝ its x·y area."""
    areas = np.array([t.dims[0] * t.dims[1] for t in tables])
    choice = rng.choice(len(tables), size=n, p=areas / areas.sum())
    lo = [t.center - t.dims / 2 for t in tables]
    hi = [t.center + t.dims / 2 for t in tables]
    sets = [rng.uniform([a[0], a[1], b[2]], b, size=(n, 3)) for a, b in zip(lo, hi)]  # z = table top
    return np.stack(sets)[choice, np.arange(n)]


def _random_object(rng: np.random.Generator, p: np.ndarray, cap: float) -> Cuboid | Cylinder:
    if rng.random() < 0.3:
        r, height = rng.uniform(OBJECT_SPACING, cap), rng.uniform(*OBJECT_HEIGHT)
        return Cylinder([p[0], p[1], p[2] + height / 2], r, height)
    dims = rng.uniform([OBJECT_SPACING, OBJECT_SPACING, OBJECT_HEIGHT[0]], [cap, cap, OBJECT_HEIGHT[1]])
    return Cuboid([p[0], p[1], p[2] + dims[2] / 2], dims, yaw_quat(rng.uniform(0.0, np.pi / 2)))


def _place_objects(rng: np.random.Generator, tables: list[Cuboid], n: int) -> list:
    objects: list = []
    for p in _points_on_tables(rng, tables, 10 * n):
        if len(objects) >= n:
            break
        gap = min((o.sdf(p) for o in objects), default=np.inf)
        if gap > OBJECT_SPACING:
            objects.append(_random_object(rng, p, min(gap, MAX_FOOTPRINT)))
    return objects


def sample_tabletop(rng: np.random.Generator):
    """One tabletop draw → (obstacles, support_volumes, metadata); never rejected."""
    n = int(rng.integers(3, 15))
    task, free, h, has_side = _tables(rng)
    objects = _place_objects(rng, task, n)
    lo, hi = TARGET_BAND
    bands = [Cuboid([t.center[0], t.center[1], h + (lo + hi) / 2], [t.dims[0], t.dims[1], hi - lo]) for t in task]
    n_tables = len(task) + len(free)
    metadata = {"table_height": float(h), "has_side_table": has_side,
                "task_tables": list(range(len(task))), "free_tables": list(range(len(task), n_tables)),
                "objects": list(range(n_tables, n_tables + len(objects))), "target_band": [lo, hi]}
    return task + free + objects, bands, metadata
