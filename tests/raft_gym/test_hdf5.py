"""raft_gym.data.hdf5: round trips, files in MπNets' exact layout written with raw h5py, validation of
corrupt / foreign files, the atomic writer under SIGKILL, merging and DataLoader workers."""
import os
import pickle
import signal
import subprocess
import sys
import textwrap

import h5py
import numpy as np
import pytest
import torch

from pathlib import Path

from raft_gym.data import DatasetReader, DatasetWriter, DemoRecord, merge, write_shard
from raft_gym.data.hdf5_write import records_to_columns
from raft_gym.problems import PlanningProblem
from raft_gym.robot import JOINT_LIMITS, fk
from raft_gym.scene.primitives import Cuboid, Cylinder, quat_to_rotation

LO, HI = JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1]
REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def temporaries(path) -> list:
    """The temporary files a writer of ``path`` leaves beside it (raft_gym.files.atomic_path's names)."""
    path = Path(path)
    return sorted(path.parent.glob(f".{path.stem}.*.tmp{path.suffix}"))


def unit(rng, n=4):
    q = rng.normal(size=n)
    return q / np.linalg.norm(q)


def trajectory(rng, T=50):
    a, b = rng.uniform(LO, HI), rng.uniform(LO, HI)
    return a + np.linspace(0, 1, T)[:, None] * (b - a)


def obstacles(rng, n_cub, n_cyl, n_boards=0):
    obs = [Cuboid(rng.uniform(-1, 1, 3), rng.uniform(0.05, 0.5, 3), unit(rng)) for _ in range(n_cub)]
    for _ in range(n_boards):  # merged-cubby style zero-thickness boards, kept in storage
        obs.insert(int(rng.integers(len(obs) + 1)), Cuboid(rng.uniform(-1, 1, 3), [0.0, 0.4, 0.3], unit(rng)))
    obs += [Cylinder(rng.uniform(-1, 1, 3), rng.uniform(0.02, 0.2), rng.uniform(0.05, 0.4), unit(rng))
            for _ in range(n_cyl)]
    return obs


def record(rng, n_cub=3, n_cyl=1, n_boards=0, hybrid=True, expert="rrtconnect", problem=None):
    g = trajectory(rng)
    return DemoRecord(global_solution=g, obstacles=obstacles(rng, n_cub, n_cyl, n_boards),
                      scene_type=str(rng.choice(["tabletop", "cubby", "merged_cubby", "dresser"])),
                      problem_type=str(rng.choice(["task_oriented", "neutral_start", "neutral_goal"])),
                      seed=int(rng.integers(1 << 40)), q_start=g[0],
                      goal_pose=fk(torch.as_tensor(g[-1])).numpy(), expert=expert,
                      planning_time=float(rng.uniform(0, 5)),
                      hybrid_solution=trajectory(rng) if hybrid else None)


def same_primitives(got, expected):
    """Obstacle lists equal up to float32 storage (quaternions up to sign)."""
    assert [type(o) for o in got] == [type(o) for o in expected]
    for a, b in zip(got, expected):
        np.testing.assert_allclose(a.center, b.center, atol=1e-6)
        np.testing.assert_allclose(quat_to_rotation(a.quat), quat_to_rotation(b.quat), atol=1e-6)
        if isinstance(a, Cuboid):
            np.testing.assert_allclose(a.dims, b.dims, atol=1e-6)
        else:
            np.testing.assert_allclose([a.radius, a.height], [b.radius, b.height], atol=1e-6)


# ---------------------------------------------------------------------------------------------- round trip
def test_round_trip_padding_zero_volume_and_hybrid_selection(tmp_path):
    rng = np.random.default_rng(0)
    shapes = [(0, 0, 0), (2, 0, 1), (5, 3, 0), (1, 1, 2), (3, 2, 1), (4, 0, 0), (2, 1, 0)]
    recs = [record(rng, c, y, b, hybrid=i % 3 != 1, expert=["rrtconnect", "bitstar"][i % 2])
            for i, (c, y, b) in enumerate(shapes)]
    goal = PlanningProblem(scene_type="cubby", problem_type="neutral_goal", seed=7, obstacles=recs[2].obstacles,
                           q_start=recs[2].q_start, goal_pose=fk(torch.as_tensor(recs[2].global_solution[-1])).numpy(),
                           target_volume=Cuboid([0.5, 0, 0.4], [0.05] * 3))
    recs[2] = DemoRecord.from_problem(goal, recs[2].global_solution, recs[2].hybrid_solution, expert="bitstar",
                                      planning_time=1.5)
    path = tmp_path / "demos.hdf5"
    with DatasetWriter(path, chunk_rows=3, attrs={"generator": "test"}) as w:
        w.append(recs[0])
        w.append(recs[1:])
    assert not temporaries(path)

    with h5py.File(path, "r") as f:  # raw layout: MπNets names at the root, float32, C / Y trimmed
        assert f["cuboid_centers"].shape == (7, 5, 3) and f["cylinder_radii"].shape == (7, 3, 1)
        assert all(f[k].dtype == np.float32 for k in ("global_solutions", "hybrid_solutions", "cuboid_dims"))
        assert not f["cuboid_quaternions"][0].any() and not f["cylinder_quaternions"][5].any()  # zero padding
        assert not f["hybrid_solutions"][1].any() and f["hybrid_solutions"][0].any()
        assert f.attrs["format"] == "raft_gym.demos" and f.attrs["num_rows"] == 7 and f.attrs["generator"] == "test"

    reader = DatasetReader(path)
    assert len(reader) == 7 and reader.layout.num_cuboids == 5 and reader.layout.num_cylinders == 3
    for i, r in enumerate(recs):
        item = reader[i]
        np.testing.assert_allclose(item["trajectory"], r.global_solution, atol=1e-6)
        scene = reader.primitives(i, dtype=torch.float64)
        same_primitives(scene.to_obstacles(), [o for o in r.obstacles if not o.is_zero_volume])
        cubs = [o for o in r.obstacles if isinstance(o, Cuboid)]
        assert scene.cuboid_mask.tolist() == [not c.is_zero_volume for c in cubs] + [False] * (5 - len(cubs))
        assert (scene.cuboid_quats[len(cubs):] == torch.tensor([1.0, 0, 0, 0], dtype=torch.float64)).all()
        assert (item["scene_type"], item["problem_type"], item["expert"]) == (r.scene_type, r.problem_type, r.expert)
        assert item["seed"] == r.seed and item["planning_time"] == pytest.approx(r.planning_time, rel=1e-6)
        np.testing.assert_array_equal(item["q_start"], r.q_start)
        # goal_pose (stored) and target_pose (FK of the last config) against the pose matrix, via an
        # independent quaternion → matrix conversion
        pose = fk(torch.as_tensor(item["trajectory"][-1], dtype=torch.float64)).numpy()
        for key, tol in (("goal_pose", 1e-5), ("target_pose", 1e-9)):
            np.testing.assert_allclose(item[key][:3], pose[:3, 3], atol=tol)
            np.testing.assert_allclose(quat_to_rotation(item[key][3:]), pose[:3, :3], atol=tol)
            assert item[key][3] >= 0
    assert reader.problem(2) == goal
    with pytest.raises(ValueError, match="no stored problem_json"):
        reader.problem(0)

    batch = reader.get_batch([4, 0, 4, 6])  # unsorted with a duplicate
    for j, i in enumerate([4, 0, 4, 6]):
        np.testing.assert_allclose(batch["trajectory"][j].numpy(), reader[i]["trajectory"])
        assert batch["expert"][j] == reader.labels["expert"].index(recs[i].expert)
    assert batch["cuboid_mask"].dtype == torch.bool and batch["seed"].dtype == torch.int64
    assert batch["cylinder_radii"].shape == (4, 3) and batch["trajectory"].dtype == torch.float32

    hybrid = DatasetReader(path, expert="hybrid")
    has = [i for i, r in enumerate(recs) if r.hybrid_solution is not None]
    assert hybrid.rows.tolist() == has and len(hybrid) == len(has)
    for j, i in enumerate(has):
        np.testing.assert_allclose(hybrid[j]["trajectory"], recs[i].hybrid_solution, atol=1e-6)
    assert [it["row"] for it in hybrid] == has


def test_writer_rejects_bad_records(tmp_path):
    rng = np.random.default_rng(1)
    with pytest.raises(ValueError, match="global_solution"):
        DemoRecord(**{**record(rng).__dict__, "global_solution": np.full((50, 7), np.nan)})
    with pytest.raises(ValueError, match="scene_type"):
        DemoRecord(**{**record(rng).__dict__, "scene_type": "kitchen"})
    with DatasetWriter(tmp_path / "a.hdf5", max_cuboids=2) as w:
        with pytest.raises(ValueError, match="at most 2 primitives"):
            w.append(record(rng, n_cub=3))
        with pytest.raises(ValueError, match="global_solutions"):
            w.append(DemoRecord(**{**record(rng, n_cub=1).__dict__, "global_solution": np.zeros((30, 7)),
                                   "hybrid_solution": None}))
        w.append(record(rng, n_cub=2))
    assert len(DatasetReader(tmp_path / "a.hdf5")) == 1
    with pytest.raises(RuntimeError):  # an exception inside the block aborts: nothing at path
        with DatasetWriter(tmp_path / "b.hdf5") as w:
            w.append(record(rng))
            raise RuntimeError("generator crashed")
    assert not os.path.exists(tmp_path / "b.hdf5") and not temporaries(tmp_path / "b.hdf5")


# ---------------------------------------------------------------------------------------------- MπNets files
def write_mpinets(path, solutions, cuboids, cylinders=None, keys=("global_solutions", "hybrid_solutions")):
    """A file exactly as upstream writes it: datasets created without dtype (h5py's default "f4", spelled out
    because h5py 3.16 deprecates the implicit form), only MπNets keys.
    ``cuboids`` / ``cylinders``: per-row lists of (center, dims | (radius, height), quat), padded with zero rows."""
    N, C = len(solutions["global_solutions"]), max(map(len, cuboids))
    with h5py.File(path, "w") as f:
        for k in keys:
            f.create_dataset(k, (N, 50, 7), "f4")[...] = solutions[k]
        cc, cd, cq = (f.create_dataset(k, (N, C, d), "f4") for k, d in
                      (("cuboid_centers", 3), ("cuboid_dims", 3), ("cuboid_quaternions", 4)))
        for i, row in enumerate(cuboids):
            for j, (c, d, q) in enumerate(row):
                cc[i, j], cd[i, j], cq[i, j] = c, d, q
        if cylinders is not None:
            Y = max(map(len, cylinders))
            yc, yr, yh, yq = (f.create_dataset(k, (N, Y, d), "f4") for k, d in
                              (("cylinder_centers", 3), ("cylinder_radii", 1), ("cylinder_heights", 1),
                               ("cylinder_quaternions", 4)))
            for i, row in enumerate(cylinders):
                for j, (c, (r, h), q) in enumerate(row):
                    yc[i, j], yr[i, j], yh[i, j], yq[i, j] = c, r, h, q


@pytest.fixture
def mpinets_file(tmp_path):
    rng = np.random.default_rng(2)
    g = np.stack([trajectory(rng) for _ in range(4)])
    h = np.stack([trajectory(rng) for _ in range(4)])
    h[1] = 0.0  # hybrid failed on row 1
    q = [0.9238795, 0.0, 0.0, 0.3826834]  # 45° about z
    cuboids = [[([0.5, 0.0, 0.2], [0.1, 0.2, 0.3], q)],
               [([0.1, 0.2, 0.3], [1.0, 1.0, 0.02], [1, 0, 0, 0]), ([0.4, 0.4, 0.4], [0.0, 0.3, 0.3], q),
                ([0.0, -0.5, 0.1], [0.2, 0.2, 0.2], [0, 1, 0, 0])],
               [([0.2, 0.2, 0.2], [0.3, 0.3, 0.3], [1, 0, 0, 0])] * 2,
               []]
    cylinders = [[([0.3, 0.3, 0.3], (0.05, 0.2), [1, 0, 0, 0]), ([0.0, 0.6, 0.1], (0.1, 0.3), q)],
                 [], [([0.0, 0.0, 0.5], (0.02, 0.1), [0, 0, 1, 0])], []]
    path = tmp_path / "train.hdf5"
    write_mpinets(path, {"global_solutions": g, "hybrid_solutions": h}, cuboids, cylinders)
    return path, g, h, cuboids, cylinders


def test_mpinets_layout_loads_primitives_and_trajectories(mpinets_file):
    path, g, h, cuboids, cylinders = mpinets_file
    reader = DatasetReader(path)
    assert len(reader) == 4 and not reader.layout.has_extras and reader.labels == {}
    for i in range(4):
        item = reader[i]
        np.testing.assert_allclose(item["trajectory"], g[i].astype(np.float32))
        assert "scene_type" not in item and "q_start" not in item
        expected = [Cuboid(c, d, qq) for c, d, qq in cuboids[i] if np.prod(d) > 0]
        expected += [Cylinder(c, r, hh, qq) for c, (r, hh), qq in cylinders[i]]
        same_primitives(reader.primitives(i).to_obstacles(), expected)
    scene = reader.primitives(1)  # hand-worked: board (zero x dim) and the padding rows masked
    assert scene.cuboid_mask.tolist() == [True, False, True] and scene.cylinder_mask.tolist() == [False, False]
    np.testing.assert_array_equal(scene.cylinder_quats.numpy(), [[1, 0, 0, 0]] * 2)
    assert reader.primitives(3).cuboid_mask.tolist() == [False] * 3
    hybrid = DatasetReader(path, expert="hybrid")
    assert hybrid.rows.tolist() == [0, 2, 3]
    np.testing.assert_allclose(hybrid.get_batch([1])["trajectory"][0].numpy(), h[2].astype(np.float32))
    # only the selected expert's key is needed: a hybrid-only file opens for hybrid, not for global
    only = path.parent / "hybrid_only.hdf5"
    write_mpinets(only, {"global_solutions": g, "hybrid_solutions": h}, cuboids, cylinders, keys=("hybrid_solutions",))
    assert len(DatasetReader(only, expert="hybrid")) == 3
    with pytest.raises(ValueError, match="'global_solutions': missing"):
        DatasetReader(only)


def test_missing_cylinder_keys_give_one_dummy_cylinder(tmp_path, mpinets_file):
    _, g, h, cuboids, _ = mpinets_file
    path = tmp_path / "no_cyl.hdf5"
    write_mpinets(path, {"global_solutions": g, "hybrid_solutions": h}, cuboids)
    reader = DatasetReader(path)
    assert reader.layout.num_cylinders == 1 and not reader.layout.has_cylinders
    item = reader[0]
    assert item["cylinder_centers"].shape == (1, 3) and item["cylinder_radii"].shape == (1,)
    np.testing.assert_array_equal(item["cylinder_quats"], [[1, 0, 0, 0]])
    assert not item["cylinder_mask"].any()
    assert all(isinstance(o, Cuboid) for o in reader.primitives(1).to_obstacles())
    assert reader.get_batch([0, 1, 2])["cylinder_mask"].shape == (3, 1)
    reader.close()
    with h5py.File(path, "a") as f:
        f.create_dataset("cylinder_radii", (4, 1, 1), "f4")
    with pytest.raises(ValueError, match=f"{path}.*'cylinder_centers'.*missing"):
        DatasetReader(path)


# ---------------------------------------------------------------------------------------------- bad files
def test_corrupt_truncated_and_foreign_files_raise_value_error(tmp_path, mpinets_file):
    src, g, h, cuboids, cylinders = mpinets_file
    raw = src.read_bytes()
    rng = np.random.default_rng(3)
    ours = write_shard(tmp_path / "ours.hdf5", [record(rng) for _ in range(3)])
    for name, data in (("half.hdf5", raw[:len(raw) // 2]), ("cut.hdf5", raw[:-16]),
                       ("ours_cut.hdf5", open(ours, "rb").read()[:-100]), ("text.hdf5", b"not hdf5\n" * 100)):
        p = tmp_path / name
        p.write_bytes(data)
        with pytest.raises(ValueError, match=str(p)):
            DatasetReader(p)

    def broken(edit, match):
        p = tmp_path / "broken.hdf5"
        p.write_bytes(raw)
        with h5py.File(p, "a") as f:
            edit(f)
        with pytest.raises(ValueError, match=f"{p}.*{match}"):
            DatasetReader(p)

    def replace(key, data):
        def edit(f):
            del f[key]
            f[key] = data
        return edit
    broken(replace("cuboid_dims", np.zeros((4, 3, 2), np.float32)), "'cuboid_dims'.*shape")
    broken(lambda f: f.__delitem__("cuboid_quaternions"), "'cuboid_quaternions': missing")
    broken(replace("cuboid_centers", np.zeros((3, 3, 3), np.float32)), "row counts differ")
    broken(replace("cylinder_heights", np.zeros((4, 5, 1), np.float32)), "second dimension")
    broken(replace("global_solutions", np.zeros((4, 50, 7), np.int32)), "'global_solutions'.*floating")
    broken(lambda f: f.attrs.__setitem__("format", "someone.else"), "format attribute")
    p = tmp_path / "ours_missing.hdf5"
    p.write_bytes(open(ours, "rb").read())
    with h5py.File(p, "a") as f:
        del f["raft_gym/seed"]
    with pytest.raises(ValueError, match=f"{p}.*'raft_gym/seed': missing"):
        DatasetReader(p)


def test_nan_in_solutions_rejected(tmp_path, mpinets_file):
    _, g, h, cuboids, cylinders = mpinets_file
    h = h.copy()
    h[2, 17, 3] = np.nan
    path = tmp_path / "nan.hdf5"
    write_mpinets(path, {"global_solutions": g, "hybrid_solutions": h}, cuboids, cylinders)
    with pytest.raises(ValueError, match=f"{path}.*'hybrid_solutions': row 2 contains NaN"):
        DatasetReader(path, expert="hybrid")
    assert len(DatasetReader(path, expert="global")) == 4  # only the selected expert is scanned
    rng = np.random.default_rng(8)
    with pytest.raises(ValueError, match="hybrid_solution"):
        DemoRecord(**{**record(rng).__dict__, "hybrid_solution": h[2]})
    cols = records_to_columns([record(rng)])
    cols["hybrid_solutions"][0, 3, 3] = np.nan
    with DatasetWriter(tmp_path / "w.hdf5") as w:
        with pytest.raises(ValueError, match="'hybrid_solutions' contains NaN"):
            w.append_columns(cols)
        with pytest.raises(ValueError, match="columns missing"):
            w.append_columns({"global_solutions": cols["global_solutions"]})


# ---------------------------------------------------------------------------------------------- atomic writer
WRITER_SCRIPT = textwrap.dedent("""
    import sys, time
    import numpy as np
    sys.path.insert(0, {repo!r}); sys.path.insert(0, {tests!r})
    from test_hdf5 import record
    from raft_gym.data import DatasetWriter
    rng = np.random.default_rng(4)
    w = DatasetWriter(sys.argv[1], chunk_rows=8)
    for _ in range(40):
        w.append(record(rng))
    w.flush()
    print("flushed", flush=True)
    time.sleep(120)
""")


def kill_mid_write(path) -> Path:
    """Kill a writer of ``path`` after its first flush; returns the temporary it leaves."""
    script = WRITER_SCRIPT.format(repo=REPO, tests=os.path.dirname(os.path.abspath(__file__)))
    before = set(temporaries(path))
    proc = subprocess.Popen([sys.executable, "-c", script, str(path)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "flushed"
        (tmp,) = set(temporaries(path)) - before
        assert os.path.getsize(tmp) > 0
        os.kill(proc.pid, signal.SIGKILL)
        assert proc.wait(timeout=30) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return tmp


def test_atomic_writer_survives_sigkill(tmp_path):
    path = tmp_path / "shard.hdf5"
    left = kill_mid_write(path)
    assert not os.path.exists(path)  # the killed writer left only its temporary
    rng = np.random.default_rng(5)
    write_shard(path, [record(rng) for _ in range(5)])
    assert len(DatasetReader(path)) == 5 and temporaries(path) == [left]  # the finished writer left none
    kill_mid_write(path)  # a second killed writer leaves the previous complete file intact
    assert len(DatasetReader(path)) == 5


# ---------------------------------------------------------------------------------------------- merge
def test_merge_shards_with_different_widths(tmp_path, mpinets_file):
    rng = np.random.default_rng(6)
    a = [record(rng, 2, 0, hybrid=False, expert="bitstar"), record(rng, 1, 0, expert="bitstar")]
    b = [record(rng, 4, 3, 1, expert="rrtconnect"), record(rng, 0, 1, hybrid=False, expert="bitstar"),
         record(rng, 3, 2, expert="aorrtc")]
    pa, pb = write_shard(tmp_path / "a.hdf5", a), write_shard(tmp_path / "b.hdf5", b, compression="gzip")
    out = merge([pa, pb], tmp_path / "merged.hdf5", chunk_rows=2)
    recs = a + b
    with h5py.File(out, "r") as f:
        assert f["cuboid_dims"].shape == (5, 5, 3) and f["cylinder_quaternions"].shape == (5, 3, 4)
        assert not f["cuboid_quaternions"][0, 2:].any() and not f["cylinder_centers"][:2].any()
        assert "a.hdf5" in f.attrs["merged_from"]
    reader = DatasetReader(out)
    assert len(reader) == 5
    for i, r in enumerate(recs):
        np.testing.assert_allclose(reader[i]["trajectory"], r.global_solution, atol=1e-6)
        same_primitives(reader.primitives(i).to_obstacles(), [o for o in r.obstacles if not o.is_zero_volume])
        assert (reader[i]["expert"], reader[i]["seed"]) == (r.expert, r.seed)
    assert DatasetReader(out, expert="hybrid").rows.tolist() == [1, 2, 4]
    with pytest.raises(ValueError, match="missing 'format'"):
        merge([pa, mpinets_file[0]], tmp_path / "bad.hdf5")
    cut = tmp_path / "cut.hdf5"
    cut.write_bytes(open(pb, "rb").read()[:-64])
    with pytest.raises(ValueError, match=str(cut)):
        merge([pa, cut], tmp_path / "bad.hdf5")
    assert not os.path.exists(tmp_path / "bad.hdf5") and not temporaries(tmp_path / "bad.hdf5")


# ---------------------------------------------------------------------------------------------- workers
def test_reader_in_dataloader_workers_and_pickle(mpinets_file, tmp_path):
    rng = np.random.default_rng(7)
    path = write_shard(tmp_path / "w.hdf5", [record(rng, int(rng.integers(0, 4)), 1) for _ in range(10)])
    reader = DatasetReader(path)
    reader[0]  # the parent holds an open handle; workers must open their own
    clone = pickle.loads(pickle.dumps(reader))
    np.testing.assert_array_equal(clone[3]["trajectory"], reader[3]["trajectory"])
    loader = torch.utils.data.DataLoader(reader, batch_size=4, num_workers=2)
    got = torch.cat([b["trajectory"] for b in loader])
    np.testing.assert_array_equal(got.numpy(), reader.get_batch(range(10))["trajectory"].numpy())
    reader.close()
