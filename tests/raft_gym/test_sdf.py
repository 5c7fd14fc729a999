"""Signed distance kernels vs hand-worked cases, python-fcl (separated pairs), pybullet (penetration)."""
import math

import fcl
import numpy as np
import pybullet as pb
import pytest
import torch
from scipy.spatial.transform import Rotation

from raft_gym.geometry.sdf import benchmark_sdf, cuboid_sdf, cylinder_sdf, prepare_scene, scene_sdf, sphere_sdf
from raft_gym.scene.primitives import Cuboid, Cylinder, Primitives

F64 = torch.float64
Z90 = [math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)]   # 90° about z, (w, x, y, z)
X90 = [math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0]   # 90° about x: local z → world −y


def t64(x):
    return torch.tensor(x, dtype=F64)


def random_scene(rng, num_cuboids, num_cylinders):
    quat = lambda: rng.normal(size=4)  # noqa: E731
    cubs = [Cuboid(rng.uniform(-0.5, 0.5, 3), rng.uniform(0.05, 0.5, 3), quat()) for _ in range(num_cuboids)]
    cyls = [Cylinder(rng.uniform(-0.5, 0.5, 3), rng.uniform(0.03, 0.25), rng.uniform(0.05, 0.5), quat())
            for _ in range(num_cylinders)]
    return cubs + cyls


def near(rng, o):
    """A point inside, on or up to ~0.15 m outside primitive ``o`` (its frame: centre + R·local)."""
    half = o.dims / 2 if isinstance(o, Cuboid) else np.array([o.radius, o.radius, o.height / 2])
    local = rng.uniform(-1.0, 1.0, 3) * (half + 0.15)
    return o.center + Rotation.from_quat(o.quat, scalar_first=True).apply(local)


# ---------------------------------------------------------------------------------------------- hand-worked
def test_cuboid_hand_cases():
    c, d = t64([[1.0, 2.0, 3.0]]), t64([[0.4, 0.6, 1.0]])   # half sides 0.2, 0.3, 0.5
    ident, rot = t64([[1.0, 0, 0, 0]]), t64([Z90])
    pts = t64([[1.0, 2.0, 3.0],            # centre: −min half side
               [1.2, 2.0, 3.0],            # on the +x face
               [1.15, 2.0, 3.0],           # inside, 0.05 from the +x face
               [1.5, 2.0, 3.0],            # outside along x
               [1.5, 2.7, 4.7]])           # beyond the (+,+,+) corner by (0.3, 0.4, 1.2)
    expect = t64([-0.2, 0.0, -0.05, 0.3, 1.3])
    torch.testing.assert_close(cuboid_sdf(pts, c, d, ident)[:, 0], expect, atol=1e-12, rtol=0)
    # rotated 90° about z: the 0.6 side now lies along world x, the 0.4 side along world y
    pts = t64([[1.5, 2.0, 3.0], [1.0, 2.5, 3.0], [1.0, 2.0, 3.0]])
    torch.testing.assert_close(cuboid_sdf(pts, c, d, rot)[:, 0], t64([0.2, 0.3, -0.2]), atol=1e-12, rtol=0)


def test_cylinder_hand_cases():
    c, r, h = t64([[0.0, 0.0, 1.0]]), t64([0.5]), t64([2.0])   # z from 0 to 2
    pts = t64([[0.0, 0.0, 1.2],            # on the axis: nearest is the side, 0.5 away
               [0.0, 0.0, 1.9],            # on the axis near the top cap
               [0.8, 0.0, 1.0],            # radial outside
               [0.6, 0.8, 1.3],            # radial outside, ρ = 1
               [0.1, 0.2, 2.5],            # beyond the top cap
               [0.8, 0.0, 2.4]])           # outside near the rim: hypot(0.3, 0.4)
    expect = t64([-0.5, -0.1, 0.3, 0.5, 0.5, 0.5])
    torch.testing.assert_close(cylinder_sdf(pts, c, r, h, t64([[1.0, 0, 0, 0]]))[:, 0], expect, atol=1e-12, rtol=0)
    # axis along world y after 90° about x
    pts = t64([[0.0, 1.5, 1.0], [0.0, 0.0, 1.8], [0.0, -0.9, 1.0]])
    torch.testing.assert_close(cylinder_sdf(pts, c, r, h, t64([X90]))[:, 0], t64([0.5, 0.3, -0.1]),
                               atol=1e-12, rtol=0)


def test_scene_and_sphere_hand_case():
    prims = Primitives.from_scene([Cuboid([0, 0, 0], [1, 1, 1]), Cylinder([2, 0, 0], 0.5, 1.0)], dtype=F64)
    pts = t64([[0.0, 0.0, 0.0], [1.25, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    torch.testing.assert_close(scene_sdf(pts, prims), t64([-0.5, 0.25, 0.5, -0.5]), atol=1e-12, rtol=0)
    torch.testing.assert_close(sphere_sdf(pts, t64([0.1, 0.1, 0.2, 0.0]), prims),
                               t64([-0.6, 0.15, 0.3, -0.5]), atol=1e-12, rtol=0)


# ---------------------------------------------------------------------------------------------- references
def _fcl_geom(o):
    if isinstance(o, Cuboid):
        return fcl.Box(*o.dims)
    return fcl.Cylinder(o.radius, o.height)


def _bullet_body(o, cid):
    xyzw = [*o.quat[1:], o.quat[0]]
    shape = (pb.createCollisionShape(pb.GEOM_BOX, halfExtents=(o.dims / 2).tolist(), physicsClientId=cid)
             if isinstance(o, Cuboid) else
             pb.createCollisionShape(pb.GEOM_CYLINDER, radius=o.radius, height=o.height, physicsClientId=cid))
    return pb.createMultiBody(0, shape, basePosition=o.center.tolist(), baseOrientation=xyzw, physicsClientId=cid)


@pytest.fixture(scope="module")
def bullet():
    cid = pb.connect(pb.DIRECT)
    yield cid
    pb.disconnect(cid)


def reference_sphere_distance(center, radius, obstacle, bullet, counts):
    """Exact signed distance sphere ↔ primitive from libraries.

    Separated: fcl.distance(sphere, primitive). Overlapping with the centre outside: fcl distance of the
    centre point − radius (the penetration depth of a sphere vs a convex body). Centre inside: pybullet
    getClosestPoints (its sphere-vs-box / -cylinder penetration is exact there: < 1e-8 m in our checks;
    with the centre outside its GJK/EPA answer is off by up to 7e-4 m, so it is not used there).
    """
    geom = fcl.CollisionObject(_fcl_geom(obstacle), fcl.Transform(obstacle.quat, obstacle.center))
    req, point = fcl.DistanceRequest(), fcl.Transform(np.asarray(center, dtype=np.float64))
    d = fcl.distance(fcl.CollisionObject(fcl.Sphere(radius), point), geom, req, fcl.DistanceResult())
    if d > 0:
        counts["separated"] += 1
        return d
    d_centre = fcl.distance(fcl.CollisionObject(fcl.Sphere(0.0), point), geom, req, fcl.DistanceResult())
    if d_centre >= 0:
        counts["overlap"] += 1
        return d_centre - radius
    counts["inside"] += 1
    body = _bullet_body(obstacle, bullet)
    sphere = pb.createMultiBody(0, pb.createCollisionShape(pb.GEOM_SPHERE, radius=radius, physicsClientId=bullet),
                                basePosition=list(center), physicsClientId=bullet)
    d = min(cp[8] for cp in pb.getClosestPoints(body, sphere, 1.0, physicsClientId=bullet))
    pb.removeBody(sphere, physicsClientId=bullet)
    pb.removeBody(body, physicsClientId=bullet)
    return d


def test_per_primitive_and_scene_vs_fcl_and_pybullet(bullet):
    rng = np.random.default_rng(0)
    B, S = 3, 40
    scenes = [random_scene(rng, 5, 3) for _ in range(B)]
    prims = Primitives.stack([Primitives.from_scene(s, dtype=F64) for s in scenes])
    centers = torch.from_numpy(np.stack([[near(rng, scene[rng.integers(len(scene))]) for _ in range(S)]
                                         for scene in scenes]))
    radii = torch.from_numpy(rng.uniform(0.01, 0.1, (B, S)))
    counts = {"separated": 0, "overlap": 0, "inside": 0}
    ref = torch.tensor([[[reference_sphere_distance(centers[b, s].numpy(), float(radii[b, s]), o, bullet, counts)
                          for o in scenes[b]] for s in range(S)] for b in range(B)], dtype=F64)   # (B, S, 8)
    assert min(counts.values()) >= 20, counts   # every regime is exercised
    per_prim = torch.cat([
        cuboid_sdf(centers, prims.cuboid_centers, prims.cuboid_dims, prims.cuboid_quats),
        cylinder_sdf(centers, prims.cylinder_centers, prims.cylinder_radii, prims.cylinder_heights,
                     prims.cylinder_quats)], -1) - radii[..., None]
    # fcl is exact to ~1e-15 here and pybullet (centre inside) to < 1e-8: 1e-6 m leaves margin
    torch.testing.assert_close(per_prim, ref, atol=1e-6, rtol=0)
    torch.testing.assert_close(sphere_sdf(centers, radii, prims), ref.amin(-1), atol=1e-6, rtol=0)
    # one shared scene (batch shape ()) for all rows
    torch.testing.assert_close(sphere_sdf(centers, radii, prims[1]), ref_shared(centers, radii, scenes[1], bullet),
                               atol=1e-6, rtol=0)


def ref_shared(centers, radii, scene, bullet):
    counts = {"separated": 0, "overlap": 0, "inside": 0}
    return torch.tensor([[min(reference_sphere_distance(c.numpy(), float(r), o, bullet, counts) for o in scene)
                          for c, r in zip(cs, rs)] for cs, rs in zip(centers, radii)], dtype=F64)


def masked_min(pts, prims):
    """min over valid primitives of the per-primitive kernels (+inf for an empty scene)."""
    inf = torch.full((), math.inf, dtype=pts.dtype)
    cub = cuboid_sdf(pts, prims.cuboid_centers, prims.cuboid_dims, prims.cuboid_quats)
    cyl = cylinder_sdf(pts, prims.cylinder_centers, prims.cylinder_radii, prims.cylinder_heights,
                       prims.cylinder_quats)
    return torch.cat([torch.where(prims.cuboid_mask.unsqueeze(-2), cub, inf),
                      torch.where(prims.cylinder_mask.unsqueeze(-2), cyl, inf)], -1).amin(-1)


def test_scene_equals_min_of_primitive_kernels_any_chunking():
    rng = np.random.default_rng(1)
    B, P = 4, 37
    scenes = [random_scene(rng, int(rng.integers(1, 6)), int(rng.integers(0, 4))) for _ in range(B)]
    prims = Primitives.stack([Primitives.from_scene(s, dtype=F64) for s in scenes])
    pts = torch.from_numpy(rng.uniform(-0.8, 0.8, (B, P, 3)))
    expect, expect_shared = masked_min(pts, prims), masked_min(pts, prims[2])
    assert (expect < 0).any() and (expect > 0).any()
    for chunk in (1, 7, 40, 100, 10_000):   # tiles over rows and, for chunk < P, over points
        torch.testing.assert_close(scene_sdf(pts, prims, chunk_size=chunk), expect, atol=1e-12, rtol=0)
        torch.testing.assert_close(scene_sdf(pts, prims[2], chunk_size=chunk), expect_shared, atol=1e-12, rtol=0)
    # a prepared scene gives the same values, also converted to the points' dtype
    torch.testing.assert_close(scene_sdf(pts, prepare_scene(prims)), expect, atol=1e-12, rtol=0)
    torch.testing.assert_close(sphere_sdf(pts.float(), torch.zeros(P), prepare_scene(prims[2])),
                               expect_shared.float(), atol=2e-6, rtol=0)
    # extra leading dims with one shared scene
    torch.testing.assert_close(scene_sdf(pts.reshape(2, 2, P, 3), prims[0]),
                               scene_sdf(pts, prims[0]).reshape(2, 2, P))


# ---------------------------------------------------------------------------------------------- masks, dtypes
def test_padding_zero_volume_and_empty_scenes():
    pts = t64([[[0.0, 0.0, 0.0], [0.3, 0.0, 0.0]]])
    real = Cuboid([0, 0, 0], [0.2, 0.2, 0.2])
    board = Cuboid([0.3, 0, 0], [0.0, 1.0, 1.0])          # zero-thickness board (merged-cubby style)
    padded = Primitives.from_scene([real, board], dtype=F64, num_cuboids=4, num_cylinders=2)
    assert padded.cuboid_mask.tolist() == [True, False, False, False]
    expect = t64([[-0.1, 0.2]])
    torch.testing.assert_close(scene_sdf(pts, padded), expect, atol=1e-12, rtol=0)
    # a True mask on a zero-volume primitive is ignored too; masked-out padding is never used
    forced = Primitives(**{**vars(padded), "cuboid_mask": torch.tensor([True, True, False, False])})
    torch.testing.assert_close(scene_sdf(pts, forced), expect, atol=1e-12, rtol=0)
    empty = Primitives.from_scene([], dtype=F64, num_cuboids=3, num_cylinders=1)
    assert torch.isinf(scene_sdf(pts, empty)).all() and (scene_sdf(pts, empty) > 0).all()
    assert torch.isinf(scene_sdf(pts, Primitives.from_scene([], dtype=F64))).all()
    batch = Primitives.stack([padded, empty])                 # per-row scenes, one of them empty
    out = sphere_sdf(pts.expand(2, -1, -1), t64([0.05, 0.05]), batch)
    torch.testing.assert_close(out[0], expect[0] - 0.05, atol=1e-12, rtol=0)
    assert torch.isinf(out[1]).all()


def test_float32_matches_float64():
    rng = np.random.default_rng(2)
    prims = Primitives.stack([Primitives.from_scene(random_scene(rng, 6, 3), dtype=F64) for _ in range(2)])
    pts = torch.from_numpy(rng.uniform(-0.8, 0.8, (2, 300, 3)))
    d64 = scene_sdf(pts, prims)
    d32 = scene_sdf(pts.float(), prims.to(dtype=torch.float32))
    assert d32.dtype == torch.float32 and d64.dtype == F64
    torch.testing.assert_close(d32.double(), d64, atol=2e-6, rtol=0)
    # prims in another dtype follow the points
    torch.testing.assert_close(scene_sdf(pts.float(), prims), d32)


def test_gradient_outside_is_unit_and_matches_finite_differences():
    rng = np.random.default_rng(3)
    prims = Primitives.stack([Primitives.from_scene(random_scene(rng, 4, 2), dtype=F64) for _ in range(2)])
    pts = torch.from_numpy(rng.uniform(-0.9, 0.9, (2, 30, 3))).requires_grad_()
    d = scene_sdf(pts, prims, chunk_size=16)
    (grad,) = torch.autograd.grad(d.sum(), pts)
    assert torch.isfinite(grad).all()
    outside, inside = d.detach() > 1e-3, d.detach() < -1e-3
    assert outside.sum() >= 20 and inside.sum() >= 1
    torch.testing.assert_close(grad.norm(dim=-1)[outside], torch.ones(int(outside.sum()), dtype=F64))   # |∇d| = 1
    sel = pts.detach()[outside][:8].clone().requires_grad_()
    rows = outside.nonzero()[:8, 0]
    torch.autograd.gradcheck(lambda p: torch.stack([scene_sdf(p[i:i + 1], prims[int(r)]) for i, r in
                                                    enumerate(rows)]), (sel,), eps=1e-7, atol=1e-6)


def test_gradient_on_cylinder_axis_and_at_box_centre_is_finite():
    prims = Primitives.from_scene([Cylinder([0, 0, 0], 0.5, 1.0), Cuboid([2, 0, 0], [1, 1, 1])], dtype=F64)
    pts = t64([[0.0, 0.0, 0.8], [0.0, 0.0, 0.1], [2.0, 0.0, 0.8]]).requires_grad_()
    (grad,) = torch.autograd.grad(scene_sdf(pts, prims).sum(), pts)
    torch.testing.assert_close(grad, t64([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]]))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA not available")
def test_cuda_matches_cpu():
    rng = np.random.default_rng(4)
    prims = Primitives.stack([Primitives.from_scene(random_scene(rng, 6, 3)) for _ in range(3)])
    pts = torch.from_numpy(rng.uniform(-0.8, 0.8, (3, 200, 3))).float()
    radii = torch.full((200,), 0.02)
    cpu = sphere_sdf(pts, radii, prims)
    gpu = sphere_sdf(pts.cuda(), radii.cuda(), prims.to(device="cuda"))
    assert gpu.device.type == "cuda"
    torch.testing.assert_close(gpu.cpu(), cpu, atol=2e-6, rtol=0)
    torch.testing.assert_close(scene_sdf(pts.cuda(), prims[0].to(device="cuda")).cpu(), scene_sdf(pts, prims[0]),
                               atol=2e-6, rtol=0)


# ---------------------------------------------------------------------------------------------- validation
def test_bad_input_raises_value_error():
    prims = Primitives.from_scene([Cuboid([0, 0, 0], [1, 1, 1])], dtype=F64)
    batched = Primitives.stack([prims, prims])
    pts = torch.zeros(2, 5, 3, dtype=F64)
    nan = pts.clone()
    nan[0, 0, 0] = math.nan
    one = lambda *s: torch.ones(*s, dtype=F64)  # noqa: E731
    cases = [
        (lambda: scene_sdf(torch.zeros(2, 5, 2, dtype=F64), prims), "points"),
        (lambda: scene_sdf(nan, prims), "points"),
        (lambda: scene_sdf(torch.full((1, 2, 3), math.inf, dtype=F64), prims), "points"),
        (lambda: scene_sdf(pts.long(), prims), "points"),
        (lambda: scene_sdf(torch.zeros(3, dtype=F64), prims), "points"),
        (lambda: scene_sdf(torch.zeros(3, 5, 3, dtype=F64), batched), "batch shape"),
        (lambda: scene_sdf(pts, "not prims"), "prims"),
        (lambda: scene_sdf(pts, prims, chunk_size=0), "chunk_size"),
        (lambda: scene_sdf(pts, prepare_scene(batched)._replace(batch_shape=torch.Size([3]))), "batch shape"),
        (lambda: scene_sdf(pts, tuple(prepare_scene(prims))), "prims"),
        (lambda: prepare_scene(prims, dtype=torch.float16), "dtype"),
        (lambda: sphere_sdf(pts, one(4), prims), "radii"),
        (lambda: sphere_sdf(pts, -one(5), prims), "radii"),
        (lambda: sphere_sdf(pts, torch.full((5,), math.nan, dtype=F64), prims), "radii"),
        (lambda: sphere_sdf(nan, one(5), prims), "centers"),
        (lambda: cuboid_sdf(pts, one(2, 3), one(2, 2), one(2, 4)), "dims"),
        (lambda: cuboid_sdf(pts, one(2, 3), -one(2, 3), one(2, 4)), "dims"),
        (lambda: cuboid_sdf(pts, one(2, 3), one(2, 3), torch.zeros(2, 4, dtype=F64)), "quats"),
        (lambda: cuboid_sdf(pts, one(2, 3), one(3, 3), one(2, 4)), "must agree"),
        (lambda: cylinder_sdf(pts, one(2, 3), one(3), one(2), one(2, 4)), "must agree"),
        (lambda: cylinder_sdf(pts, one(2, 3), one(2), torch.full((2,), math.nan, dtype=F64), one(2, 4)), "heights"),
    ]
    for fn, word in cases:
        with pytest.raises(ValueError, match=word):
            fn()


def test_benchmark_reports_throughput():
    res = benchmark_sdf(num_configs=64, num_spheres=10, num_cuboids=3, num_cylinders=2, repeats=2)
    assert res["configs_per_s"] > 0
    assert res["sphere_primitive_pairs_per_s"] == pytest.approx(res["configs_per_s"] * 10 * 5)
    threads = torch.get_num_threads()
    res = benchmark_sdf(num_configs=16, num_spheres=10, num_cuboids=3, num_cylinders=0, repeats=1,
                        per_row_scenes=True, dtype=F64, num_threads=1)
    assert res["configs_per_s"] > 0 and torch.get_num_threads() == threads
