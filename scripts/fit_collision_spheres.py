"""Fit collision spheres to the Panda's collision geometry as pybullet uses it.

pybullet loads each collision OBJ of pybullet_data's ``franka_panda/panda.urdf`` as ONE convex hull per
link (checked: ``p.getMeshData`` returns exactly the hull vertices of the OBJ, in the link's inertial
frame; for link6 bullet's hull drops 7 of scipy's 260 hull vertices, by ≤ 7 mm) and gives that hull a 1 mm
collision margin (a box whose face is s from the hull reports contact distance s − 1 mm). So the solid
bullet collides with is ``hull ⊕ 1 mm``. Per link, k spheres (c_i, r_i) are fitted to the hull H:

Cover mode (default; the scene set, conservative). With X = vertices, area-weighted surface and edge
samples and interior samples of H, and a shell sample Y of points outside H within ``--shell``::

    minimise   vol(∪ B(c_i, r_i) ∩ shell)                        (excess volume, Monte Carlo on Y)
    subject to ∀x ∈ X: min_i(‖x − c_i‖ − r_i) ≤ 0,  c_i ∈ H,  e_i = r_i + max_f(n_f·c_i + d_f) ≤ cap

(e_i: the exact outward protrusion of sphere i for c_i inside the convex H) by a penalty continuation with
Adam, then a repair pass on 80k points makes the cover exact (each point goes to its deepest sphere,
r_i = max assigned distance; repeated, this only shrinks radii). Radii are inflated by the bullet margin
plus a 1 mm sampling tolerance, rounded up to 10 µm, and re-verified on an independent 260k-point sample:

    coverage margin = min_{x ∈ sample of H} max_i (r_i − ‖x − c_i‖) − bullet margin     (must be > 0)

The left finger is fitted, the right one is its copy rotated by π about z (as in the URDF).
Deterministic (fixed seeds, one CPU thread). Usage (the bundled file)::

    python scripts/fit_collision_spheres.py

The self-collision spheres are not fitted: they are MπNets' published set (``mpinets_self_collision_spheres.json``).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pybullet as p
import torch
from scipy.spatial import ConvexHull

from raft_gym.robot import FINGER_OPENING, URDF_PATH

BULLET_MARGIN = 0.001  # pybullet's URDF convex-hull collision margin (measured, see module docstring)
SAMPLING_TOL = 0.001  # extra inflation so the dense re-check passes with room to spare
FITTED_LINKS = ("panda_link0", "panda_link1", "panda_link2", "panda_link3", "panda_link4", "panda_link5",
                "panda_link6", "panda_link7", "panda_hand", "panda_leftfinger")


def pybullet_hulls() -> dict[str, np.ndarray]:
    """Vertices (n, 3) of pybullet's collision hull of every link, in the URDF link frame."""
    cid = p.connect(p.DIRECT)
    try:
        body = p.loadURDF(str(URDF_PATH), useFixedBase=True, physicsClientId=cid)
        index = {"panda_link0": -1}
        for j in range(p.getNumJoints(body, physicsClientId=cid)):
            index[p.getJointInfo(body, j, physicsClientId=cid)[12].decode()] = j
            if p.getJointInfo(body, j, physicsClientId=cid)[2] == p.JOINT_PRISMATIC:
                p.resetJointState(body, j, FINGER_OPENING, physicsClientId=cid)
        hulls = {}
        for name in FITTED_LINKS + ("panda_rightfinger",):
            li = index[name]
            shapes = p.getCollisionShapeData(body, li, physicsClientId=cid)
            if len(shapes) != 1 or shapes[0][2] != p.GEOM_MESH:
                raise RuntimeError(f"{name}: expected one mesh collision shape, got {shapes}")
            verts = np.asarray(p.getMeshData(body, li, physicsClientId=cid)[1], dtype=np.float64)
            # getMeshData is in the link's inertial frame; map to the URDF link frame.
            pos, orn = p.getDynamicsInfo(body, li, physicsClientId=cid)[3:5]
            rot = np.asarray(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
            hulls[name] = verts @ rot.T + np.asarray(pos)
    finally:
        p.disconnect(cid)
    return hulls


def sample_solid(verts: np.ndarray, n_surface: int, n_interior: int, rng: np.random.Generator):
    """Points of the solid hull: its vertices, area-weighted surface points, edge points and interior points."""
    hull = ConvexHull(verts)
    tri = verts[hull.simplices]  # (F, 3, 3)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    face = rng.choice(len(tri), size=n_surface, p=area / area.sum())
    u, v = rng.random((2, n_surface))
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    t = tri[face]
    surface = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
    edges = tri[:, [0, 1, 2]], tri[:, [1, 2, 0]]
    s = rng.random((n_surface // 4, 1))
    e = rng.integers(0, len(tri), n_surface // 4), rng.integers(0, 3, n_surface // 4)
    edge_pts = edges[0][e] * (1 - s) + edges[1][e] * s
    interior = sample_interior(verts, hull.equations, n_interior, rng)
    points = np.concatenate([verts[hull.vertices], surface, edge_pts, interior])
    return points, hull.equations


def sample_interior(verts: np.ndarray, planes: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """n points uniform in the convex solid {n·y + d ≤ 0} spanned by ``verts`` (rejection from its box)."""
    lo, hi = verts.min(0), verts.max(0)
    out = []
    while sum(len(o) for o in out) < n:
        box = lo + (hi - lo) * rng.random((4 * n, 3))
        out.append(box[(box @ planes[:, :3].T + planes[:, 3]).max(1) <= 0])
    return np.concatenate(out)[:n]


def _init_centres(x: np.ndarray, k: int) -> np.ndarray:
    """Deterministic k-means: quantiles along the principal axis, then Lloyd iterations."""
    mean = x.mean(0)
    axis = np.linalg.svd(x - mean, full_matrices=False)[2][0]
    order = np.argsort((x - mean) @ axis, kind="stable")
    c = np.stack([x[chunk].mean(0) for chunk in np.array_split(order, k)])
    for _ in range(20):
        lab = ((x[:, None] - c[None]) ** 2).sum(-1).argmin(1)
        c = np.stack([x[lab == i].mean(0) if (lab == i).any() else c[i] for i in range(k)])
    return c


def _repair(x: torch.Tensor, c: torch.Tensor, r: torch.Tensor, iters: int = 50) -> torch.Tensor:
    """Radii that exactly cover x: each point goes to its deepest sphere, r_i = max assigned distance."""
    dist = torch.cdist(x, c)
    for _ in range(iters):
        lab = (dist - r).argmin(1)
        new = torch.zeros_like(r).scatter_reduce(0, lab, dist.gather(1, lab[:, None])[:, 0], "amax")
        if torch.equal(new, r):
            break
        r = new
    return r


def sample_shell(verts: np.ndarray, planes: np.ndarray, n: int, thickness: float, rng: np.random.Generator):
    """Uniform points outside the hull with plane distance in (0, thickness]; returns them and that volume."""
    lo, hi = verts.min(0) - thickness, verts.max(0) + thickness
    y = lo + (hi - lo) * rng.random((n * 10, 3))
    s = (y @ planes[:, :3].T + planes[:, 3]).max(1)
    keep = (s > 0) & (s <= thickness)
    return y[keep][:n], float(np.prod(hi - lo) * keep.mean())


def excess_volume(spheres: np.ndarray, shell: np.ndarray, shell_volume: float) -> float:
    """Monte-Carlo volume of the shell covered by the union of spheres (m³)."""
    d = np.linalg.norm(shell[:, None] - spheres[None, :, :3], axis=-1)
    return float((d <= spheres[None, :, 3]).any(1).mean() * shell_volume)


def fit_link(x: np.ndarray, planes: np.ndarray, shell: np.ndarray, shell_volume: float, k: int,
             max_protrusion: float, steps: int = 2000, tau: float = 0.002) -> np.ndarray:
    """k spheres (k, 4) covering the points x of the convex solid {n·y + d ≤ 0} with little excess volume.

    Penalty continuation: the cover uses a soft minimum over spheres (temperature annealed to ~0) so that
    several spheres share the gradient and can hand points over; the weight of the cover, centre-inside and
    protrusion-cap penalties grows from 1 to 1e5 while the excess-volume term stays fixed.
    """
    f32 = dict(dtype=torch.float32)
    X, Y = torch.as_tensor(x, **f32), torch.as_tensor(shell, **f32)
    A, b = torch.as_tensor(planes[:, :3], **f32), torch.as_tensor(planes[:, 3], **f32)
    c = torch.as_tensor(_init_centres(x, k), **f32)
    r = _repair(X, c, torch.cdist(X, c).max(0).values)
    c.requires_grad_(True)
    r.requires_grad_(True)
    opt = torch.optim.Adam([c, r], lr=1e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps, eta_min=2e-5)
    mm = 1e-3
    for step in range(steps):
        frac = step / steps
        weight, temp = 10.0 ** (5 * frac), 3 * mm * (1 - frac) + 0.1 * mm
        gap = -temp * torch.logsumexp((r - torch.cdist(X, c)) / temp, 1)  # > 0: point uncovered
        member = torch.sigmoid((r - torch.cdist(Y, c)) / tau).max(1).values  # soft union of spheres
        depth = (c @ A.T + b).max(1).values  # > 0: centre outside H
        loss = (member.mean() * shell_volume / mm ** 3 * 1e-3  # excess volume, cm³
                + weight * ((gap.clamp_min(0) / mm) ** 2).mean()
                + weight * ((depth.clamp_min(0) / mm) ** 2).sum()
                + weight * (((r + depth - max_protrusion).clamp_min(0) / mm) ** 2).sum())
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    with torch.no_grad():
        c, r = c.double(), r.double().clamp_min(0)
        inside = (c @ A.double().T + b.double()).max(1).values <= 0
        c = torch.where(inside[:, None], c, torch.as_tensor(x).mean(0))  # keep the protrusion formula exact
        r = _repair(torch.as_tensor(x), c, r)
        keep = r > 0
    return torch.cat([c[keep], r[keep, None]], 1).numpy()


def coverage_slack(x: np.ndarray, spheres: np.ndarray) -> float:
    """min over points of max_i (r_i − |x − c_i|): > 0 means every point is strictly inside a sphere."""
    d = np.linalg.norm(x[:, None] - spheres[None, :, :3], axis=-1)
    return float((spheres[None, :, 3] - d).max(1).min())


#: Spheres per link for the scene set (from a sweep of excess volume against k; see the data README).
SCENE_COUNTS = {"panda_link0": 4, "panda_link1": 7, "panda_link2": 6, "panda_link3": 5, "panda_link4": 6,
                "panda_link5": 7, "panda_link6": 5, "panda_link7": 4, "panda_hand": 8, "panda_leftfinger": 2}


def fit_spheres(verts: np.ndarray, k: int, max_protrusion: float, shell_thickness: float, seed: int):
    """Fit k spheres to one hull and finish them: repair on a dense sample, inflate by the bullet margin +
    tolerance, round radii up to 10 µm.
    Returns (spheres (n, 4), excess volume, missing volume) in m³ (Monte Carlo, hull ⊕ margin ignored).
    """
    rng = np.random.default_rng(seed)
    x, planes = sample_solid(verts, 4000, 1000, rng)
    shell, shell_volume = sample_shell(verts, planes, 8000, shell_thickness, rng)
    hull_volume = ConvexHull(verts).volume
    s = fit_link(x, planes, shell, shell_volume, k, max_protrusion)
    dense = torch.as_tensor(sample_solid(verts, 60000, 20000, rng)[0])
    r = _repair(dense, torch.as_tensor(s[:, :3]), torch.as_tensor(s[:, 3])).numpy()
    r = np.ceil((r + BULLET_MARGIN + SAMPLING_TOL) * 1e5) / 1e5  # round up to 10 µm
    s = np.concatenate([np.round(s[:, :3], 5), np.round(r[:, None], 5)], 1)
    eval_shell, eval_volume = sample_shell(verts, planes, 30000, shell_thickness, rng)
    missing = 1 - excess_volume(s, sample_interior(verts, planes, 30000, rng), 1.0)
    return s, excess_volume(s, eval_shell, eval_volume), missing * hull_volume


def fit_all(counts: dict[str, int], max_protrusion: float, shell_thickness: float, seed: int = 0):
    """Spheres of every link (right finger = mirrored left finger); cover mode re-checks each on 260k points."""
    hulls = pybullet_hulls()
    out, report = {}, {}
    for i, name in enumerate(FITTED_LINKS):
        s, excess, missing = fit_spheres(hulls[name], counts[name], max_protrusion, shell_thickness, seed + i)
        out[name] = s
        planes = ConvexHull(hulls[name]).equations
        depth = (s[:, :3] @ planes[:, :3].T + planes[:, 3]).max(1)
        report[name] = dict(count=len(s), max_protrusion=float((s[:, 3] + depth).max()), excess_cm3=excess * 1e6,
                            missing_cm3=missing * 1e6)
        print(f"  {name}: {len(s)} spheres", flush=True)
    out["panda_rightfinger"] = out["panda_leftfinger"] * np.array([-1.0, -1.0, 1.0, 1.0])  # right = left · Rz(π)
    report["panda_rightfinger"] = dict(report["panda_leftfinger"])
    for i, (name, s) in enumerate(out.items()):
        dense, _ = sample_solid(hulls[name], 200000, 60000, np.random.default_rng(10_000 + seed + i))
        slack = coverage_slack(dense, s) - BULLET_MARGIN
        if slack <= 0:
            raise RuntimeError(f"{name}: dense re-check failed, slack {slack:.2e} m")
        report[name]["coverage_margin"] = slack
    return out, report


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--counts", type=str, default=None,
                    help="spheres per link as link=k,... (default SCENE_COUNTS; panda_leftfinger is mirrored)")
    ap.add_argument("--max-protrusion", type=float, default=0.025,
                    help="cap on a fitted sphere's outward protrusion beyond the hull (m), before inflation")
    ap.add_argument("--shell", type=float, default=0.03, help="thickness of the shell where excess volume counts (m)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1]
                    / "raft_gym" / "robot" / "data" / "collision_spheres.json")
    args = ap.parse_args(argv)
    counts = dict(SCENE_COUNTS)
    for item in filter(None, (args.counts or "").split(",")):
        name, k = item.split("=")
        if name not in counts:
            raise SystemExit(f"unknown link {name!r}; links: {', '.join(counts)}")
        counts[name] = int(k)
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)
    spheres, report = fit_all(counts, args.max_protrusion, args.shell, seed=args.seed)
    for name, r in report.items():
        print(f"{name:18s} {r['count']:2d} spheres  worst protrusion {r['max_protrusion'] * 1e3:5.1f} mm  "
              f"excess {r['excess_cm3']:6.1f} cm³  missing {r['missing_cm3']:6.1f} cm³  "
              f"coverage margin {r['coverage_margin'] * 1e3:.2f} mm")
    total = sum(len(s) for s in spheres.values())
    margin = min(r["coverage_margin"] for r in report.values())
    print(f"total {total} spheres; min coverage margin {margin * 1e3:.2f} mm beyond the {BULLET_MARGIN * 1e3:.0f} mm "
          f"bullet margin; "
          f"excess {sum(r['excess_cm3'] for r in report.values()):.0f} cm³")
    text = "{\n" + ",\n".join(
        f'  "{name}": [' + ", ".join("[" + ", ".join(f"{v:.5f}" for v in row) + "]" for row in s) + "]"
        for name, s in spheres.items()) + "\n}\n"
    json.loads(text)
    args.out.write_text(text)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
