"""The high-detail Franka: our convex decomposition standing in for MπNets' ``hd_panda.urdf``.

MπNets' evaluator calls a configuration in scene collision only when the low-detail bullet Franka
(pybullet_data's ``panda.urdf``, one hull per link) AND a high-detail one both penetrate an obstacle, and
uses the high-detail model's self contacts (benchmark spec §6.2). The high-detail model is built once by
``scripts/build_hd_franka.py`` (CoACD pieces of the Franka meshes, per-link counts = ``PIECE_TARGETS``) and
bundled in ``data/hd_panda/``; :func:`require_hd_model` checks it against its manifest before anyone uses it.
"""
from __future__ import annotations

import hashlib
import json
import xml.etree.ElementTree as ET
from functools import lru_cache
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = ["HD_MODEL_DIR", "PIECE_TARGETS", "HighDetailModelError", "link_pieces", "require_hd_model"]

HD_MODEL_DIR = Path(__file__).parent / "data" / "hd_panda"
# Pieces per link of MπNets' hd_panda.urdf (spec §6.2): the decomposition's targets.
PIECE_TARGETS = {"panda_link0": 4, "panda_link1": 2, "panda_link2": 3, "panda_link3": 4, "panda_link4": 4,
                 "panda_link5": 4, "panda_link6": 25, "panda_link7": 11, "panda_hand": 108,
                 "panda_leftfinger": 4, "panda_rightfinger": 4}
_REBUILD = "rebuild it with `python scripts/build_hd_franka.py`"


class HighDetailModelError(ValueError):
    """The bundled high-detail Franka is missing or does not match its manifest."""


def require_hd_model(model_dir: Path | str | None = None) -> Path:
    """Path of the high-detail URDF in ``model_dir`` (default :data:`HD_MODEL_DIR`) after checking every file's
    sha256 against ``manifest.json``.

    Raises :class:`HighDetailModelError` with one line naming the problem and how to rebuild the model.
    The check runs once per directory and process.
    """
    return _checked(Path(HD_MODEL_DIR if model_dir is None else model_dir).resolve())


@lru_cache(maxsize=None)
def _checked(model_dir: Path) -> Path:
    manifest_path = model_dir / "manifest.json"
    try:
        manifest = json.loads(manifest_path.read_text())
        expected = manifest["sha256"]
    except FileNotFoundError:
        raise HighDetailModelError(f"high-detail Franka missing: no {manifest_path}; {_REBUILD}") from None
    except (ValueError, KeyError, TypeError):
        raise HighDetailModelError(f"high-detail Franka manifest {manifest_path} is unreadable; {_REBUILD}") from None
    if "hd_panda.urdf" not in expected:
        raise HighDetailModelError(f"high-detail Franka manifest {manifest_path} lists no hd_panda.urdf; {_REBUILD}")
    for name, digest in sorted(expected.items()):
        path = model_dir / name
        if not path.is_file():
            raise HighDetailModelError(f"high-detail Franka piece missing: {path}; {_REBUILD}")
        if hashlib.sha256(path.read_bytes()).hexdigest() != digest:
            raise HighDetailModelError(f"high-detail Franka file corrupt (sha256 mismatch): {path}; {_REBUILD}")
    return model_dir / "hd_panda.urdf"


def link_pieces(link: str, urdf: Path | str | None = None) -> list[tuple[Path, np.ndarray]]:
    """The convex pieces of ``link`` in a high-detail URDF (default the bundled, checked one): each piece's mesh
    file and its 4×4 pose in the link frame (the ``<collision><origin>``)."""
    urdf = Path(require_hd_model() if urdf is None else urdf)
    element = next((e for e in ET.parse(urdf).getroot().findall("link") if e.get("name") == link), None)
    if element is None:
        raise ValueError(f"{urdf} has no link {link!r}")
    pieces = []
    for collision in element.findall("collision"):
        origin = collision.find("origin")
        pose = np.eye(4)
        if origin is not None:
            pose[:3, :3] = Rotation.from_euler("xyz", [float(v) for v in origin.get("rpy", "0 0 0").split()]).as_matrix()
            pose[:3, 3] = [float(v) for v in origin.get("xyz", "0 0 0").split()]
        pieces.append((urdf.parent / collision.find("geometry/mesh").get("filename"), pose))
    return pieces
