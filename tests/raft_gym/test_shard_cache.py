"""The shard cache: a cached shard loads exactly what a rebuilt one does, without rebuilding; a wrong or
unreadable cache file is rebuilt and replaced; ``off`` writes nothing; an unwritable cache warns and loads."""
import numpy as np
import pytest

import raft_gym.data.compact as compact
from raft_gym.data.compact import CompactShard, rebuild_global_path
from raft_gym.data.compact_write import DemoRow, write_compact_shard
from raft_gym.data.shard_cache import CACHE_ENV, CACHE_LAYOUT, cache_dir, open_shard
from raft_gym.data.shards import TRAINING_SEED_OFFSET
from raft_gym.problems import PROBLEM_TYPES, sample_problem


@pytest.fixture(scope="module")
def shard_file(tmp_path_factory):
    """Three rows whose scenes rebuild from their seeds (one neutral draw among them) and whose global paths
    rebuild from their vertices, plus one row with a stored scene."""
    rows = []
    for j, (family, kind) in enumerate([("cubby", PROBLEM_TYPES[0]), ("tabletop", PROBLEM_TYPES[1]),
                                        ("dresser", PROBLEM_TYPES[2])]):
        p = sample_problem(family, kind, TRAINING_SEED_OFFSET + 40 + j)
        vertices = np.stack([p.q_start, (p.q_start + p.q_goal) / 2 + 0.05, p.q_goal])
        rows.append(DemoRow(j, 0, p, rebuild_global_path(vertices, 0.025), None, 0.0, vertices, 0.025))
    stored = sample_problem("cubby", PROBLEM_TYPES[0], TRAINING_SEED_OFFSET + 50)
    stored.info.pop("rejected_scenes")  # no seed to rebuild from: its primitives are stored
    rows.append(DemoRow(3, 0, stored, rebuild_global_path(np.stack([stored.q_start, stored.q_goal]), 0.0), None, 0.0))
    path = tmp_path_factory.mktemp("shard") / "shard_00000.npz"
    write_compact_shard(path, rows, {})
    c = CompactShard(path).columns
    assert (c["rejected_scenes"][:3] >= 0).all() and c["rejected_scenes"][3] == -1 and c["global_sparse"][:3].all()
    return path


def _loaded(shard: CompactShard) -> dict:
    rows, paths = shard.paths("global")
    return {"rows": rows, "paths": paths, **shard.scene_columns(),
            "problems": [shard.problem(i).to_dict() for i in range(len(shard))]}


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(a[k] == b[k] if k == "problems" else np.array_equal(a[k], b[k]) for k in a)


def test_a_cached_shard_loads_what_a_rebuilt_one_does_without_rebuilding(shard_file, tmp_path, monkeypatch):
    monkeypatch.setenv(CACHE_ENV, str(tmp_path / "cache"))
    rebuilt = _loaded(CompactShard(shard_file))
    assert _same(_loaded(open_shard(shard_file)), rebuilt)  # a miss: rebuilt and written
    assert len(list((tmp_path / "cache" / CACHE_LAYOUT).glob("*.npz"))) == 1

    def no_rebuild(*args, **kwargs):
        raise AssertionError("rebuilt although cached")

    monkeypatch.setattr(compact, "generate_scene", no_rebuild)
    monkeypatch.setattr(compact, "rebuild_global_path", no_rebuild)
    assert _same(_loaded(open_shard(shard_file)), rebuilt)  # a hit


def test_a_wrong_or_unreadable_cache_file_is_rebuilt_and_replaced(shard_file, tmp_path, monkeypatch):
    monkeypatch.setenv(CACHE_ENV, str(tmp_path))
    rebuilt = _loaded(open_shard(shard_file))
    (file,) = (tmp_path / CACHE_LAYOUT).glob("*.npz")
    with np.load(file) as z:
        arrays = {k: z[k] for k in z.files}
    for key, change in (("values", lambda v: v + 1e-6), ("sparse_paths", lambda v: v[::-1]),
                        ("q_goal", lambda v: v[:1])):
        wrong = {**arrays, key: change(arrays[key])}
        with pytest.raises(ValueError, match=r"shard_00000.npz: the rebuilt arrays (do not match the shard's "
                                             r"checks|are not this shard's)"):
            CompactShard(shard_file).restore(wrong)
        np.savez(file, **wrong)
        assert _same(_loaded(open_shard(shard_file)), rebuilt)
        with np.load(file) as z:
            assert np.array_equal(z[key], arrays[key])  # replaced by the right arrays
    file.write_bytes(b"not a zip")
    assert _same(_loaded(open_shard(shard_file)), rebuilt)


def test_off_writes_nothing_and_an_unwritable_cache_warns(shard_file, tmp_path, monkeypatch):
    monkeypatch.setenv(CACHE_ENV, "off")
    assert cache_dir() is None and _same(_loaded(open_shard(shard_file)), _loaded(CompactShard(shard_file)))
    monkeypatch.delenv(CACHE_ENV)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_dir() == tmp_path / "xdg" / "raft_gym"
    (tmp_path / "a_file").write_text("x")
    monkeypatch.setenv(CACHE_ENV, str(tmp_path / "a_file"))  # a directory cannot be made under a file
    with pytest.warns(UserWarning, match="shard cache not written"):
        shard = open_shard(shard_file)
    assert _same(_loaded(shard), _loaded(CompactShard(shard_file)))
