"""MπNets' released test sets (``global_solvable_problems.pkl`` etc., benchmark spec §4.2), read safely.

The files are pickles of ``{scene_type: {problem_type: [mpinets.mpinets_types.PlanningProblem, ...]}}``
written with geometrout 0.0.3.4 (pinned by MπNets' Dockerfile) and numpy 1.x. :func:`read_mpinets_pickle`
never imports those packages and never calls anything the stream names: a restricted unpickler maps the few
class paths of that format to inert stand-ins that only record their constructor arguments and state, and
refuses every other global (``os.system``, ``builtins.eval``, ...) with one line. The recorded state is then
checked field by field and converted to :class:`raft_gym.problems.PlanningProblem`.
:func:`write_mpinets_pickle` emits the same format opcode by opcode (no object is pickled by reference).

What the stream holds (read from the sources of geometrout 0.0.3.4, pyquaternion 0.9.9 and MπNets; none of
these classes defines ``__slots__``, ``__reduce__``, ``__getstate__`` or ``__setstate__``, so each instance is
pickled as NEWOBJ of its class plus BUILD of its ``__dict__``):

* ``mpinets.mpinets_types.PlanningProblem`` (a dataclass; ``mpinets.types`` before the module's rename):
  ``target``, ``target_volume``, ``q0``, ``obstacles``, ``obstacle_point_cloud``, ``target_negative_volumes``;
* ``geometrout.transform.SE3``: ``_xyz`` (3,) and ``_so3``; ``geometrout.transform.SO3``: ``_quat``;
* ``pyquaternion.quaternion.Quaternion``: ``q`` (4,) in order (w, x, y, z) — pyquaternion's convention, and
  geometrout's ``SO3.wxyz`` is ``[scalar] + vector``; our quaternions are (w, x, y, z) too (no reordering);
* ``geometrout.primitive.Cuboid``: ``_pose`` (SE3), ``_dims`` (3,) full side lengths (geometrout's
  ``half_extents`` is ``dims / 2``); ``geometrout.primitive.Cylinder``: ``_pose``, ``radius``, ``height``
  (axis = local z), the module paths of geometrout 0.0.3.x, whose ``__init__`` exports nothing;
* numpy arrays: ``numpy.core.multiarray._reconstruct`` + ``numpy.ndarray`` + ``numpy.dtype`` (numpy 2:
  ``numpy._core.multiarray``; protocol 5: ``numpy[._]core.numeric._frombuffer``), numpy scalars
  (a ``radius`` drawn with numpy): ``numpy[._]core.multiarray.scalar``. Only numeric dtypes (bool, int,
  uint, float) are decoded; an object array is refused.

Python 3 pickles plain objects with NEWOBJ (protocol ≥ 2), so ``copyreg._reconstructor`` / ``builtins.object``
(protocols 0 and 1 only) are not mapped. The goal pose is ``target``: MπNets' ``PlanningProblem`` documents it as
"the target in the `right_gripper` frame", its generator plans with ``END_EFFECTOR_FRAME = "right_gripper"``
(``gen_data.py``) and revises hindsight goals with ``FrankaRobot.fk``, whose default frame is right_gripper
(spec §2.1). raft-gym's ``goal_pose`` is right_gripper as well, so the pose is taken as is. A stored
quaternion must be unit within 1e-5 (pyquaternion does not normalise an array it is given); it is then
normalised. The scene-type key ``merged-cubby`` (the generator's command-line spelling) reads as
``merged_cubby``. ``obstacle_point_cloud`` (depth-camera variants) is not kept.
"""
from __future__ import annotations

import io
import math
import os
import pickle
import re
import struct
from pathlib import Path

import numpy as np

from raft_gym.files import write_atomic
from raft_gym.problems import PROBLEM_TYPES, PlanningProblem, matrix_to_quat
from raft_gym.scene.primitives import Cuboid, Cylinder, quat_to_rotation
from raft_gym.scene.scenes import SCENE_TYPES
from raft_gym.validate import check_choice, check_number

__all__ = ["read_mpinets_pickle", "write_mpinets_pickle", "MPINETS_CLASS_PATHS", "NUMPY_CLASS_PATHS"]

SE3, SO3, QUAT = "geometrout.transform.SE3", "geometrout.transform.SO3", "pyquaternion.quaternion.Quaternion"
CUBOID, CYLINDER = "geometrout.primitive.Cuboid", "geometrout.primitive.Cylinder"
PROBLEM_PATHS = ("mpinets.mpinets_types.PlanningProblem", "mpinets.types.PlanningProblem")
MPINETS_CLASS_PATHS = (*PROBLEM_PATHS, SE3, SO3, QUAT, CUBOID, CYLINDER)
NUMPY_CLASS_PATHS = tuple(f"numpy.{core}.{name}" for core in ("core", "_core")
                          for name in ("multiarray._reconstruct", "multiarray.scalar", "numeric._frombuffer")
                          ) + ("numpy.ndarray", "numpy.dtype")
UNIT_TOL = 1e-5
SCENE_ALIASES = {"merged-cubby": "merged_cubby"}
_DTYPE_CODE = re.compile(r"[biuf][1248]")


class _Stub:
    """Inert stand-in for a class of the format: records arguments and BUILD state, does nothing else."""

    __slots__ = ("args", "kwargs", "state")
    path = "?"

    def __new__(cls, *args, **kwargs):
        obj = object.__new__(cls)
        obj.args, obj.kwargs, obj.state = args, kwargs, None
        return obj

    def __init__(self, *args, **kwargs):
        pass

    def __setstate__(self, state):
        self.state = state


def _stub_class(path: str) -> type:
    return type("Stub_" + path.replace(".", "_"), (_Stub,), {"__slots__": (), "path": path})


_STUBS = {path: _stub_class(path) for path in (*MPINETS_CLASS_PATHS, *NUMPY_CLASS_PATHS)}


def _is(obj, *paths: str) -> bool:
    return isinstance(obj, _Stub) and obj.path in paths


def _kind(obj) -> str:
    return obj.path if isinstance(obj, _Stub) else type(obj).__name__


class _Refused(ValueError):
    pass


class _Bad(ValueError):
    """A field that does not match the format; the message names the field."""


class _RestrictedUnpickler(pickle.Unpickler):
    """Resolves only MπNets' class paths (to stand-ins); any other global is refused before it is touched."""

    def __init__(self, file, label: str):
        super().__init__(file)
        self._label = label

    def find_class(self, module, name):
        stub = _STUBS.get(f"{module}.{name}")
        if stub is None:
            raise _Refused(f"{self._label}: refused: the pickle asks for {module}.{name}, "
                           "which is not part of MπNets' problem format")
        return stub


# ------------------------------------------------------------------------------------------ numpy values
def _dtype(obj, field: str) -> np.dtype:
    if not (_is(obj, "numpy.dtype") and len(obj.args) == 3 and isinstance(obj.args[0], str)
            and _DTYPE_CODE.fullmatch(obj.args[0])):
        code = obj.args[0] if _is(obj, "numpy.dtype") and obj.args else _kind(obj)
        raise _Bad(f"{field}: unsupported array dtype {code!r:.20} (the format has bool, int and float arrays)")
    state = obj.state
    order = state[1] if isinstance(state, tuple) and len(state) > 1 and state[1] in ("<", ">") else "="
    if isinstance(state, tuple) and len(state) > 4 and (state[3] is not None or state[4] is not None):
        raise _Bad(f"{field}: structured dtypes are not part of the format")
    return np.dtype(order + obj.args[0])


def _from_bytes(raw, dtype: np.dtype, shape, order: str, field: str) -> np.ndarray:
    if not isinstance(raw, (bytes, bytearray)):
        raise _Bad(f"{field}: array data must be bytes, got {_kind(raw)}")
    if not (isinstance(shape, tuple) and all(type(n) is int and n >= 0 for n in shape)):
        raise _Bad(f"{field}: bad array shape {shape!r:.40}")
    if len(raw) != math.prod(shape) * dtype.itemsize:
        raise _Bad(f"{field}: array data holds {len(raw)} bytes, shape {shape} needs "
                   f"{math.prod(shape) * dtype.itemsize}")
    return np.frombuffer(bytes(raw), dtype=dtype).reshape(shape, order=order).astype(np.float64)


def _array(obj, field: str) -> np.ndarray:
    """A float64 array from a pickled numpy array / scalar, a Python number or a (nested) list of them."""
    if _is(obj, "numpy.core.multiarray._reconstruct", "numpy._core.multiarray._reconstruct"):
        st = obj.state
        if not (len(obj.args) == 3 and obj.args[0] is _STUBS["numpy.ndarray"] and isinstance(st, tuple)
                and len(st) == 5):
            raise _Bad(f"{field}: malformed numpy array")
        return _from_bytes(st[4], _dtype(st[2], field), st[1], "F" if st[3] else "C", field)
    if _is(obj, "numpy.core.numeric._frombuffer", "numpy._core.numeric._frombuffer"):
        if len(obj.args) != 4 or obj.args[3] not in ("C", "F"):
            raise _Bad(f"{field}: malformed numpy array")
        buf, dtype, shape, order = obj.args
        return _from_bytes(buf, _dtype(dtype, field), shape, order, field)
    if _is(obj, "numpy.core.multiarray.scalar", "numpy._core.multiarray.scalar"):
        if len(obj.args) != 2:
            raise _Bad(f"{field}: malformed numpy scalar")
        return _from_bytes(obj.args[1], _dtype(obj.args[0], field), (), "C", field)
    if isinstance(obj, (list, tuple)):
        parts = [_array(v, field) for v in obj]
        if len({p.shape for p in parts}) > 1:
            raise _Bad(f"{field}: ragged nested list")
        return np.array(parts, dtype=np.float64).reshape(len(parts), *(parts[0].shape if parts else ()))
    if isinstance(obj, (int, float)) and not isinstance(obj, bool):
        return np.array(float(obj))
    raise _Bad(f"{field}: expected numbers, got {_kind(obj)}")


def _vector(obj, field: str, n: int) -> np.ndarray:
    arr = _array(obj, field)
    if arr.shape != (n,):
        raise _Bad(f"{field}: expected shape ({n},), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise _Bad(f"{field}: values must be finite")
    return arr


def _scalar(obj, field: str) -> float:
    arr = _array(obj, field)
    if arr.size != 1:
        raise _Bad(f"{field}: expected one number, got shape {arr.shape}")
    try:
        return check_number(field, float(arr.reshape(-1)[0]), minimum=0.0)
    except ValueError as e:
        raise _Bad(str(e)) from None


# ---------------------------------------------------------------------------------- geometrout objects
def _state(obj, paths: tuple, field: str, required: tuple) -> dict:
    """The ``__dict__`` recorded for a stand-in of one of ``paths``, with ``required`` keys present."""
    if not _is(obj, *paths):
        raise _Bad(f"{field}: expected {' or '.join(paths)}, got {_kind(obj)}")
    if obj.args or obj.kwargs or not isinstance(obj.state, dict):
        raise _Bad(f"{field}: {obj.path} was not pickled as a plain instance with a __dict__")
    missing = [k for k in required if k not in obj.state]
    if missing:
        raise _Bad(f"{field}: {obj.path} has no {', '.join(missing)}")
    return obj.state


def _pose(obj, field: str) -> tuple[np.ndarray, np.ndarray]:
    """(xyz, unit quaternion (w, x, y, z)) of a geometrout SE3."""
    se3 = _state(obj, (SE3,), field, ("_xyz", "_so3"))
    so3 = _state(se3["_so3"], (SO3,), f"{field}._so3", ("_quat",))
    quat = _state(so3["_quat"], (QUAT,), f"{field}._so3._quat", ("q",))
    q = _vector(quat["q"], f"{field}._so3._quat.q", 4)
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > UNIT_TOL:
        raise _Bad(f"{field}._so3._quat.q: quaternion is not unit (norm {norm:.6g})")
    return _vector(se3["_xyz"], f"{field}._xyz", 3), q / norm


def _primitive(obj, field: str) -> Cuboid | Cylinder:
    if not _is(obj, CUBOID, CYLINDER):
        raise _Bad(f"{field}: expected a geometrout Cuboid or Cylinder, got {_kind(obj)}")
    if _is(obj, CUBOID):
        st = _state(obj, (CUBOID,), field, ("_pose", "_dims"))
        center, quat = _pose(st["_pose"], f"{field}._pose")
        dims = _vector(st["_dims"], f"{field}._dims", 3)
        if (dims < 0).any():
            raise _Bad(f"{field}._dims: side lengths must be >= 0")
        return Cuboid(center=center, dims=dims, quat=quat)
    st = _state(obj, (CYLINDER,), field, ("_pose", "radius", "height"))
    center, quat = _pose(st["_pose"], f"{field}._pose")
    return Cylinder(center=center, radius=_scalar(st["radius"], f"{field}.radius"),
                    height=_scalar(st["height"], f"{field}.height"), quat=quat)


def _primitives(obj, field: str) -> list:
    if obj is None:
        return []
    if not isinstance(obj, list):
        raise _Bad(f"{field}: expected a list, got {_kind(obj)}")
    return [_primitive(o, f"{field}[{j}]") for j, o in enumerate(obj)]


def _convert(obj, scene_type: str, problem_type: str, index: int) -> PlanningProblem:
    st = _state(obj, PROBLEM_PATHS, "problem", ("target", "target_volume", "q0"))
    xyz, quat = _pose(st["target"], "target")
    goal = np.eye(4)
    goal[:3, :3], goal[:3, 3] = quat_to_rotation(quat), xyz
    return PlanningProblem(
        scene_type=scene_type, problem_type=problem_type, seed=index,
        obstacles=_primitives(st.get("obstacles"), "obstacles"), q_start=_vector(st["q0"], "q0", 7),
        goal_pose=goal, target_volume=_primitive(st["target_volume"], "target_volume"),
        negative_volumes=_primitives(st.get("target_negative_volumes", []), "target_negative_volumes"),
        q_goal=None, info={"source": "mpinets_pickle", "index": index})


# ---------------------------------------------------------------------------------------------- reader
def _load(path: Path):
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise ValueError(f"{path}: cannot read ({e.strerror or e})") from None
    stream = io.BytesIO(raw)
    try:
        data = _RestrictedUnpickler(stream, str(path)).load()
    except _Refused as e:
        raise ValueError(str(e)) from None
    except Exception as e:  # only stand-ins run during load: any failure means a malformed stream
        raise ValueError(f"{path}: not a readable pickle ({type(e).__name__}: {e})".replace("\n", " ")) from None
    if stream.tell() != len(raw):
        raise ValueError(f"{path}: {len(raw) - stream.tell()} bytes of trailing data after the pickle")
    return data


def read_mpinets_pickle(path: str | os.PathLike) -> list[PlanningProblem]:
    """Problems of one MπNets test pickle, in file order (scene type, problem type, list index).

    ``seed`` is the problem's index within its (scene_type, problem_type) list, ``info`` is
    ``{"source": "mpinets_pickle", "index": i}``, ``q_goal`` and ``scene`` are None. Any malformed input raises
    one ValueError line naming the file (and the problem and field where it is one problem's); a stream that
    reaches for a global outside the format is refused before anything is called. Nothing is returned partly.
    """
    path = Path(path)
    data = _load(path)
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected {{scene_type: {{problem_type: [PlanningProblem, ...]}}}}, "
                         f"got {_kind(data)} at the top level")
    out, seen = [], set()
    for scene_key, by_type in data.items():
        scene_type = SCENE_ALIASES.get(scene_key, scene_key)
        try:
            check_choice("scene type", scene_type, SCENE_TYPES)
            if not isinstance(by_type, dict):
                raise ValueError(f"scene type {scene_key!r} must map to a dict of problem types, got {_kind(by_type)}")
            for problem_type, problems in by_type.items():
                check_choice(f"problem type under {scene_key!r}", problem_type, PROBLEM_TYPES)
                if not isinstance(problems, list):
                    raise ValueError(f"({scene_key!r}, {problem_type!r}) must hold a list, got {_kind(problems)}")
                if (scene_type, problem_type) in seen:
                    raise ValueError(f"({scene_type!r}, {problem_type!r}) appears twice")
                seen.add((scene_type, problem_type))
                for i, obj in enumerate(problems):
                    try:
                        out.append(_convert(obj, scene_type, problem_type, i))
                    except (ValueError, TypeError, RecursionError) as e:
                        raise ValueError(f"({scene_type!r}, {problem_type!r}, {i}): {e}") from None
        except ValueError as e:
            raise ValueError(f"{path}: {e}".replace("\n", " ")) from None
    return out


# ---------------------------------------------------------------------------------------------- writer
class _Obj:
    """A geometrout / MπNets instance to emit: class path and ``__dict__`` (in the original attribute order)."""

    def __init__(self, path: str, state: dict):
        self.path, self.state = path, state


def _emit(out: list, v) -> None:
    """Protocol-3 opcodes for ``v``, written by hand: nothing is pickled by reference to a live object."""
    if v is None or isinstance(v, bool):
        out.append({None: pickle.NONE, True: pickle.NEWTRUE, False: pickle.NEWFALSE}[v])
    elif isinstance(v, int):
        out.append(pickle.BININT + struct.pack("<i", v))
    elif isinstance(v, float):
        out.append(pickle.BINFLOAT + struct.pack(">d", v))
    elif isinstance(v, (str, bytes)):
        data = v.encode("utf-8") if isinstance(v, str) else v
        out.append((pickle.BINUNICODE if isinstance(v, str) else pickle.BINBYTES) + struct.pack("<I", len(data)) + data)
    elif isinstance(v, tuple):
        out.append(pickle.MARK)
        for item in v:
            _emit(out, item)
        out.append(pickle.TUPLE)
    elif isinstance(v, list):
        out.append(pickle.EMPTY_LIST)
        if v:
            out.append(pickle.MARK)
            for item in v:
                _emit(out, item)
            out.append(pickle.APPENDS)
    elif isinstance(v, dict):
        out.append(pickle.EMPTY_DICT + pickle.MARK)
        for key, item in v.items():
            _emit(out, key)
            _emit(out, item)
        out.append(pickle.SETITEMS)
    elif isinstance(v, _Obj):  # default reduction of a plain instance: NEWOBJ of the class + BUILD of __dict__
        _global(out, v.path)
        out.append(pickle.EMPTY_TUPLE + pickle.NEWOBJ)
        _emit(out, v.state)
        out.append(pickle.BUILD)
    elif isinstance(v, np.ndarray):  # numpy 1.x's reduction of a C-ordered float64 array
        _global(out, "numpy.core.multiarray._reconstruct")
        out.append(pickle.MARK)
        _global(out, "numpy.ndarray")
        _emit(out, (0,))
        _emit(out, b"b")
        out.append(pickle.TUPLE + pickle.REDUCE + pickle.MARK)  # _reconstruct(ndarray, (0,), b"b"), then state
        _emit(out, 1)
        _emit(out, tuple(int(n) for n in v.shape))
        _global(out, "numpy.dtype")
        _emit(out, ("f8", False, True))
        out.append(pickle.REDUCE)
        _emit(out, (3, "<", None, None, None, -1, -1, 0))
        out.append(pickle.BUILD)
        _emit(out, False)
        _emit(out, np.ascontiguousarray(v, dtype="<f8").tobytes())
        out.append(pickle.TUPLE + pickle.BUILD)
    else:
        raise TypeError(f"cannot emit {type(v).__name__}")


def _global(out: list, path: str) -> None:
    module, name = path.rsplit(".", 1)
    out.append(pickle.GLOBAL + f"{module}\n{name}\n".encode("ascii"))


def _geo_pose(center, quat) -> _Obj:
    q = _Obj(QUAT, {"q": np.asarray(quat, dtype=np.float64)})
    return _Obj(SE3, {"_xyz": np.asarray(center, dtype=np.float64), "_so3": _Obj(SO3, {"_quat": q})})


def _geo_primitive(p: Cuboid | Cylinder) -> _Obj:
    if isinstance(p, Cuboid):
        return _Obj(CUBOID, {"_pose": _geo_pose(p.center, p.quat), "_dims": np.asarray(p.dims, dtype=np.float64)})
    return _Obj(CYLINDER, {"_pose": _geo_pose(p.center, p.quat), "radius": float(p.radius),
                           "height": float(p.height)})


def write_mpinets_pickle(path: str | os.PathLike, problems) -> Path:
    """Write problems as an MπNets test pickle (protocol 3, numpy 1.x class paths, geometrout 0.0.3.4 state).

    The stream is emitted opcode by opcode from the problems' values, so it holds exactly the class paths that
    :func:`read_mpinets_pickle` maps; MπNets' own loader (with geometrout 0.0.3.x) reads it. Problems are grouped
    by (scene_type, problem_type) in first-appearance order; ``seed``, ``info``, ``q_goal`` and ``scene`` are not
    part of the format and are dropped. The goal quaternion is written with w >= 0.
    """
    problems = list(problems)
    bad = [i for i, p in enumerate(problems) if not isinstance(p, PlanningProblem)]
    if bad:
        raise ValueError(f"write_mpinets_pickle needs PlanningProblem items; items {bad[:5]} are not")
    data: dict = {}
    for p in problems:
        pose = p.goal_pose
        data.setdefault(p.scene_type, {}).setdefault(p.problem_type, []).append(_Obj(PROBLEM_PATHS[0], {
            "target": _geo_pose(pose[:3, 3], matrix_to_quat(pose[:3, :3])),
            "target_volume": _geo_primitive(p.target_volume), "q0": np.asarray(p.q_start, dtype=np.float64),
            "obstacles": [_geo_primitive(o) for o in p.obstacles], "obstacle_point_cloud": None,
            "target_negative_volumes": [_geo_primitive(v) for v in p.negative_volumes]}))
    out = [pickle.PROTO + b"\x03"]
    _emit(out, data)
    out.append(pickle.STOP)
    return write_atomic(path, b"".join(out))
