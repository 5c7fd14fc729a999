"""The four MπNets scene families as pure functions of a seed (benchmark spec §1).

``generate_scene(scene_type, seed)`` draws one scene with ``np.random.default_rng(seed)``: the
family's own sampler (``tabletop.py``, ``cubby.py``, ``dresser.py``) and then the pipeline's
rejection rule (spec §0.2: redraw, from the same generator, while the scene has ≥ 40 cuboids or
≥ 40 cylinders, or the family sampler itself rejected the draw). The OMPL solvability check of the
pipeline belongs to the expert and is not applied here.

A ``Scene`` holds the obstacles in upstream list order (zero-volume merged-cubby boards kept as
zero-volume cuboids, spec §11.3), the support volumes where task-oriented targets are drawn, and
family metadata for the problem sampler (documented in each family module). No scene has a floor
primitive (spec §11.8). Scenes serialise to plain JSON-safe dicts and back exactly.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from raft_gym.scene.cubby import sample_cubby, sample_merged_cubby
from raft_gym.scene.dresser import sample_dresser
from raft_gym.scene.primitives import Cuboid, Cylinder, Primitives
from raft_gym.scene.tabletop import sample_tabletop
from raft_gym.validate import check_choice, check_seed

__all__ = ["SCENE_TYPES", "MAX_CUBOIDS", "MAX_CYLINDERS", "Scene", "generate_scene", "primitive_to_dict",
           "primitive_from_dict"]

SCENE_TYPES = ("tabletop", "cubby", "merged_cubby", "dresser")
MAX_CUBOIDS = 40  # pipeline cut-offs (spec §0.2): a scene needs fewer than these
MAX_CYLINDERS = 40


def primitive_to_dict(p: Cuboid | Cylinder) -> dict:
    """A primitive as a tagged dict of plain floats."""
    if isinstance(p, Cuboid):
        return {"primitive": "cuboid", "center": p.center.tolist(), "dims": p.dims.tolist(),
                "quat": p.quat.tolist()}
    if isinstance(p, Cylinder):
        return {"primitive": "cylinder", "center": p.center.tolist(), "radius": p.radius,
                "height": p.height, "quat": p.quat.tolist()}
    raise ValueError(f"expected Cuboid or Cylinder, got {type(p).__name__}")


def primitive_from_dict(d: dict) -> Cuboid | Cylinder:
    """Inverse of ``primitive_to_dict``."""
    kind = d.get("primitive") if isinstance(d, dict) else None
    try:
        if kind == "cuboid":
            return Cuboid(d["center"], d["dims"], d["quat"])
        if kind == "cylinder":
            return Cylinder(d["center"], d["radius"], d["height"], d["quat"])
    except KeyError as e:
        raise ValueError(f"{kind} dict is missing the key {e}") from None
    raise ValueError(f"not a primitive dict (needs 'primitive' = 'cuboid' or 'cylinder'): {d!r}")


def _plain(v: Any) -> Any:
    """Metadata value → JSON-safe plain value (primitives become tagged dicts)."""
    if isinstance(v, (Cuboid, Cylinder)):
        return primitive_to_dict(v)
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple, np.ndarray)):
        return [_plain(x) for x in v]
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        if not np.isfinite(v):
            raise ValueError(f"metadata holds a non-finite float {v}")
        return float(v)
    if isinstance(v, str) or v is None:
        return v
    raise ValueError(f"metadata value of type {type(v).__name__} is not serialisable")


def _unplain(v: Any) -> Any:
    if isinstance(v, dict):
        if "primitive" in v:
            return primitive_from_dict(v)
        return {k: _unplain(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_unplain(x) for x in v]
    return v


@dataclass(eq=False)
class Scene:
    """One generated scene.

    scene_type: one of ``SCENE_TYPES``; seed: the seed it was generated from;
    obstacles: Cuboid / Cylinder list in upstream order; support_volumes: Cuboid list (tabletop:
    target bands over the task tables; cubby and merged cubby: the 4 pockets; dresser: one volume
    per drawer); metadata: family-specific plain values (ints, floats, bools, str, lists, dicts,
    primitives). Equality compares the serialised form exactly.
    """

    scene_type: str
    seed: int
    obstacles: list = field(default_factory=list)
    support_volumes: list = field(default_factory=list)
    metadata: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.scene_type not in SCENE_TYPES:
            raise ValueError(f"scene_type must be one of {SCENE_TYPES}, got {self.scene_type!r}")
        for name, items, kinds in (("obstacles", self.obstacles, (Cuboid, Cylinder)),
                                   ("support_volumes", self.support_volumes, (Cuboid,))):
            bad = [type(o).__name__ for o in items if not isinstance(o, kinds)]
            if bad:
                raise ValueError(f"Scene.{name} must hold {[k.__name__ for k in kinds]}, got {sorted(set(bad))}")

    @property
    def cuboids(self) -> list[Cuboid]:
        return [o for o in self.obstacles if isinstance(o, Cuboid)]

    @property
    def cylinders(self) -> list[Cylinder]:
        return [o for o in self.obstacles if isinstance(o, Cylinder)]

    def primitives(self, dtype=torch.float32, device="cpu") -> Primitives:
        """The obstacles as single-scene padded tensors (zero-volume boards masked out)."""
        return Primitives.from_scene(self.obstacles, dtype=dtype, device=device)

    def to_dict(self) -> dict:
        """Plain JSON-safe dict (lists / floats / ints / str / bools); ``from_dict`` inverts it exactly."""
        return {"scene_type": self.scene_type, "seed": int(self.seed),
                "obstacles": [primitive_to_dict(o) for o in self.obstacles],
                "support_volumes": [primitive_to_dict(v) for v in self.support_volumes],
                "metadata": _plain(self.metadata)}

    @classmethod
    def from_dict(cls, d: dict) -> "Scene":
        missing = {"scene_type", "seed", "obstacles", "support_volumes", "metadata"} - set(d)
        if missing:
            raise ValueError(f"scene dict is missing {sorted(missing)}")
        return cls(scene_type=d["scene_type"], seed=int(d["seed"]),
                   obstacles=[primitive_from_dict(o) for o in d["obstacles"]],
                   support_volumes=[primitive_from_dict(v) for v in d["support_volumes"]],
                   metadata=_unplain(d["metadata"]))

    def __eq__(self, other) -> bool:
        return isinstance(other, Scene) and self.to_dict() == other.to_dict()


def generate_scene(scene_type: str, seed: int) -> Scene:
    """Draw a ``scene_type`` scene from ``np.random.default_rng(seed)`` (same seed ⇒ same scene)."""
    samplers = {"tabletop": sample_tabletop, "cubby": sample_cubby,
                "merged_cubby": sample_merged_cubby, "dresser": sample_dresser}
    check_choice("scene_type", scene_type, SCENE_TYPES)
    seed = check_seed(seed)
    rng = np.random.default_rng(int(seed))
    while True:
        parts = samplers[scene_type](rng)
        if parts is None:
            continue
        obstacles, support_volumes, metadata = parts
        scene = Scene(scene_type, int(seed), obstacles, support_volumes, metadata)
        if len(scene.cuboids) < MAX_CUBOIDS and len(scene.cylinders) < MAX_CYLINDERS:
            return scene
