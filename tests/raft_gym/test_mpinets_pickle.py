"""raft_gym.formats.mpinets_pickle: MπNets' test pickles read through a restricted unpickler.

Fixtures: ``data/mpinets_problems.pkl`` (protocol 4, numpy 1.x class paths, as the released files) and
``data/mpinets_problems_np2_p5.pkl`` (protocol 5, numpy 2.x), made by ``data/mpinets_fixture.py`` with
stand-ins of geometrout 0.0.3.4 / pyquaternion 0.9.9 (byte-identical to the real classes' pickles, checked
when they were made). Bad-input files are built here the same way. The writer's output is read back and
compared, as an object graph, with the fixture unpickled onto the same stand-ins.
"""
from __future__ import annotations

import importlib.util
import os
import pickle
import pickletools
import uuid
from pathlib import Path

import numpy as np
import pytest

from raft_gym.formats.mpinets_pickle import (MPINETS_CLASS_PATHS, NUMPY_CLASS_PATHS, read_mpinets_pickle,
                                           write_mpinets_pickle)
from raft_gym.scene.primitives import Cuboid, Cylinder

DATA = Path(__file__).parent / "data"
FIXTURE, FIXTURE_P5 = DATA / "mpinets_problems.pkl", DATA / "mpinets_problems_np2_p5.pkl"
_spec = importlib.util.spec_from_file_location("mpinets_fixture", DATA / "mpinets_fixture.py")
mf = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(mf)
C8, S8, H = np.cos(np.pi / 8), np.sin(np.pi / 8), np.sqrt(0.5)


def _error(path) -> str:
    with pytest.raises(ValueError) as info:
        read_mpinets_pickle(path)
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith(str(path)), msg
    return msg


def _write(tmp_path, edit, protocol=4, numpy1=True) -> Path:
    """A fixture-like file whose problem set ``edit(data, builders)`` changed."""
    with mf.standins() as ns:
        builders = mf.standin_builders(ns)
        data = mf.problem_set(ns.PlanningProblem, *builders)
        edit(data, ns, builders)
        raw = mf.dumps_numpy1(data, protocol) if numpy1 else pickle.dumps(data, protocol=protocol)
    path = tmp_path / f"problems_{uuid.uuid4().hex[:8]}.pkl"
    path.write_bytes(raw)
    return path


# ------------------------------------------------------------------------------------------- round trip
def test_fixture_known_values():
    problems = read_mpinets_pickle(FIXTURE)
    assert [(p.scene_type, p.problem_type, p.seed) for p in problems] == [
        ("tabletop", "task_oriented", 0), ("tabletop", "task_oriented", 1), ("cubby", "neutral_start", 0)]
    assert [p.info for p in problems] == [{"source": "mpinets_pickle", "index": i} for i in (0, 1, 0)]
    p0, p1, p2 = problems
    assert all(p.q_goal is None and p.scene is None for p in problems)
    np.testing.assert_array_equal(p0.q_start, mf.Q0)
    np.testing.assert_allclose(p1.q_start, np.asarray(mf.Q0) + 0.1)
    # target (w, x, y, z) = (0, 1, 0, 0): 180° about x; (√½, 0, 0, √½): 90° about z
    np.testing.assert_allclose(p0.goal_pose, [[1, 0, 0, 0.5], [0, -1, 0, 0.1], [0, 0, -1, 0.3], [0, 0, 0, 1]],
                               atol=1e-15)
    np.testing.assert_allclose(p1.goal_pose, [[0, -1, 0, 0.45], [1, 0, 0, -0.2], [0, 0, 1, 0.35], [0, 0, 0, 1]],
                               atol=1e-15)
    np.testing.assert_allclose(p2.goal_pose7, [0.7, 0.1, 0.4, 0.5, 0.5, 0.5, 0.5], atol=1e-15)
    table, can = p0.obstacles
    assert isinstance(table, Cuboid) and isinstance(can, Cylinder)
    np.testing.assert_array_equal(table.center, [0.6, 0.0, 0.1])
    np.testing.assert_array_equal(table.dims, [0.4, 0.6, 0.2])
    np.testing.assert_array_equal(table.quat, [1, 0, 0, 0])
    np.testing.assert_array_equal(can.center, [0.5, 0.2, 0.25])
    assert (can.radius, can.height) == (0.05, 0.1)  # radius pickled as a numpy float64 scalar
    np.testing.assert_allclose(can.quat, [C8, 0, 0, S8], atol=1e-15)
    assert [type(o).__name__ for o in p1.obstacles] == ["Cuboid", "Cuboid", "Cylinder"]
    assert p1.obstacles[1].is_zero_volume and not p1.obstacles[0].is_zero_volume  # merged board kept
    np.testing.assert_array_equal(p0.target_volume.dims, [0.05, 0.05, 0.05])
    np.testing.assert_array_equal(p0.target_volume.center, [0.5, 0.1, 0.3])
    assert p0.negative_volumes == [] and len(p2.negative_volumes) == 1
    np.testing.assert_array_equal(p2.negative_volumes[0].center, [0.7, -0.2, 0.4])
    np.testing.assert_array_equal(p2.target_volume.dims, [0.3, 0.25, 0.2])
    assert tuple(p2.primitives().cuboid_centers.shape) == (2, 3)


def test_numpy2_protocol5_reads_the_same():
    assert read_mpinets_pickle(FIXTURE_P5) == read_mpinets_pickle(FIXTURE)


def test_fixtures_are_what_the_generator_makes():
    p4, p5 = mf.standin_bytes()
    assert FIXTURE.read_bytes() == p4 and FIXTURE_P5.read_bytes() == p5


def test_non_contiguous_arrays_and_aliases(tmp_path):
    def edit(data, ns, b):
        data["tabletop"]["task_oriented"][0].q0 = np.arange(14.0)[::2]  # a strided view
        data["merged-cubby"] = data.pop("cubby")  # the generator's command-line spelling
    for protocol in (4, 5):
        problems = read_mpinets_pickle(_write(tmp_path, edit, protocol, numpy1=protocol == 4))
        np.testing.assert_array_equal(problems[0].q_start, np.arange(0.0, 14.0, 2.0))
        assert problems[2].scene_type == "merged_cubby"


# -------------------------------------------------------------------------------------------- malicious
@pytest.fixture
def marker():
    path = Path(f"/tmp/pwned_{uuid.uuid4().hex}")
    yield path
    assert not path.exists(), "the pickle ran a command"


def _refusal(path, what: str) -> None:
    assert _error(path) == (f"{path}: refused: the pickle asks for {what}, which is not part of MπNets' "
                            "problem format")


def test_refuses_os_system(tmp_path, marker):
    raw = b"cos\nsystem\n(S'touch " + str(marker).encode() + b"'\ntR."
    (tmp_path / "a.pkl").write_bytes(raw)
    _refusal(tmp_path / "a.pkl", "os.system")

    class Evil:
        def __reduce__(self):
            return os.system, (f"touch {marker}",)
    (tmp_path / "b.pkl").write_bytes(pickle.dumps({"tabletop": {"task_oriented": [Evil()]}}))
    _refusal(tmp_path / "b.pkl", f"{os.system.__module__}.system")  # pickled as posix.system


def test_refuses_eval_and_other_callables(tmp_path, marker):
    cases = {
        "builtins.eval": b"cbuiltins\neval\n(S\"__import__('os').system('touch " + str(marker).encode() + b"')\"\ntR.",
        "builtins.exec": b"cbuiltins\nexec\n(S\"open('" + str(marker).encode() + b"', 'w')\"\ntR.",
        "builtins.getattr": b"cbuiltins\ngetattr\n(cbuiltins\nobject\nS'__class__'\ntR.",
        "builtins.__import__": b"cbuiltins\n__import__\n(S'os'\ntR.",
        "subprocess.Popen": b"csubprocess\nPopen\n((S'touch'\nS'" + str(marker).encode() + b"'\nltR.",
        "copyreg._reconstructor": b"ccopyreg\n_reconstructor\n(cbuiltins\nobject\ncbuiltins\nobject\nNtR.",
        "geometrout.primitive.Sphere": b"\x80\x04cgeometrout.primitive\nSphere\n)\x81.",
    }
    for i, (what, raw) in enumerate(cases.items()):
        path = tmp_path / f"{i}.pkl"
        path.write_bytes(raw)
        _refusal(path, what)


def test_refuses_a_callable_hidden_in_a_problem(tmp_path, marker):
    class Evil:
        def __reduce__(self):
            return eval, (f"__import__('os').system('touch {marker}')",)

    def edit(data, ns, b):
        data["cubby"]["neutral_start"][0].obstacles.append(Evil())
    _refusal(_write(tmp_path, edit), "builtins.eval")


# -------------------------------------------------------------------------------------------- bad input
def test_unreadable_files(tmp_path):
    raw = FIXTURE.read_bytes()
    for name, data in (("text.pkl", b"not a pickle at all\n"), ("empty.pkl", b""),
                       ("truncated.pkl", raw[: len(raw) // 2]), ("cut.pkl", raw[:-1])):
        (tmp_path / name).write_bytes(data)
        assert "not a readable pickle" in _error(tmp_path / name)
    (tmp_path / "trailing.pkl").write_bytes(raw + b"junk")
    assert "trailing data" in _error(tmp_path / "trailing.pkl")
    assert "cannot read" in _error(tmp_path / "missing.pkl")


def test_wrong_structure(tmp_path):
    for data, expect in (([1, 2], "got list at the top level"),
                         ({"kitchen": {"task_oriented": []}}, "scene type must be one of"),
                         ({"cubby": [1]}, "'cubby' must map to a dict"),
                         ({"cubby": {"sideways": []}}, "problem type under 'cubby' must be one of"),
                         ({"cubby": {"neutral_goal": {}}}, "('cubby', 'neutral_goal') must hold a list"),
                         ({"cubby": {"neutral_goal": [3]}}, "('cubby', 'neutral_goal', 0): problem: expected "
                                                            "mpinets.mpinets_types.PlanningProblem")):
        path = tmp_path / "s.pkl"
        path.write_bytes(pickle.dumps(data))
        assert expect in _error(path)


@pytest.mark.parametrize("edit, where, expect", [
    (lambda d, ns, b: d["tabletop"]["task_oriented"][1].__dict__.pop("q0"), ("tabletop", "task_oriented", 1),
     "problem: mpinets.mpinets_types.PlanningProblem has no q0"),
    (lambda d, ns, b: setattr(d["cubby"]["neutral_start"][0], "q0", np.zeros(6)), ("cubby", "neutral_start", 0),
     "q0: expected shape (7,), got (6,)"),
    (lambda d, ns, b: setattr(d["cubby"]["neutral_start"][0], "q0", np.full(7, np.nan)),
     ("cubby", "neutral_start", 0), "q0: values must be finite"),
    (lambda d, ns, b: setattr(d["tabletop"]["task_oriented"][0], "q0", np.array(mf.Q0, dtype=object)),
     ("tabletop", "task_oriented", 0), "q0: unsupported array dtype 'O8' (the format has bool, int and float arrays)"),
    (lambda d, ns, b: setattr(d["tabletop"]["task_oriented"][0], "target", b[0]([0, 0, 0], [1, 1, 0, 0])),
     ("tabletop", "task_oriented", 0), "target._so3._quat.q: quaternion is not unit (norm 1.41421)"),
    (lambda d, ns, b: d["tabletop"]["task_oriented"][0].obstacles.append(b[1]([0, 0, 0], [1, 1], [1, 0, 0, 0])),
     ("tabletop", "task_oriented", 0), "obstacles[2]._dims: expected shape (3,), got (2,)"),
    (lambda d, ns, b: d["tabletop"]["task_oriented"][0].obstacles.append(b[2]([0, 0, 0], -1.0, 1.0, [1, 0, 0, 0])),
     ("tabletop", "task_oriented", 0), "obstacles[2].radius must be a finite number >= 0, got -1.0"),
    (lambda d, ns, b: setattr(d["cubby"]["neutral_start"][0], "target_volume", "pocket"),
     ("cubby", "neutral_start", 0), "target_volume: expected a geometrout Cuboid or Cylinder, got str"),
    (lambda d, ns, b: d["cubby"]["neutral_start"][0].target_negative_volumes.append(b[0]([0, 0, 0], [1, 0, 0, 0])),
     ("cubby", "neutral_start", 0), "target_negative_volumes[1]: expected a geometrout Cuboid or Cylinder, "
                                    "got geometrout.transform.SE3"),
])
def test_bad_fields_name_file_problem_and_field(tmp_path, edit, where, expect):
    path = _write(tmp_path, edit)
    assert _error(path) == f"{path}: {where}: {expect}"


# ---------------------------------------------------------------------------------------------- writer
def _tree(obj):
    """Class paths, attribute names, array shapes of an unpickled object graph (values left out)."""
    if isinstance(obj, np.ndarray):
        return ("ndarray", obj.shape, obj.dtype.str)
    if isinstance(obj, (float, np.floating)):
        return "number"
    if isinstance(obj, (list, tuple)):
        return [_tree(v) for v in obj]
    if isinstance(obj, dict):
        return {k: _tree(v) for k, v in obj.items()}
    if obj is None or isinstance(obj, str):
        return obj
    return (f"{type(obj).__module__}.{type(obj).__qualname__}", _tree(vars(obj)))


def test_write_round_trip_and_upstream_structure(tmp_path):
    problems = read_mpinets_pickle(FIXTURE)
    out = tmp_path / "written.pkl"
    write_mpinets_pickle(out, problems)
    assert read_mpinets_pickle(out) == problems
    globals_used = {arg.replace(" ", ".") for op, arg, _ in pickletools.genops(out.read_bytes())
                    if op.name == "GLOBAL"}
    assert globals_used <= set(MPINETS_CLASS_PATHS) | set(NUMPY_CLASS_PATHS)
    with mf.standins():  # what MπNets' own loader would build (the stand-ins carry geometrout 0.0.3.4's state)
        written, fixture = pickle.loads(out.read_bytes()), pickle.loads(FIXTURE.read_bytes())
        assert _tree(written) == _tree(fixture)


def test_write_groups_and_reindexes(tmp_path):
    a, b, c = read_mpinets_pickle(FIXTURE)
    out = tmp_path / "w.pkl"
    write_mpinets_pickle(out, [c, a, b, c])
    back = read_mpinets_pickle(out)
    assert [(p.scene_type, p.problem_type, p.seed) for p in back] == [
        ("cubby", "neutral_start", 0), ("cubby", "neutral_start", 1),
        ("tabletop", "task_oriented", 0), ("tabletop", "task_oriented", 1)]
    np.testing.assert_allclose(back[2].goal_pose, a.goal_pose, atol=1e-15)
    with pytest.raises(ValueError, match="items \\[1\\] are not"):
        write_mpinets_pickle(out, [a, "b"])
