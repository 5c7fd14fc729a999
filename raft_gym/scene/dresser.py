"""Procedural dresser scenes (benchmark spec §1.3; [MPN] ``dresser_environment.py``), built from
cuboids directly instead of through a URDF.

Body frame: x across the width, y along the depth (drawers slide along +y, the front is at
y = D/2), z up from the inside bottom. Width W U[0.8, 1.2], depth D U[0.2, 0.4], height H
U[0.55, 0.85]; body boards 0.01 thick: bottom / top (W × D), two sides (0.01 × D × (H + 0.02)),
back ((W + 0.02) × 0.01 × (H + 0.02)).
Front split (a W × H rectangle, local x to the right, y down; body x = W/2 − x, z = H − y): a
compartment splits with probability p (0.7 at the root, ×0.8 per level), never when both sides
< 0.3; vertical / horizontal 50/50, forced horizontal if its width < 0.3, vertical if its height
< 0.3; a split adds a 0.01 internal wall through the full depth and halves the compartment into
children of size/2 − 0.005. A leaf is a drawer of depth dd = 0.9·D with a 0.019 front board
(leaf w × h, in front of the body) and 0.004 bottom, left, right and back walls; its prismatic
travel is [0, 0.9·dd].
Placement: p_world = Rz(yaw)·p_body + (x, y, 0) − (c_x, c_y, z_min), x U[0.55, 0.75],
y U[−0.1, 0.1], yaw U[π/6, 5π/6], c / z_min the bounding-box centre / bottom of the closed dresser
in the body frame (as upstream: subtracted after the rotation, ≈ 1 cm along world y).
Rejection: fewer than 2 drawers (the generic < 40 cuboid cut then leaves 2–5 drawers, 16–34
cuboids, 4 + 6·drawers).

Start / target drawers (upstream ``_gen`` with every pose and IK succeeding): drawers in a
seeded random order; pairs (order[i], order[j]), i < j, in loop order; a pair whose support-volume
tops lie within 0.05 (``np.isclose(atol=0.05)``) is skipped with probability 0.7; the first pair
kept is (start, target), both opened to their upper limit, all others closed. When every pair is
skipped (only possible if all drawers sit at one level) the upstream fails the scene; so does
this sampler (the draw is redone), which lowers the share of single-row dressers (2-drawer share
≈ 21 % instead of the split rule's 28 %). Upstream quirk not reproduced: its loop opens a target
drawer before the coin and never closes a skipped one, so ≈ 18 % of its dressers (with IK always
succeeding) end with 3–5 open drawers; here exactly the two chosen drawers are open, as intended.
Support volume per drawer (in its current state, so carried out with an opened drawer): the
upstream's trimesh search on the drawer bottom reduces to the bottom board's top face
(w − 0.008) × (dd − 0.004) inset 0.02 per side, from that face up to the compartment ceiling less
0.001 (ray start) + 0.02 (erosion) + 0.05 (top cut), i.e. z ∈ [0.004 − h/2, h/2 − 0.071] in the
drawer frame — the spec's "inner box inset 2 cm, minus 5 cm from the top".
Obstacle order (the upstream's follows trimesh's scene graph): body boards (bottom, top, +x side,
−x side, back), internal walls in split order, then per drawer (front, bottom, left, right, back).
Metadata: ``width``, ``depth``, ``height``, ``position`` (x, y), ``yaw``, ``quat``, ``drawer_depth``,
``travel``, ``slide_axis`` (world), ``start_drawer``, ``target_drawer``, ``walls`` (obstacle indices),
``drawers``: per drawer ``origin`` (world, current state: centre of the front board's inner face),
``closed_origin``, ``width``, ``height``, ``open``, ``obstacles`` (its 5 indices), ``volume_index``.
"""
from __future__ import annotations

import numpy as np

from raft_gym.scene.primitives import Cuboid, yaw_matrix, yaw_quat

__all__ = ["sample_dresser", "split_front", "BOARDS_PER_DRAWER"]

BODY_BOARD = 0.01
WALL = 0.01
FRONT_BOARD = 0.019
DRAWER_WALL = 0.004
MIN_SPLIT_SIZE = 0.3
SPLIT_PROB, SPLIT_DECAY = 0.7, 0.8
VOLUME_TOP_CUT = 0.001 + 0.02 + 0.05  # ray start + erosion + vertical offset (upstream constants)
VOLUME_INSET = 0.02
SAME_LEVEL_ATOL, SAME_LEVEL_SKIP = 0.05, 0.7
BOARDS_PER_DRAWER = 5


def split_front(rng: np.random.Generator, width: float, height: float):
    """Recursive front split → (leaves [(x, y, w, h)], walls [(x, y, w, h)] centred local boxes)."""
    leaves, walls = [], []

    def split(x, y, w, h, prob):
        do_split = rng.random() < prob
        if w < MIN_SPLIT_SIZE and h < MIN_SPLIT_SIZE:
            do_split = False
        if not do_split:
            leaves.append((x, y, w, h))
            return
        vertical = rng.random() < 0.5
        if w < MIN_SPLIT_SIZE:
            vertical = False
        if h < MIN_SPLIT_SIZE:
            vertical = True
        if vertical:
            walls.append((x + w / 2, y + h / 2, WALL, h))
            cw = w / 2 - WALL / 2
            split(x, y, cw, h, prob * SPLIT_DECAY)
            split(x + w / 2 + WALL / 2, y, cw, h, prob * SPLIT_DECAY)
        else:
            walls.append((x + w / 2, y + h / 2, w, WALL))
            ch = h / 2 - WALL / 2
            split(x, y, w, ch, prob * SPLIT_DECAY)
            split(x, y + h / 2 + WALL / 2, w, ch, prob * SPLIT_DECAY)

    split(0.0, 0.0, width, height, SPLIT_PROB)
    return leaves, walls


def _body_boxes(W: float, D: float, H: float) -> list[tuple[np.ndarray, np.ndarray]]:
    t = BODY_BOARD
    boxes = [([0, 0, -t / 2], [W, D, t]), ([0, 0, H + t / 2], [W, D, t]),
             ([W / 2 + t / 2, 0, H / 2], [t, D, H + 2 * t]), ([-W / 2 - t / 2, 0, H / 2], [t, D, H + 2 * t]),
             ([0, -D / 2 + t / 2, H / 2], [W + 2 * t, t, H + 2 * t])]
    return [(np.array(c, dtype=np.float64), np.array(d, dtype=np.float64)) for c, d in boxes]


def _drawer_boxes(w: float, h: float, dd: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """The 5 drawer boards in the drawer frame (origin: front board's inner face centre)."""
    t = DRAWER_WALL
    boxes = [([0, FRONT_BOARD / 2, 0], [w, FRONT_BOARD, h]),
             ([0, -(dd - t) / 2, (t - h) / 2], [w - 2 * t, dd - t, t]),
             ([(w - t) / 2, (t - dd) / 2, 0], [t, dd - t, h]),
             ([(t - w) / 2, (t - dd) / 2, 0], [t, dd - t, h]),
             ([0, -dd + t / 2, 0], [w, t, h])]
    return [(np.array(c, dtype=np.float64), np.array(d, dtype=np.float64)) for c, d in boxes]


def _drawer_volume(w: float, h: float, dd: float) -> tuple[np.ndarray, np.ndarray]:
    """Support volume (centre, dims) in the drawer frame; see the module docstring."""
    t = DRAWER_WALL
    z0, z1 = t - h / 2, h / 2 - VOLUME_TOP_CUT
    return (np.array([0.0, -(dd - t) / 2, (z0 + z1) / 2]),
            np.array([w - 2 * t - 2 * VOLUME_INSET, dd - t - 2 * VOLUME_INSET, z1 - z0]))


def sample_dresser(rng: np.random.Generator):
    """One dresser draw → (obstacles, support_volumes, metadata), or None when rejected."""
    W, D, H = rng.uniform(0.8, 1.2), rng.uniform(0.2, 0.4), rng.uniform(0.55, 0.85)
    px, py, yaw = rng.uniform(0.55, 0.75), rng.uniform(-0.1, 0.1), rng.uniform(np.pi / 6, 5 * np.pi / 6)
    leaves, walls = split_front(rng, W, H)
    n = len(leaves)
    if n < 2:
        return None
    dd = 0.9 * D
    travel = 0.9 * dd
    origins = [np.array([W / 2 - x - w / 2, D / 2, H - y - h / 2]) for x, y, w, h in leaves]
    body = _body_boxes(W, D, H)
    wall_boxes = [(np.array([W / 2 - x, 0.0, H - y]), np.array([w, D, h])) for x, y, w, h in walls]
    drawer_boxes = [[(o + c, d) for c, d in _drawer_boxes(w, h, dd)] for o, (_, _, w, h) in zip(origins, leaves)]
    closed = body + wall_boxes + [b for boxes in drawer_boxes for b in boxes]
    lo = np.min([c - d / 2 for c, d in closed], axis=0)
    hi = np.max([c + d / 2 for c, d in closed], axis=0)
    R, q = yaw_matrix(yaw), yaw_quat(yaw)
    shift = np.array([px - (lo[0] + hi[0]) / 2, py - (lo[1] + hi[1]) / 2, -lo[2]])

    def world(c: np.ndarray) -> np.ndarray:
        return R @ c + shift

    volumes = [(o + c, d) for o, (c, d) in zip(origins, (_drawer_volume(w, h, dd) for _, _, w, h in leaves))]
    tops = [world(c)[2] + d[2] / 2 for c, d in volumes]
    order = [int(i) for i in rng.permutation(n)]
    pair = None
    for i in range(n):
        for j in range(i + 1, n):
            a, b = order[i], order[j]
            if rng.random() > 1 - SAME_LEVEL_SKIP and np.isclose(tops[a], tops[b], atol=SAME_LEVEL_ATOL):
                continue
            pair = (a, b)
            break
        if pair is not None:
            break
    if pair is None:
        return None

    slide = np.array([0.0, travel, 0.0])
    obstacles = [Cuboid(world(c), d, q) for c, d in body + wall_boxes]
    supports, drawers = [], []
    for k, (o, (_, _, w, h)) in enumerate(zip(origins, leaves)):
        opened = k in pair
        offset = slide if opened else np.zeros(3)
        first = len(obstacles)
        obstacles += [Cuboid(world(c + offset), d, q) for c, d in drawer_boxes[k]]
        supports.append(Cuboid(world(volumes[k][0] + offset), volumes[k][1], q))
        drawers.append({"origin": world(o + offset).tolist(), "closed_origin": world(o).tolist(),
                        "width": float(w), "height": float(h), "open": opened,
                        "obstacles": list(range(first, first + BOARDS_PER_DRAWER)), "volume_index": k})
    metadata = {"width": float(W), "depth": float(D), "height": float(H), "position": [float(px), float(py)],
                "yaw": float(yaw), "quat": q.tolist(), "drawer_depth": float(dd), "travel": float(travel),
                "slide_axis": R[:, 1].tolist(), "start_drawer": pair[0], "target_drawer": pair[1],
                "walls": list(range(len(body), len(body) + len(walls))), "drawers": drawers}
    return obstacles, supports, metadata
