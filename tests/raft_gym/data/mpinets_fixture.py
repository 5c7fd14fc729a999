"""Writes the MπNets test-pickle fixtures of ``tests/raft_gym/test_mpinets_pickle.py``.

How the fixtures are made: MπNets' test sets are ``pickle.dump`` (default protocol: 4 on Python 3.8+) of
``{scene_type: {problem_type: [mpinets.mpinets_types.PlanningProblem, ...]}}`` built from geometrout 0.0.3.4
objects, under numpy 1.x. geometrout 0.1.3 (the version in /work/oracle) cannot make them: its SE3 holds
``pos`` / ``so3`` and its SO3 a numpy ``q``, where 0.0.3.4 holds ``_xyz`` / ``_so3`` and a pyquaternion
``Quaternion`` in ``_quat``. So this script registers stand-in classes under the 0.0.3.4 module paths
(``geometrout.transform.SE3`` / ``SO3``, ``geometrout.primitive.Cuboid`` / ``Cylinder``,
``pyquaternion.quaternion.Quaternion``, ``mpinets.mpinets_types.PlanningProblem``) whose instances carry exactly
the ``__dict__`` the real constructors set, in the same order, and pickles them with the standard pickler.
numpy 1.x paths (``numpy.core.multiarray._reconstruct`` / ``scalar``) are emitted through ``reducer_override``
with numpy's own array state, since the numpy here is 2.x.

``python tests/raft_gym/data/mpinets_fixture.py`` rewrites both fixtures:

* ``mpinets_problems.pkl``: protocol 4, numpy 1.x paths (as the released files);
* ``mpinets_problems_np2_p5.pkl``: protocol 5, numpy 2.x's own reduction (``numpy._core.numeric._frombuffer``).

``--check-real DIR [DIR ...]``: with geometrout==0.0.3.4 and pyquaternion==0.9.9 sources on those paths (not a
project dependency), also builds the same problems through the real constructors and checks that both pickles
are byte-identical to the stand-in ones (done once when the fixtures were made: identical).
"""
from __future__ import annotations

import contextlib
import dataclasses
import pickle
import sys
import types
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
MODULES = ("mpinets", "mpinets.mpinets_types", "geometrout", "geometrout.transform", "geometrout.primitive",
           "pyquaternion", "pyquaternion.quaternion")


def _plain(module: str, name: str, fields: tuple) -> type:
    def make(**kw):
        obj = object.__new__(cls)
        obj.__dict__.update((f, kw[f]) for f in fields)  # the 0.0.3.4 constructors' attribute order
        return obj
    cls = type(name, (), {"__module__": module, "__qualname__": name, "make": staticmethod(make)})
    return cls


def _problem_class(module: str) -> type:
    cls = dataclasses.make_dataclass("PlanningProblem", [
        "target", "target_volume", "q0", ("obstacles", object, None), ("obstacle_point_cloud", object, None),
        ("target_negative_volumes", object, dataclasses.field(default_factory=list))])
    cls.__module__ = module
    return cls


@contextlib.contextmanager
def standins():
    """Stand-in modules in ``sys.modules`` (restored afterwards); yields a namespace of builders."""
    saved = {m: sys.modules.get(m) for m in MODULES}
    mods = {m: types.ModuleType(m) for m in MODULES}
    ns = types.SimpleNamespace(
        SE3=_plain("geometrout.transform", "SE3", ("_xyz", "_so3")),
        SO3=_plain("geometrout.transform", "SO3", ("_quat",)),
        Quaternion=_plain("pyquaternion.quaternion", "Quaternion", ("q",)),
        Cuboid=_plain("geometrout.primitive", "Cuboid", ("_pose", "_dims")),
        Cylinder=_plain("geometrout.primitive", "Cylinder", ("_pose", "radius", "height")),
        PlanningProblem=_problem_class("mpinets.mpinets_types"))
    for attr, module in (("SE3", "geometrout.transform"), ("SO3", "geometrout.transform"),
                         ("Quaternion", "pyquaternion.quaternion"), ("Cuboid", "geometrout.primitive"),
                         ("Cylinder", "geometrout.primitive"), ("PlanningProblem", "mpinets.mpinets_types")):
        setattr(mods[module], attr, getattr(ns, attr))
    sys.modules.update(mods)
    try:
        yield ns
    finally:
        for m, old in saved.items():
            if old is None:
                sys.modules.pop(m, None)
            else:
                sys.modules[m] = old


def standin_builders(ns):
    """(pose, cuboid, cylinder) constructors with geometrout 0.0.3.4's signatures, on stand-ins."""
    def pose(xyz, quaternion):
        q = ns.Quaternion.make(q=np.asarray([float(v) for v in quaternion]))
        return ns.SE3.make(_xyz=np.asarray(xyz), _so3=ns.SO3.make(_quat=q))

    def cuboid(center, dims, quaternion):
        return ns.Cuboid.make(_pose=pose(center, quaternion), _dims=np.asarray(dims))

    def cylinder(center, radius, height, quaternion):
        return ns.Cylinder.make(_pose=pose(center, quaternion), radius=radius, height=height)
    return pose, cuboid, cylinder


C8, S8 = float(np.cos(np.pi / 8)), float(np.sin(np.pi / 8))
H = float(np.sqrt(0.5))
Q0 = [-0.017792, -0.760124, 0.019783, -2.342050, 0.029841, 1.541194, 0.753449]  # NEUTRAL (spec §2.3)


def problem_set(problem_cls, pose, cuboid, cylinder) -> dict:
    """The fixture's problems (known values asserted by the tests)."""
    table = cuboid([0.6, 0.0, 0.1], [0.4, 0.6, 0.2], [1.0, 0.0, 0.0, 0.0])
    can = cylinder([0.5, 0.2, 0.25], np.float64(0.05), 0.1, [C8, 0.0, 0.0, S8])
    board = cuboid([0.8, -0.3, 0.5], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0])  # zero-volume merged board
    t0 = pose([0.5, 0.1, 0.3], [0.0, 1.0, 0.0, 0.0])
    t1 = pose([0.45, -0.2, 0.35], [H, 0.0, 0.0, H])
    pocket = cuboid([0.7, 0.1, 0.4], [0.3, 0.25, 0.2], [C8, 0.0, 0.0, S8])
    other = cuboid([0.7, -0.2, 0.4], [0.3, 0.25, 0.2], [C8, 0.0, 0.0, S8])
    return {
        "tabletop": {"task_oriented": [
            problem_cls(target=t0, target_volume=cuboid([0.5, 0.1, 0.3], [0.05, 0.05, 0.05], [0.0, 1.0, 0.0, 0.0]),
                        q0=np.asarray(Q0), obstacles=[table, can]),
            problem_cls(target=t1, target_volume=cuboid([0.45, -0.2, 0.35], [0.05, 0.05, 0.05], [H, 0.0, 0.0, H]),
                        q0=np.asarray(Q0) + 0.1, obstacles=[table, board, can]),
        ]},
        "cubby": {"neutral_start": [
            problem_cls(target=pose([0.7, 0.1, 0.4], [0.5, 0.5, 0.5, 0.5]), target_volume=pocket,
                        q0=np.asarray(Q0), obstacles=[pocket, other], target_negative_volumes=[other]),
        ]},
    }


class Numpy1Pickler(pickle.Pickler):
    """Pickles numpy arrays / scalars with numpy 1.x's class paths (``numpy.core.multiarray``)."""

    def reducer_override(self, obj):
        if isinstance(obj, np.ndarray):
            return _NP1.reconstruct, (np.ndarray, (0,), b"b"), obj.__reduce__()[2]
        if isinstance(obj, np.generic):
            return _NP1.scalar, (obj.dtype, obj.tobytes())
        return NotImplemented


def _np1_functions() -> types.SimpleNamespace:
    def _reconstruct(*a):
        raise AssertionError("only pickled, never called")

    def scalar(*a):
        raise AssertionError("only pickled, never called")
    for f in (_reconstruct, scalar):
        f.__module__, f.__qualname__ = "numpy.core.multiarray", f.__name__
    return types.SimpleNamespace(reconstruct=_reconstruct, scalar=scalar)


_NP1 = _np1_functions()


@contextlib.contextmanager
def numpy1_paths():
    """A stand-in ``numpy.core.multiarray`` module holding the two functions, for ``Numpy1Pickler``."""
    name = "numpy.core.multiarray"
    saved = sys.modules.get(name)
    mod = types.ModuleType(name)
    mod._reconstruct, mod.scalar = _NP1.reconstruct, _NP1.scalar
    sys.modules[name] = mod
    try:
        yield
    finally:
        if saved is None:
            sys.modules.pop(name, None)
        else:
            sys.modules[name] = saved


def dumps_numpy1(obj, protocol: int = 4) -> bytes:
    import io
    buf = io.BytesIO()
    with numpy1_paths():
        Numpy1Pickler(buf, protocol=protocol).dump(obj)
    return buf.getvalue()


def standin_bytes() -> tuple[bytes, bytes]:
    with standins() as ns:
        data = problem_set(ns.PlanningProblem, *standin_builders(ns))
        return dumps_numpy1(data, 4), pickle.dumps(data, protocol=5)


def real_bytes(paths) -> tuple[bytes, bytes]:
    """The same problems from the real geometrout 0.0.3.4 / pyquaternion 0.9.9 constructors."""
    sys.path[:0] = [str(p) for p in paths]
    from geometrout.primitive import Cuboid, Cylinder
    from geometrout.transform import SE3
    from pyquaternion import Quaternion
    mod = types.ModuleType("mpinets.mpinets_types")
    mod.PlanningProblem = _problem_class("mpinets.mpinets_types")
    sys.modules.update({"mpinets": types.ModuleType("mpinets"), "mpinets.mpinets_types": mod})

    def pose(xyz, quaternion):
        return SE3(xyz=xyz, quaternion=Quaternion(np.asarray(quaternion)))
    data = problem_set(mod.PlanningProblem, pose, lambda c, d, q: Cuboid(center=c, dims=d, quaternion=q),
                       lambda c, r, h, q: Cylinder(center=c, radius=r, height=h, quaternion=q))
    return dumps_numpy1(data, 4), pickle.dumps(data, protocol=5)


def main(argv) -> None:
    p4, p5 = standin_bytes()
    (HERE / "mpinets_problems.pkl").write_bytes(p4)
    (HERE / "mpinets_problems_np2_p5.pkl").write_bytes(p5)
    print(f"wrote {len(p4)} + {len(p5)} bytes")
    if argv[:1] == ["--check-real"]:
        r4, r5 = real_bytes(argv[1:])
        print("real geometrout 0.0.3.4 pickles identical:", r4 == p4, r5 == p5)


if __name__ == "__main__":
    main(sys.argv[1:])
