"""MπNets scene families (benchmark spec §1): ranges, geometry (checked with FCL), determinism,
serialisation, and a Monte Carlo check of the dresser drawer-count mix."""
import json

import fcl
import numpy as np
import pytest
import torch

from raft_gym.scene import Cuboid, Cylinder, quat_to_matrix
from raft_gym.scene.dresser import split_front
from raft_gym.scene.scenes import SCENE_TYPES, Scene, generate_scene

SEEDS = range(50)


@pytest.fixture(scope="module")
def scenes():
    return {t: [generate_scene(t, s) for s in SEEDS] for t in SCENE_TYPES}


def rot(q):
    return quat_to_matrix(torch.as_tensor(np.asarray(q), dtype=torch.float64)).numpy()


def yaw_of(q):
    assert abs(q[1]) < 1e-12 and abs(q[2]) < 1e-12, "expected a pure yaw"
    return 2 * np.arctan2(q[3], q[0])


def corners(c: Cuboid) -> np.ndarray:
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    return c.center + (signs * c.dims / 2) @ rot(c.quat).T


def fcl_obj(p):
    tf = fcl.Transform(np.asarray(p.quat), np.asarray(p.center))
    geom = fcl.Box(*p.dims) if isinstance(p, Cuboid) else fcl.Cylinder(p.radius, p.height)
    return fcl.CollisionObject(geom, tf)


def fcl_collide(a, b) -> bool:
    return fcl.collide(fcl_obj(a), fcl_obj(b), fcl.CollisionRequest(), fcl.CollisionResult()) > 0


def fcl_point_distance(p, point) -> float:
    s = fcl.CollisionObject(fcl.Sphere(1e-9), fcl.Transform(np.array([1.0, 0, 0, 0]), np.asarray(point)))
    return fcl.distance(fcl_obj(p), s, fcl.DistanceRequest(), fcl.DistanceResult())


# ---------------------------------------------------------------- shared contract
@pytest.mark.parametrize("scene_type", SCENE_TYPES)
def test_deterministic_and_seed_dependent(scene_type, scenes):
    a = generate_scene(scene_type, 3)
    assert a == scenes[scene_type][3] and a.to_dict() == scenes[scene_type][3].to_dict()
    dicts = [json.dumps(s.to_dict()["obstacles"]) for s in scenes[scene_type][:20]]
    assert len(set(dicts)) == 20


@pytest.mark.parametrize("scene_type", SCENE_TYPES)
def test_round_trip_is_exact_and_json_safe(scene_type, scenes):
    for s in scenes[scene_type][:10]:
        d = s.to_dict()
        text = json.dumps(d, allow_nan=False)
        back = Scene.from_dict(json.loads(text))
        assert back == s and back.to_dict() == d
        for o, p in zip(s.obstacles + s.support_volumes, back.obstacles + back.support_volumes):
            assert type(o) is type(p) and np.array_equal(o.center, p.center) and np.array_equal(o.quat, p.quat)
        assert back.metadata.keys() == s.metadata.keys()


@pytest.mark.parametrize("scene_type", SCENE_TYPES)
def test_primitives_tensors(scene_type, scenes):
    s = scenes[scene_type][0]
    prim = s.primitives(dtype=torch.float64)
    assert prim.cuboid_centers.dtype == torch.float64
    assert prim.cuboid_mask.shape == (len(s.cuboids),) and prim.cylinder_mask.shape == (len(s.cylinders),)
    assert prim.cuboid_mask.tolist() == [not c.is_zero_volume for c in s.cuboids]
    assert len(s.cuboids) < 40 and len(s.cylinders) < 40


def test_bad_input_raises():
    for bad_type in ("kitchen", "Cubby", None):
        with pytest.raises(ValueError, match="scene_type"):
            generate_scene(bad_type, 0)
    for bad_seed in (-1, 1.5, True, "3"):
        with pytest.raises(ValueError, match="seed"):
            generate_scene("cubby", bad_seed)
    d = generate_scene("cubby", 0).to_dict()
    with pytest.raises(ValueError, match="missing"):
        Scene.from_dict({k: v for k, v in d.items() if k != "obstacles"})
    d["obstacles"][0] = {"primitive": "sphere", "center": [0, 0, 0]}
    with pytest.raises(ValueError, match="primitive"):
        Scene.from_dict(d)
    with pytest.raises(ValueError, match="obstacles"):
        Scene("cubby", 0, obstacles=["box"])


# ---------------------------------------------------------------- cubby
def _unyawed(scene, c: Cuboid) -> np.ndarray:
    """Corners of c in the cubby's unrotated frame (rotation undone about the pivot)."""
    pivot, yaw = np.array(scene.metadata["pivot"]), scene.metadata["yaw"]
    pts = corners(c)
    R = np.array([[np.cos(-yaw), -np.sin(-yaw)], [np.sin(-yaw), np.cos(-yaw)]])
    pts[:, :2] = pivot + (pts[:, :2] - pivot) @ R.T
    return pts


THIN_AXIS = {"back_wall": 0, "bottom_shelf": 2, "top_shelf": 2, "right_wall": 1, "left_wall": 1,
             "center_wall": 1, "middle_shelf": 2}


@pytest.mark.parametrize("scene_type", ["cubby", "merged_cubby"])
def test_cubby_ranges_and_pockets(scene_type, scenes):
    for s in scenes[scene_type]:
        m, p = s.metadata, s.metadata["params"]
        assert len(s.obstacles) == 7 and len(s.support_volumes) == 4 and not s.cylinders
        assert 0.6 <= p["left"] <= 0.8 and -0.8 <= p["right"] <= -0.6 and 0.1 <= p["bottom"] <= 0.3
        assert 0.6 <= p["top"] <= 0.8 and 0.45 <= p["front"] <= 0.65 and 0.15 <= p["back"] - p["front"] <= 0.55
        assert 0.35 <= p["mid_h"] <= 0.55 and -0.1 <= p["mid_v"] <= 0.1
        t = m["thickness"]
        assert 0.01 <= t <= 0.03
        merged = set(m.get("merged_boards", []))
        for name, c in zip(m["board_names"], s.obstacles):
            assert abs(yaw_of(c.quat)) <= np.pi / 18 + 1e-12
            assert np.isclose(yaw_of(c.quat), m["yaw"], atol=1e-12)
            assert c.dims[THIN_AXIS[name]] == (0.0 if name in merged else t)
        boards = np.concatenate([_unyawed(s, c) for c in s.obstacles])
        lo, hi = boards.min(0), boards.max(0)
        assert np.allclose(hi[0] - lo[0], p["back"] - p["front"] + t / 2) and np.isclose(lo[2], 0.0)
        boxes = [(_unyawed(s, v).min(0), _unyawed(s, v).max(0)) for v in s.support_volumes]
        for a_lo, a_hi in boxes:
            assert (a_lo >= lo - 1e-9).all() and (a_hi <= hi + 1e-9).all()
        for i in range(4):
            for j in range(i + 1, 4):
                overlap = np.clip(np.minimum(boxes[i][1], boxes[j][1]) - np.maximum(boxes[i][0], boxes[j][0]), 0, None)
                assert np.prod(overlap) < 1e-12
        # pocket order: 0 = (+y, upper), 1 = (−y, upper), 2 = (+y, lower), 3 = (−y, lower)
        mids = [(b_lo + b_hi) / 2 for b_lo, b_hi in boxes]
        assert mids[0][1] > mids[1][1] and mids[2][1] > mids[3][1] and mids[0][2] > mids[2][2]
        total = sum(np.prod(b_hi - b_lo) for b_lo, b_hi in boxes)
        assert np.isclose(total, (p["back"] - p["front"]) * (p["left"] - p["right"]) * (p["top"] - p["bottom"]))
        assert sorted(m["pocket_order"]) == [0, 1, 2, 3]


def test_merged_cubby_boards_match_pocket_pair(scenes):
    kinds = set()
    for s in scenes["merged_cubby"]:
        m = s.metadata
        a, b = m["start_pocket"], m["target_pocket"]
        assert (a, b) == tuple(m["pocket_order"][:2]) and a != b
        upper_differs, side_differs = (a < 2) != (b < 2), (a % 2) != (b % 2)
        expected = {n for n, f in (("center_wall", side_differs), ("middle_shelf", upper_differs)) if f}
        assert set(m["merged_boards"]) == expected
        kinds.add(frozenset(expected))
        zero = [n for n, c in zip(m["board_names"], s.obstacles) if c.is_zero_volume]
        assert set(zero) == expected
        assert len(m["merged_volumes"]) == (1 if len(expected) == 2 else 2)
        shared = m["merged_volumes"][m["merged_volume_index"]]
        for pocket in (s.support_volumes[a], s.support_volumes[b]):  # both pockets inside the shared volume
            local = (corners(pocket) - shared.center) @ rot(shared.quat)
            assert (np.abs(local) <= shared.dims / 2 + 1e-9).all()
        vol = sum(np.prod(v.dims) for v in m["merged_volumes"])
        assert np.isclose(vol, sum(np.prod(v.dims) for v in s.support_volumes))
    assert len(kinds) == 3  # horizontal, vertical and diagonal pairs all occur in 50 seeds


# ---------------------------------------------------------------- tabletop
def test_primitive_sdf_hand_worked():
    """Cuboid.sdf / Cylinder.sdf (used for the clutter spacing) against hand-worked values and FCL."""
    box = Cuboid([1.0, 0.0, 0.0], [2.0, 1.0, 0.5], [np.cos(np.pi / 8), 0, 0, np.sin(np.pi / 8)])
    offset = np.array([1.0 + 0.3, 0.5 + 0.4, 0.0])  # from the centre: 0.3 beyond +x face, 0.4 beyond +y face
    world = box.center + rot(box.quat) @ offset
    assert np.isclose(box.sdf(world), 0.5)
    assert np.isclose(box.sdf(box.center), -0.25)
    cyl = Cylinder([0.0, 0.0, 1.0], 0.2, 0.4)
    assert np.isclose(cyl.sdf([0.5, 0.0, 1.0]), 0.3)
    assert np.isclose(cyl.sdf([0.6, 0.0, 1.5]), np.hypot(0.4, 0.3))
    assert np.isclose(cyl.sdf([0.0, 0.05, 1.0]), -0.15)
    for p in np.random.default_rng(0).uniform(-2, 2, (20, 3)):
        for o in (box, cyl):
            d = o.sdf(p)
            if d > 1e-6:
                assert np.isclose(d, fcl_point_distance(o, p), atol=1e-6)


def test_tabletop_tables_and_objects(scenes):
    for s in scenes["tabletop"]:
        m = s.metadata
        h = m["table_height"]
        assert 0.0 <= h <= 0.4
        tables = [s.obstacles[i] for i in m["task_tables"] + m["free_tables"]]
        assert len(tables) == (5 if m["has_side_table"] else 3)
        for tb in tables[:-1]:
            assert np.array_equal(tb.quat, [1, 0, 0, 0])
            assert np.isclose(tb.center[2] - tb.dims[2] / 2, -0.02) and np.isclose(tb.center[2] + tb.dims[2] / 2, h)
        front = s.obstacles[m["task_tables"][0]]
        fx0, fy0 = front.center[:2] - front.dims[:2] / 2
        assert 0.275 <= fx0 <= 0.375 and 1.275 <= front.center[0] + front.dims[0] / 2 <= 1.375
        assert (-1.0 <= fy0 <= -0.75) if m["has_side_table"] else (-0.75 <= fy0 <= -0.55)
        mount = tables[-1]
        assert np.isclose(mount.center[2] + mount.dims[2] / 2, 0.0)
        assert np.isclose(mount.center[0] + mount.dims[0] / 2, fx0)  # abuts the front task table
        objects = [s.obstacles[i] for i in m["objects"]]
        assert 1 <= len(objects) <= 14 and m["objects"] == list(range(len(tables), len(s.obstacles)))
        for k, o in enumerate(objects):
            height = o.height if isinstance(o, Cylinder) else o.dims[2]
            assert 0.05 <= height <= 0.35 and np.isclose(o.center[2] - height / 2, h)
            task = [s.obstacles[i] for i in m["task_tables"]]
            assert any(np.all(np.abs(o.center[:2] - t.center[:2]) <= t.dims[:2] / 2) for t in task)
            base = np.array([o.center[0], o.center[1], h])
            gap = min([fcl_point_distance(p, base) for p in objects[:k]], default=np.inf)
            assert gap > 0.05  # the candidate spacing rule
            cap = min(gap + 1e-6, 0.15)  # FCL distances are good to ~1e-9
            if isinstance(o, Cylinder):
                assert 0.05 <= o.radius <= cap and np.array_equal(o.quat, [1, 0, 0, 0])
            else:
                assert np.all((0.05 <= o.dims[:2]) & (o.dims[:2] <= cap))
                assert -1e-12 <= yaw_of(o.quat) <= np.pi / 2 + 1e-12
            for p in objects[:k]:
                assert not fcl_collide(o, p)  # the heuristic lets objects touch at most
        assert len(s.support_volumes) == len(m["task_tables"])
        for band, i in zip(s.support_volumes, m["task_tables"]):
            t = s.obstacles[i]
            assert np.allclose(band.center[:2], t.center[:2]) and np.allclose(band.dims[:2], t.dims[:2])
            assert np.isclose(band.center[2] - band.dims[2] / 2, h + 0.01)
            assert np.isclose(band.center[2] + band.dims[2] / 2, h + 0.12)
            assert not any(fcl_collide(band, tb) for tb in tables)


# ---------------------------------------------------------------- dresser
def test_dresser_structure(scenes):
    for s in scenes["dresser"]:
        m = s.metadata
        n = len(m["drawers"])
        assert 2 <= n <= 5 and len(s.obstacles) == 4 + 6 * n and 16 <= len(s.obstacles) <= 34
        assert 0.8 <= m["width"] <= 1.2 and 0.2 <= m["depth"] <= 0.4 and 0.55 <= m["height"] <= 0.85
        assert 0.55 <= m["position"][0] <= 0.75 and -0.1 <= m["position"][1] <= 0.1
        assert np.pi / 6 <= m["yaw"] <= 5 * np.pi / 6
        for c in s.obstacles + s.support_volumes:
            assert np.isclose(yaw_of(c.quat), m["yaw"], atol=1e-12)
        assert np.isclose(min(corners(c)[:, 2].min() for c in s.obstacles), 0.0, atol=1e-12)
        opened = [k for k, d in enumerate(m["drawers"]) if d["open"]]
        assert sorted(opened) == sorted([m["start_drawer"], m["target_drawer"]]) and len(opened) == 2
        travel = 0.81 * m["depth"]
        assert np.isclose(m["travel"], travel)
        for k, d in enumerate(m["drawers"]):
            shift = np.array(d["origin"]) - np.array(d["closed_origin"])
            assert np.allclose(shift, (travel if d["open"] else 0.0) * np.array(m["slide_axis"]))
            assert d["volume_index"] == k and len(d["obstacles"]) == 5
            front = s.obstacles[d["obstacles"][0]]
            assert np.isclose(front.dims[1], 0.019) and np.allclose(front.dims[[0, 2]], [d["width"], d["height"]])
            assert all(np.isclose(np.sort(s.obstacles[i].dims)[0], 0.004) for i in d["obstacles"][1:])


def test_dresser_volumes_inside_drawers_and_free(scenes):
    for s in scenes["dresser"]:
        m = s.metadata
        for d in m["drawers"]:
            front, bottom, left, right, back = (s.obstacles[i] for i in d["obstacles"])
            vol = s.support_volumes[d["volume_index"]]
            R = rot(bottom.quat)  # drawer frame axes = dresser axes
            to_local = lambda pts: (np.atleast_2d(pts) - bottom.center) @ R  # noqa: E731
            v = to_local(corners(vol))
            x_in = (to_local(right.center)[0, 0] + 0.002, to_local(left.center)[0, 0] - 0.002)
            y_in = (to_local(back.center)[0, 1] + 0.002, to_local(front.center)[0, 1] - 0.0095)
            z_in = (0.002, to_local(left.center)[0, 2] + left.dims[2] / 2)
            assert np.allclose([v[:, 0].min() - x_in[0], x_in[1] - v[:, 0].max()], 0.02)  # 2 cm inset sideways
            assert v[:, 1].min() >= y_in[0] + 0.02 - 1e-9 and v[:, 1].max() <= y_in[1] - 0.02 + 1e-9
            assert np.isclose(v[:, 2].min(), z_in[0]) and z_in[1] - v[:, 2].max() >= 0.05 + 0.02
            interior = Cuboid(vol.center, vol.dims - 1e-6, vol.quat)  # the volume rests on the drawer bottom
            assert not any(fcl_collide(interior, o) for o in s.obstacles)  # free space inside the drawer


def _accepted_split_draws(rng, count):
    """(drawer counts, leaves, height) of raw split draws accepted by ≥2 drawers and < 40 cuboids."""
    out, raw = [], 0
    while len(out) < count:
        w, h = rng.uniform(0.8, 1.2), rng.uniform(0.55, 0.85)
        rng.uniform(0.2, 0.4)
        leaves, _ = split_front(rng, w, h)
        raw += 1
        if 2 <= len(leaves) and 4 + 6 * len(leaves) < 40:
            out.append(leaves)
    return out, raw


def test_dresser_drawer_mix_monte_carlo():
    # The split rule alone (spec §1.3): ≈47 % pass, mix ≈ 28/23/23/26 % for 2/3/4/5 drawers.
    accepted, raw = _accepted_split_draws(np.random.default_rng(12345), 400)
    counts = np.array([len(leaves) for leaves in accepted])
    mix = np.array([np.mean(counts == k) for k in (2, 3, 4, 5)])
    assert np.allclose(mix, [0.28, 0.23, 0.23, 0.26], atol=0.07), mix
    assert abs(400 / raw - 0.47) < 0.07
    # generate_scene also drops dressers whose drawers all share one level with prob 0.7 per pair
    # (upstream drawer-pair loop); the expected mix follows from the split rule by that weight.
    ref, _ = _accepted_split_draws(np.random.default_rng(777), 4000)
    weights = np.zeros(4)
    for leaves in ref:
        tops = [-y for _, y, _, _ in leaves]  # volume top = H − y − 0.071 in the dresser frame
        n = len(leaves)
        one_level = all(np.isclose(a, b, atol=0.05) for i, a in enumerate(tops) for b in tops[i + 1:])
        weights[n - 2] += 1 - (0.7 ** (n * (n - 1) // 2) if one_level else 0.0)
    expected = weights / weights.sum()
    got = np.bincount([len(generate_scene("dresser", s).metadata["drawers"]) for s in range(400)], minlength=6)[2:]
    assert np.allclose(got / 400, expected, atol=0.07), (got / 400, expected)
