"""Build the high-detail Franka (``raft_gym/robot/data/hd_panda/``) by convex decomposition.

MπNets' evaluator checks scene collision with a second, high-detail bullet Franka (``hd_panda.urdf``,
VHACD pieces per link: link0 4, link1 2, link2 3, link3 4, link4 4, link5 4, link6 25, link7 11, hand 108,
fingers 4 each; benchmark spec §6.2). That file cannot be downloaded here, so we make our own from the
meshes pybullet_data ships:

- source mesh per link: the *visual* mesh (the detailed CAD surface) where pybullet_data has one
  (link1–link6, hand, fingers), else its collision mesh (link0, link7), with the URDF element's ``<origin>``;
- CoACD (collision-aware approximate convex decomposition) with ``max_convex_hull`` = the spec's piece count,
  at most 64 vertices per hull, fixed seed — so the same CoACD version gives the same pieces;
- ``hd_panda.urdf`` = pybullet_data's ``panda.urdf`` with each link's ``<collision>`` replaced by one element per
  piece (``collision/<link>_<i>.obj``, relative paths) and the visuals dropped; links, joints, inertials and
  hence pybullet link indices are unchanged;
- ``manifest.json``: piece counts, sha256 of every file, the CoACD version and settings, and this command.

Run: ``python scripts/build_hd_franka.py`` (needs ``pip install coacd``; ≈ 12 min on one core). The output
directory is written next to the target and renamed into place, so a killed build leaves the old model.
"""
from __future__ import annotations

import argparse
import hashlib
import importlib.metadata
import json
import os
import shutil
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import trimesh

from raft_gym.robot.franka import URDF_PATH
from raft_gym.robot.hd_model import HD_MODEL_DIR, PIECE_TARGETS

SETTINGS = dict(threshold=0.02, decimate=True, max_ch_vertex=64, resolution=2000, mcts_iterations=100,
                mcts_max_depth=3, preprocess_mode="auto", seed=0)
THRESHOLDS = {"panda_hand": 0.01}  # concavity threshold where 0.02 stops short of the target piece count


def source_mesh(link: ET.Element) -> tuple[Path, ET.Element | None]:
    """The mesh a link is decomposed from (its visual mesh if any, else its collision mesh) and its <origin>."""
    meshes = [(e, e.find("geometry/mesh")) for e in link.findall("visual") + link.findall("collision")]
    meshes = [(e, m) for e, m in meshes if m is not None]
    if not meshes:
        raise ValueError(f"link {link.get('name')} has no mesh")
    element, mesh = next(((e, m) for e, m in meshes if "/visual/" in m.get("filename")), meshes[0])
    return URDF_PATH.parent / mesh.get("filename").replace("package://", ""), element.find("origin")


def decompose(path: Path, pieces: int, threshold: float) -> list[trimesh.Trimesh]:
    import coacd

    coacd.set_log_level("error")
    mesh = trimesh.load(path, force="mesh", process=False)
    mesh.merge_vertices(merge_tex=True, merge_norm=True)
    parts = coacd.run_coacd(coacd.Mesh(np.asarray(mesh.vertices), np.asarray(mesh.faces)),
                            max_convex_hull=pieces, **{**SETTINGS, "threshold": threshold})
    hulls = cover([trimesh.Trimesh(v, f).convex_hull for v, f in parts], mesh)
    return sorted(hulls, key=lambda h: tuple(np.round(h.centroid, 6)))


def cover(hulls: list[trimesh.Trimesh], mesh: trimesh.Trimesh, tol: float = 1e-6) -> list[trimesh.Trimesh]:
    """Grow the hulls until they enclose every vertex and triangle centroid of the source mesh.

    CoACD's vertex cap (``max_ch_vertex``) simplifies a hull by cutting it, which can leave millimetres of the
    source outside every piece: a penetration the real robot makes would go unseen. Each uncovered point joins
    the hull it lies nearest outside of (the largest face-plane excess, a lower bound of the distance), and
    that hull is rebuilt, so the pieces cover the source as MπNets' VHACD pieces do.
    """
    points = np.concatenate([mesh.vertices, mesh.triangles_center])
    excess = np.stack([(points @ h.face_normals.T - np.einsum("fk,fk->f", h.face_normals, h.triangles[:, 0])).max(1)
                       for h in hulls])  # (hulls, points): > tol means outside that hull
    outside = (excess > tol).all(0)
    owner = excess[:, outside].argmin(0)
    return [trimesh.convex.convex_hull(np.concatenate([h.vertices, points[outside][owner == i]]))
            if (owner == i).any() else h for i, h in enumerate(hulls)]


def write_obj(path: Path, hull: trimesh.Trimesh) -> None:
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in hull.vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in hull.faces]
    path.write_text("\n".join(lines) + "\n")


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def build(out_dir: Path) -> dict:
    import coacd

    tree = ET.parse(URDF_PATH)
    (out_dir / "collision").mkdir(parents=True)
    counts = {}
    for link in tree.getroot().findall("link"):
        name = link.get("name")
        if name not in PIECE_TARGETS:
            continue
        src, origin = source_mesh(link)
        start = time.time()
        hulls = decompose(src, PIECE_TARGETS[name], THRESHOLDS.get(name, SETTINGS["threshold"]))
        for element in link.findall("visual") + link.findall("collision"):
            link.remove(element)
        for i, hull in enumerate(hulls):
            rel = f"collision/{name}_{i:03d}.obj"
            write_obj(out_dir / rel, hull)
            collision = ET.SubElement(link, "collision")
            if origin is not None:
                collision.append(origin)
            ET.SubElement(ET.SubElement(collision, "geometry"), "mesh", filename=rel)
        counts[name] = len(hulls)
        print(f"{name}: {len(hulls)} pieces (target {PIECE_TARGETS[name]}) from {src.name}, "
              f"{time.time() - start:.0f} s", flush=True)
    ET.indent(tree)
    tree.write(out_dir / "hd_panda.urdf", encoding="unicode")
    files = sorted(p.relative_to(out_dir).as_posix() for p in out_dir.rglob("*") if p.is_file())
    manifest = {
        "command": "python scripts/build_hd_franka.py",
        "source": "pybullet_data franka_panda/panda.urdf (visual meshes link1-6, hand, fingers; collision link0, link7)",
        "coacd_version": importlib.metadata.version("coacd"),
        "coacd_settings": SETTINGS,
        "coacd_thresholds": THRESHOLDS,
        "pieces": counts,
        "sha256": {f: sha256(out_dir / f) for f in files},
    }
    (out_dir / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    return manifest


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=HD_MODEL_DIR, help="output directory (replaced)")
    args = parser.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        import coacd  # noqa: F401
    except ImportError:
        print("build_hd_franka: needs CoACD: pip install coacd", file=sys.stderr)
        return 2
    args.out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".hd_build_", dir=args.out.parent))
    try:
        manifest = build(staging)
        if args.out.exists():
            shutil.rmtree(args.out)
        staging.rename(args.out)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    size = sum(p.stat().st_size for p in args.out.rglob("*") if p.is_file())
    print(f"wrote {args.out} ({sum(manifest['pieces'].values())} pieces, {size / 1e6:.2f} MB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
