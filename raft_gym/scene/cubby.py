"""Cubby and merged-cubby scenes (benchmark spec §1.2; [MPN] ``cubby_environment.py``).

A 2×2 shelf of 7 boards is built axis-aligned and then yawed about the vertical axis through
(x, y) = ((front + back)/2, (left + right)/2). Parameters: left U[0.6, 0.8], right U[−0.8, −0.6],
bottom U[0.1, 0.3], front U[0.45, 0.65], back = front + U[0.15, 0.55], top U[0.6, 0.8],
middle shelf z U[0.35, 0.55], centre wall y U[−0.1, 0.1], thickness t U[0.01, 0.03] (all boards),
yaw U[−π/18, π/18]. Boards, in upstream order (``BOARD_NAMES``): back wall (t × width × top, centred
z = top/2), bottom and top shelves (depth × width × t), right and left walls (depth × t ×
(top − bottom + t)), centre wall (as the side walls), middle shelf (depth × width × t). The upstream
drops the centre wall / middle shelf when its coordinate is within 1e−8 of 0 (probability ≈ 1e−7);
here both are always present, so a cubby has exactly 7 cuboids.

Support volumes: the 4 pockets bounded by the board centre planes (so they include half a board
thickness), 0 = (+y, upper), 1 = (−y, upper), 2 = (+y, lower), 3 = (−y, lower), yawed with the cubby.
Metadata: ``params`` (the dimensions above), ``thickness``, ``yaw``, ``pivot`` (xy of the yaw
axis), ``board_names``, ``pocket_order`` (a seeded permutation of the pockets: the upstream takes the
start pocket as the first of a shuffled order that yields a pose with IK, the target a later one).

Merged cubby: the start/target pocket pair is (``pocket_order[0]``, ``pocket_order[1]``) — what the
upstream picks when IK succeeds first time (the pair is fixed here because the boards depend on it).
The middle shelf gets thickness 0 if the pockets differ upper/lower, the centre wall if they differ
±y (diagonal ⇒ both). Zero-thickness boards stay in the obstacle list as zero-volume cuboids (spec
§11.3; ``Primitives`` masks them). ``support_volumes`` are still the 4 unmerged pockets (the upstream
keeps them as the candidates' negative volumes); metadata adds ``start_pocket``, ``target_pocket``,
``merged_boards``, ``merged_volumes`` (the upstream's recomputed support volumes: 1 if both boards
were merged, else 2 ordered upper/lower or +y/−y) and ``merged_volume_index`` (the one start and
target share, which becomes their target volume).
"""
from __future__ import annotations

import numpy as np

from raft_gym.scene.primitives import Cuboid, yaw_matrix, yaw_quat

__all__ = ["sample_cubby", "sample_merged_cubby", "BOARD_NAMES", "UPPER_POCKETS", "PLUS_Y_POCKETS"]

BOARD_NAMES = ("back_wall", "bottom_shelf", "top_shelf", "right_wall", "left_wall", "center_wall", "middle_shelf")
UPPER_POCKETS = (0, 1)
PLUS_Y_POCKETS = (0, 2)


def _draw_params(rng: np.random.Generator) -> dict:
    p = {"left": rng.uniform(0.6, 0.8), "right": rng.uniform(-0.8, -0.6), "bottom": rng.uniform(0.1, 0.3),
         "front": rng.uniform(0.45, 0.65)}
    p["back"] = p["front"] + rng.uniform(0.15, 0.55)
    p.update(top=rng.uniform(0.6, 0.8), mid_h=rng.uniform(0.35, 0.55), mid_v=rng.uniform(-0.1, 0.1))
    return {k: float(v) for k, v in p.items()}


def _boards(p: dict, t: float, center_wall_t: float, middle_shelf_t: float) -> list[tuple[list, list]]:
    """Unrotated (centre, dims) of the 7 boards in ``BOARD_NAMES`` order."""
    cx, cy, cz = (p["front"] + p["back"]) / 2, (p["left"] + p["right"]) / 2, (p["top"] + p["bottom"]) / 2
    depth, width, wall_h = p["back"] - p["front"], p["left"] - p["right"], p["top"] - p["bottom"] + t
    return [
        ([p["back"], cy, p["top"] / 2], [t, width, p["top"]]),
        ([cx, cy, p["bottom"]], [depth, width, t]),
        ([cx, cy, p["top"]], [depth, width, t]),
        ([cx, p["right"], cz], [depth, t, wall_h]),
        ([cx, p["left"], cz], [depth, t, wall_h]),
        ([cx, p["mid_v"], cz], [depth, center_wall_t, wall_h]),
        ([cx, cy, p["mid_h"]], [depth, width, middle_shelf_t]),
    ]


def _span_box(p: dict, y0: float, y1: float, z0: float, z1: float) -> tuple[list, list]:
    return [(p["front"] + p["back"]) / 2, (y0 + y1) / 2, (z0 + z1) / 2], [p["back"] - p["front"], y1 - y0, z1 - z0]


def _pockets(p: dict) -> list[tuple[list, list]]:
    upper, lower = (p["mid_h"], p["top"]), (p["bottom"], p["mid_h"])
    plus_y, minus_y = (p["mid_v"], p["left"]), (p["right"], p["mid_v"])
    return [_span_box(p, *ys, *zs) for zs in (upper, lower) for ys in (plus_y, minus_y)]


def _yawed(boxes: list[tuple[list, list]], pivot: np.ndarray, yaw: float) -> list[Cuboid]:
    """Rotate unrotated boxes by ``yaw`` about the vertical axis through ``pivot`` (x, y)."""
    R, q = yaw_matrix(yaw), yaw_quat(yaw)
    out = []
    for center, dims in boxes:
        c = np.asarray(center, dtype=np.float64)
        c[:2] = pivot + R[:2, :2] @ (c[:2] - pivot)
        out.append(Cuboid(c, dims, q))
    return out


def _sample(rng: np.random.Generator):
    p = _draw_params(rng)
    t = float(rng.uniform(0.01, 0.03))
    yaw = float(rng.uniform(-np.pi / 18, np.pi / 18))
    order = [int(i) for i in rng.permutation(4)]
    pivot = np.array([(p["front"] + p["back"]) / 2, (p["left"] + p["right"]) / 2])
    metadata = {"params": p, "thickness": t, "yaw": yaw, "pivot": pivot.tolist(),
                "board_names": list(BOARD_NAMES), "pocket_order": order}
    return p, t, yaw, pivot, metadata


def sample_cubby(rng: np.random.Generator):
    """One cubby draw → (obstacles, support_volumes, metadata); never rejected."""
    p, t, yaw, pivot, metadata = _sample(rng)
    return _yawed(_boards(p, t, t, t), pivot, yaw), _yawed(_pockets(p), pivot, yaw), metadata


def sample_merged_cubby(rng: np.random.Generator):
    """One merged-cubby draw → (obstacles, support_volumes, metadata); never rejected."""
    p, t, yaw, pivot, metadata = _sample(rng)
    start, target = metadata["pocket_order"][:2]
    merge_shelf = (start in UPPER_POCKETS) != (target in UPPER_POCKETS)
    merge_wall = (start in PLUS_Y_POCKETS) != (target in PLUS_Y_POCKETS)
    upper, lower = (p["mid_h"], p["top"]), (p["bottom"], p["mid_h"])
    plus_y, minus_y = (p["mid_v"], p["left"]), (p["right"], p["mid_v"])
    if merge_shelf and merge_wall:
        merged, shared = [_span_box(p, p["right"], p["left"], p["bottom"], p["top"])], 0
    elif merge_wall:
        merged = [_span_box(p, p["right"], p["left"], *zs) for zs in (upper, lower)]
        shared = 0 if start in UPPER_POCKETS else 1
    else:
        merged = [_span_box(p, *ys, p["bottom"], p["top"]) for ys in (plus_y, minus_y)]
        shared = 0 if start in PLUS_Y_POCKETS else 1
    boards = _boards(p, t, 0.0 if merge_wall else t, 0.0 if merge_shelf else t)
    metadata.update(start_pocket=start, target_pocket=target,
                    merged_boards=[n for n, m in (("center_wall", merge_wall), ("middle_shelf", merge_shelf)) if m],
                    merged_volumes=_yawed(merged, pivot, yaw), merged_volume_index=shared)
    return _yawed(boards, pivot, yaw), _yawed(_pockets(p), pivot, yaw), metadata
