"""agents.data: DemoDataset against the files it reads (anchors = subsample_arc_length of the stored trajectory,
scenes padded across shards, clouds on the stored obstacles' surfaces and on the robot at q_start), determinism
of batches and of the epoch order, and its input errors."""
import numpy as np
import pytest
import torch

from agents.data import BatchSchedule, DemoDataset, derive_seed, epoch_permutation, resolve_paths
from raft_gym.data import write_shard
from raft_gym.geometry.spline import subsample_arc_length
from raft_gym.problems import PROBLEM_TYPES
from raft_gym.robot import fk
from raft_gym.robot.points import RobotPointSampler
from raft_gym.scene.scenes import SCENE_TYPES, generate_scene

from demo_data import demo_records  # tests/ is on the path (its conftest.py lives there)



@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory):
    """Two shards of different primitive widths (tabletop, cubby) plus a file the glob must skip."""
    d = tmp_path_factory.mktemp("demos")
    rng = np.random.default_rng(0)
    write_shard(d / "shard_00000.h5", demo_records("tabletop", [1, 2, 3], rng))
    write_shard(d / "shard_00001.h5", demo_records("cubby", [4, 5], rng))
    write_shard(d / "other.h5", demo_records("dresser", [6], rng))
    return d


@pytest.fixture(scope="module")
def dataset(demo_dir):
    return DemoDataset([demo_dir], num_anchors=8, num_robot_points=64, num_obstacle_points=128)


def test_paths_and_sizes(demo_dir, dataset):
    assert resolve_paths(demo_dir) == [demo_dir / "shard_00000.h5", demo_dir / "shard_00001.h5"]
    assert len(dataset) == 5 and dataset.file_rows == [3, 2]
    both = DemoDataset([demo_dir / "other.h5", demo_dir / "shard_00001.h5"], num_anchors=4)
    assert len(both) == 3 and both.batch([0]).get("scene_type").item() == SCENE_TYPES.index("dresser")


@pytest.mark.parametrize("limit, rows", [(1, [1]), (3, [3]), (4, [3, 1]), (5, [3, 2]), (50, [3, 2])])
def test_a_limit_keeps_the_first_rows_in_file_order(demo_dir, dataset, limit, rows):
    """DemoDataset(limit=N): the first N rows of the files in order (nested subsets), later files not read."""
    head = DemoDataset([demo_dir], num_anchors=8, num_robot_points=64, num_obstacle_points=128, limit=limit)
    assert head.file_rows == rows and len(head.paths) == len(rows) and len(head) == sum(rows)
    for key in ("anchors", "q_start", "scene_type"):
        assert torch.equal(head._data[key], dataset._data[key][:len(head)]), key
    with pytest.raises(ValueError, match="limit"):
        DemoDataset([demo_dir], limit=0)


def test_anchors_are_arc_length_subsamples(demo_dir, dataset):
    from raft_gym.data import DatasetReader

    trajs = []
    for name in ("shard_00000.h5", "shard_00001.h5"):
        with DatasetReader(demo_dir / name) as r:
            trajs.append(r.get_batch(np.arange(len(r)), dtype=torch.float64)["trajectory"])
    traj = torch.cat(trajs)
    td = dataset.batch(torch.arange(len(dataset)))
    expected = subsample_arc_length(traj, 8).float()
    assert torch.equal(td["anchors"], expected)
    assert torch.equal(td["anchors"][:, 0], traj[:, 0].float()) and torch.equal(td["anchors"][:, -1], traj[:, -1].float())
    assert torch.equal(td["q_start"], traj[:, 0].float())
    torch.testing.assert_close(td["goal_pose"], fk(traj[:, -1]).float())
    # uniform arc length: equal joint-space distances between consecutive anchors (the path is a straight line)
    gaps = (expected[:, 1:] - expected[:, :-1]).norm(dim=-1)
    torch.testing.assert_close(gaps, gaps[:, :1].expand_as(gaps), atol=1e-5, rtol=1e-5)
    assert not torch.allclose(expected[:, 1], traj[:, 7].float(), atol=1e-3)  # not the index-uniform samples
    names = ["tabletop"] * 3 + ["cubby"] * 2
    assert [SCENE_TYPES[i] for i in td["scene_type"].tolist()] == names
    assert all(0 <= i < len(PROBLEM_TYPES) for i in td["problem_type"].tolist())


def test_points_labels_and_geometry(demo_dir, dataset):
    gen = torch.Generator().manual_seed(3)
    td = dataset.batch([4, 0], gen)
    pts = td["points"]
    assert pts.shape == (2, 64 + 128, 4) and pts.dtype == torch.float32
    assert (pts[:, :64, 3] == 0).all() and (pts[:, 64:, 3] == 1).all()
    # obstacle rows lie on the surface of one of that row's stored obstacles (scene order and padding right)
    scenes = {0: generate_scene("tabletop", 1), 4: generate_scene("cubby", 5)}
    for row, i in enumerate([4, 0]):
        obstacles = [o for o in scenes[i].obstacles if not o.is_zero_volume]
        dist = np.array([[abs(o.sdf(p)) for o in obstacles] for p in pts[row, 64:, :3].double().numpy()]).min(1)
        assert dist.max() < 1e-5
    # robot rows are points of the full robot cloud posed at that row's q_start
    full = RobotPointSampler().robot_points(td["q_start"].double(), None)
    d = torch.cdist(pts[:, :64, :3].double(), full).min(-1).values
    assert d.max() < 1e-5
    with_target = DemoDataset([demo_dir], num_anchors=8, num_robot_points=32, num_obstacle_points=48,
                              target_points=True, num_target_points=16)
    labels = with_target.batch([1], gen)["points"][0, :, 3]
    assert with_target.num_points == 96 and [(labels == k).sum().item() for k in (0, 1, 2)] == [32, 48, 16]


def test_batches_are_deterministic(dataset):
    a = dataset.batch([1, 3, 2], torch.Generator().manual_seed(7))
    b = dataset.batch([1, 3, 2], torch.Generator().manual_seed(7))
    c = dataset.batch([1, 3, 2], torch.Generator().manual_seed(8))
    assert (a == b).all()
    assert not torch.equal(a["points"], c["points"]) and torch.equal(a["anchors"], c["anchors"])
    assert a["index"].tolist() == [1, 3, 2]


def test_epoch_order():
    sched = BatchSchedule(num_items=23, batch_size=5, seed=11)
    assert sched.steps_per_epoch == 4
    epoch0 = torch.cat([sched.indices(s) for s in range(4)])
    assert len(set(epoch0.tolist())) == 20 and torch.equal(epoch0, epoch_permutation(23, 11, 0)[:20])
    epoch1 = torch.cat([sched.indices(s) for s in range(4, 8)])
    assert not torch.equal(epoch0, epoch1)
    again = BatchSchedule(23, 5, 11)
    assert torch.equal(again.indices(6), sched.indices(6)) and torch.equal(again.indices(1), sched.indices(1))
    assert not torch.equal(BatchSchedule(23, 5, 12).indices(0), sched.indices(0))
    assert derive_seed(1, 2, 3) == derive_seed(1, 2, 3) != derive_seed(1, 2, 4)
    assert 0 <= derive_seed(2**40, 7) < 2**63
    with pytest.raises(ValueError, match="batch_size"):
        BatchSchedule(3, 5, 0)


def test_input_errors(tmp_path, demo_dir, dataset):
    with pytest.raises(ValueError, match="no such file"):
        DemoDataset([tmp_path / "missing"], num_anchors=8)
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no shard_"):
        DemoDataset([tmp_path / "empty"], num_anchors=8)
    with pytest.raises(ValueError, match="expert"):
        DemoDataset([demo_dir], num_anchors=8, expert="oracle")
    with pytest.raises(ValueError, match="no 'hybrid' demonstrations"):  # these shards hold no hybrid trajectories
        DemoDataset([demo_dir], num_anchors=8, expert="hybrid")
    with pytest.raises(ValueError, match="num_anchors"):
        DemoDataset([demo_dir], num_anchors=1)
    with pytest.raises(IndexError):
        dataset.batch([5])
    with pytest.raises(ValueError, match="at least one"):
        dataset.batch([])
