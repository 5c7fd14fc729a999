"""agents.data on compact shards (raft-gym generate's format): anchors from the exact stored paths, scenes and
clouds from the stored primitives, per-expert rows, the stored problems, and the checksums of a demo set."""
import json
import shutil

import numpy as np
import pytest
import torch

from agents.data import DemoDataset, resolve_paths
from raft_gym.data import write_shard
from raft_gym.data.compact import CompactShard
from raft_gym.data.compact_write import DemoRow, write_compact_shard
from raft_gym.files import sha256_file
from raft_gym.geometry.spline import subsample_arc_length
from raft_gym.scene.scenes import SCENE_TYPES

from demo_data import demo_problem, demo_records, smooth_path  # tests/ is on the path (its conftest.py lives there)


def _shard(path, scenes, rng) -> list[DemoRow]:
    rows = []
    for j, (scene, seed) in enumerate(scenes):
        p = demo_problem(scene, seed, rng)
        rows.append(DemoRow(j, 0, p, smooth_path(p.q_start, p.q_goal, rng),
                            smooth_path(p.q_start, p.q_goal, rng) if j % 2 else None, 0.1))
    write_compact_shard(path, rows, {})
    return rows


@pytest.fixture(scope="module")
def demo_set(tmp_path_factory):
    """A demo set: two compact shards (dresser + tabletop, cubby) and a manifest with their sha256."""
    d = tmp_path_factory.mktemp("set")
    rng = np.random.default_rng(0)
    rows = [_shard(d / "shard_00000.npz", [("dresser", 1), ("tabletop", 2), ("tabletop", 3)], rng),
            _shard(d / "shard_00001.npz", [("cubby", 4), ("merged_cubby", 5)], rng)]
    shards = [{"index": k, "file": f"shard_0000{k}.npz", "slots": len(r), "status": "done",
               "sha256": sha256_file(d / f"shard_0000{k}.npz")} for k, r in enumerate(rows)]
    (d / "manifest.json").write_text(json.dumps({"settings": {"generator": 2}, "shards": shards}))
    return d, [r for shard in rows for r in shard]


def test_anchors_scenes_and_problems(demo_set):
    d, rows = demo_set
    ds = DemoDataset([d], num_anchors=6, num_robot_points=32, num_obstacle_points=64)
    assert len(ds) == 5 and ds.file_rows == [3, 2]
    td = ds.batch(torch.arange(5), torch.Generator().manual_seed(0))
    paths = torch.from_numpy(np.stack([r.global_path.astype(np.float32) for r in rows])).double()
    assert torch.equal(td["anchors"], subsample_arc_length(paths, 6).float())
    assert [SCENE_TYPES[i] for i in td["scene_type"].tolist()] == [r.problem.scene_type for r in rows]
    for i, r in enumerate(rows):
        assert ds.problem(i) == r.problem
        obstacles = [o for o in r.problem.obstacles if not o.is_zero_volume]
        cloud = td["points"][i, 32:, :3].double().numpy()
        assert max(min(abs(o.sdf(p)) for o in obstacles) for p in cloud[::8]) < 1e-5  # on this row's obstacles
    hybrid = DemoDataset([d], num_anchors=6, expert="hybrid")
    assert len(hybrid) == 2 and hybrid.file_rows == [1, 1]
    assert hybrid.problem(1) == rows[4].problem
    expected = torch.from_numpy(np.stack([rows[1].hybrid_path, rows[4].hybrid_path]).astype(np.float32)).double()
    assert torch.equal(hybrid.batch([0, 1])["anchors"], subsample_arc_length(expected, 6).float())


def test_a_limit_takes_the_first_compact_rows(demo_set):
    d, rows = demo_set
    head = DemoDataset([d], num_anchors=6, num_robot_points=32, num_obstacle_points=64, limit=4)
    assert head.file_rows == [3, 1] and [head.problem(i) for i in range(4)] == [r.problem for r in rows[:4]]
    assert DemoDataset([d], num_anchors=6, expert="hybrid", limit=1).file_rows == [1]


def test_compact_and_hdf5_files_load_together(demo_set, tmp_path):
    d, rows = demo_set
    write_shard(tmp_path / "mpinets.h5", demo_records("dresser", [9], np.random.default_rng(1)))
    ds = DemoDataset([tmp_path / "mpinets.h5", d / "shard_00001.npz"], num_anchors=4, num_robot_points=8,
                     num_obstacle_points=16)
    assert len(ds) == 3 and ds.problem(0) is None and ds.problem(2) == rows[4].problem
    widths = {CompactShard(d / "shard_00001.npz").scene_columns()["cuboid_mask"].shape[1], ds.primitives(
        torch.arange(3)).cuboid_mask.shape[1]}
    assert len(widths) == 2  # padded to the widest file (the dresser)
    ds.batch([0, 1, 2], torch.Generator().manual_seed(1))


def test_the_loader_checks_the_checksums(demo_set, tmp_path):
    d, _ = demo_set
    copy = tmp_path / "copy"
    shutil.copytree(d, copy)
    data = bytearray((copy / "shard_00001.npz").read_bytes())
    data[100] ^= 0xFF
    (copy / "shard_00001.npz").write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"shard_00001.npz: sha256 \w+… does not match \w+… in .*manifest.json") as e:
        DemoDataset([copy], num_anchors=4)
    assert "\n" not in str(e.value)
    (copy / "manifest.json").unlink()  # shards without a manifest are loaded as they are (nothing to check)
    assert resolve_paths(copy) == [copy / "shard_00000.npz", copy / "shard_00001.npz"]
    (copy / "manifest.json").write_text(json.dumps({"settings": {}, "shards": [
        {"index": 0, "file": "shard_00000.npz", "status": "done", "sha256": sha256_file(d / "shard_00000.npz")},
        {"index": 1, "file": "shard_00001.npz", "status": "pending"}]}))
    assert resolve_paths(copy) == [copy / "shard_00000.npz"]  # a run in progress: its finished shards


def test_finetuning_problems_of_compact_rows(demo_set):
    """Fine-tuning's contexts (agents.train.rewards.DatasetProblems) are the stored problems, not rebuilt ones."""
    from agents.train.rewards import DatasetProblems

    d, rows = demo_set
    problems = DatasetProblems(DemoDataset([d], num_anchors=6, num_robot_points=32, num_obstacle_points=64))
    assert problems.get([4, 0]) == [rows[4].problem, rows[0].problem]
    assert "rebuilt_from_dataset_row" not in problems[2].info
    with pytest.raises(IndexError, match="out of range"):
        problems[5]
