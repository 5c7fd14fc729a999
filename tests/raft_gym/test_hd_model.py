"""The bundled high-detail Franka: a faithful convex decomposition of the Franka meshes (surface distance and
volume against the source mesh), the same links and indices as the low-detail model, contact agreement with
it, and one-line errors for a missing or corrupt model."""
import json
import shutil

import numpy as np
import pytest
import torch
import trimesh

from raft_gym.robot import JOINT_LIMITS, URDF_PATH
from raft_gym.robot.hd_model import HD_MODEL_DIR, PIECE_TARGETS, HighDetailModelError, link_pieces, require_hd_model
from raft_gym.robot.points import RobotPointSampler
from raft_gym.scene import Cuboid
from raft_gym.scene.bullet_world import BulletWorld

MESHES = URDF_PATH.parent / "meshes"
SOURCES = {"panda_link0": "collision/link0.obj", "panda_link7": "collision/link7.obj",
           "panda_hand": "visual/hand.obj", "panda_leftfinger": "visual/finger.obj",
           "panda_rightfinger": "visual/finger.obj"} | {f"panda_link{i}": f"visual/link{i}.obj" for i in range(1, 7)}


def _source(link: str) -> trimesh.Trimesh:
    """The mesh the link was decomposed from, in the link frame."""
    mesh = trimesh.load(MESHES / SOURCES[link], force="mesh", process=False)
    mesh.merge_vertices(merge_tex=True, merge_norm=True)
    if link == "panda_rightfinger":  # its <visual><origin> in panda.urdf
        mesh.apply_transform(trimesh.transformations.euler_matrix(0, 0, np.pi))
    return mesh


def _pieces(link: str) -> list[trimesh.Trimesh]:
    return [trimesh.load(f, force="mesh").apply_transform(pose) for f, pose in link_pieces(link)]


def _inside_any(points: np.ndarray, pieces: list[trimesh.Trimesh], tol: float = 1e-9, skip: int = -1) -> np.ndarray:
    inside = np.zeros(len(points), bool)
    for i, piece in enumerate(pieces):
        if i != skip:
            hull = piece.convex_hull
            normals, origins = hull.face_normals, hull.triangles[:, 0]  # every face plane, outward normals
            inside |= (points @ normals.T - np.einsum("fk,fk->f", normals, origins) <= tol).all(1)
    return inside


def test_manifest_counts_and_links_match_the_low_detail_model():
    manifest = json.loads((HD_MODEL_DIR / "manifest.json").read_text())
    assert set(manifest["pieces"]) == set(PIECE_TARGETS)
    for link, n in manifest["pieces"].items():
        assert 1 <= n <= PIECE_TARGETS[link] and len(_pieces(link)) == n, link
    vertices = sum(len(p.vertices) for link in PIECE_TARGETS for p in _pieces(link))
    assert vertices < 20000  # 15,690 as built; what bullet's convex-hull queries cost grows with
    size = sum(p.stat().st_size for p in HD_MODEL_DIR.rglob("*") if p.is_file())
    assert size < 1.5e6
    low, high = BulletWorld(URDF_PATH), BulletWorld(require_hd_model())
    try:
        names = [[w.link_name(i) for i in range(-1, 12)] for w in (low, high)]
        assert names[0] == names[1] and names[0][9] == "panda_hand"
    finally:
        low.close()
        high.close()


# p99 distance (mm) from the union's outer surface to the source surface: what the few pieces per link add in
# concave regions. MπNets' own VHACD pieces (robofin's hd_panda.urdf) measure 9-41 mm on link1-link6 and
# 3.5 mm on the hand (hd_panda/README.md); ours must stay in that range.
BLOAT_P99_MM = {"panda_link0": 5, "panda_link7": 5, "panda_leftfinger": 5, "panda_rightfinger": 5,
                "panda_hand": 20, "panda_link1": 30} | {f"panda_link{i}": 45 for i in range(2, 7)}


@pytest.mark.parametrize("link", sorted(PIECE_TARGETS))
def test_decomposition_is_faithful_to_the_source_mesh(link):
    """Coverage: no point of the source surface lies more than 2 mm outside every piece (p99 < 0.1 mm; MπNets'
    pieces measure p99 0-0.23 mm on link1-link6 and the hand). Tightness: the
    outer surface of the pieces' union (piece-surface points inside no other piece) stays within the link's
    ``BLOAT_P99_MM`` of the source surface. Volume (watertight sources): < 1 % of the solid is uncovered, the
    pieces add < 35 % (Monte Carlo)."""
    source, pieces = _source(link), _pieces(link)
    surface = trimesh.sample.sample_surface(source, 1500, seed=0)[0]
    outside = ~_inside_any(surface, pieces, tol=1e-6)
    gap = np.zeros(len(surface))
    if outside.any():
        gap[outside] = np.min([trimesh.proximity.closest_point(p, surface[outside])[1] for p in pieces], axis=0)
    outer = []
    for i, piece in enumerate(pieces):
        points = trimesh.sample.sample_surface(piece, 300, seed=i)[0]
        outer.append(points[~_inside_any(points, pieces, tol=1e-6, skip=i)])
    bloat = trimesh.proximity.closest_point(source, np.concatenate(outer))[1]
    print(f"\n{link}: {len(pieces)} pieces, coverage gap max {gap.max() * 1e3:.2f} mm, "
          f"outer-surface distance p99 {np.quantile(bloat, 0.99) * 1e3:.1f} mm")
    assert gap.max() < 2e-3 and np.quantile(gap, 0.99) < 1e-4
    assert np.quantile(bloat, 0.99) < BLOAT_P99_MM[link] * 1e-3
    if source.is_watertight:
        box = np.random.default_rng(0).uniform(*(source.bounds + [[-0.005], [0.005]]), (20000, 3))
        ours, truth = _inside_any(box, pieces), source.contains(box)
        missing, extra = (truth & ~ours).sum() / truth.sum(), (ours & ~truth).sum() / truth.sum()
        print(f"  volume: {missing:.1%} of the solid uncovered, {extra:.1%} added")
        assert missing < 0.01 and extra < 0.35


def test_contacts_agree_with_the_low_detail_model():
    """Random configurations with a box near the robot's surface: where the high-detail model penetrates,
    the low-detail hull (which encloses each link) does too, and the two agree on most trials."""
    rng = np.random.default_rng(1)
    sampler = RobotPointSampler()
    base = sampler.link_slices["panda_link0"]
    lo, hi = JOINT_LIMITS.numpy().T
    low, high = BulletWorld(URDF_PATH), BulletWorld(require_hd_model())
    hits = []
    try:
        for _ in range(300):
            q = rng.uniform(lo, hi)
            points = np.delete(sampler.robot_points(torch.as_tensor(q), num_points=None).numpy(), base, axis=0)
            quat = rng.normal(size=4)
            box = Cuboid(points[rng.integers(len(points))] + rng.normal(0, 0.03, 3), rng.uniform(0.02, 0.1, 3),
                         quat / np.linalg.norm(quat))
            low.set_scene([box])
            high.set_scene([box])
            hits.append((low.contacts(q)[1], high.contacts(q)[1]))
    finally:
        low.close()
        high.close()
    ld, hd = np.array(hits).T
    print(f"\nLD {ld.mean():.1%}, HD {hd.mean():.1%}, agreement {(ld == hd).mean():.1%}, HD-only {(hd & ~ld).sum()}")
    assert 0.2 < hd.mean() < 0.95 and (ld & ~hd).any()  # a mix of hits and misses; the HD model is tighter
    assert (hd & ~ld).sum() <= 0.02 * hd.sum()
    assert (ld == hd).mean() > 0.8


@pytest.fixture()
def model_copy(tmp_path):
    target = tmp_path / "hd_panda"
    shutil.copytree(HD_MODEL_DIR, target)
    return target


def test_missing_manifest_names_the_rebuild_command(model_copy):
    (model_copy / "manifest.json").unlink()
    with pytest.raises(HighDetailModelError, match=r"missing.*rebuild it with `python scripts/build_hd_franka.py`"):
        require_hd_model(model_copy)


def test_missing_piece_is_reported(model_copy):
    piece = next((model_copy / "collision").iterdir())
    piece.unlink()
    with pytest.raises(HighDetailModelError, match=f"piece missing: .*{piece.name}; rebuild"):
        require_hd_model(model_copy)


def test_corrupt_piece_is_reported(model_copy):
    piece = sorted((model_copy / "collision").iterdir())[3]
    piece.write_text(piece.read_text().replace("v ", "v 1", 1))
    with pytest.raises(HighDetailModelError, match="corrupt \\(sha256 mismatch\\)"):
        require_hd_model(model_copy)


def test_unreadable_manifest_is_reported(model_copy):
    (model_copy / "manifest.json").write_text("{not json")
    with pytest.raises(HighDetailModelError, match="unreadable"):
        require_hd_model(model_copy)
