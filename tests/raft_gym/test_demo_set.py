"""Compact shards (exact round trip, fixed bytes, the scene columns, corrupt members, bytes per demo, formats 1
and 2 still read, format 2 upgraded), a demo set's manifest (regenerating a shard from its entry), scenes and
global paths rebuilt from what regenerates them (checked by tolerant fingerprints), the rule on loaded paths, and
no leakage of the splits."""
import io
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from raft_gym.data.compact import (FORMAT_VERSION, META, REBUILD_MEMBERS, CompactShard, digest, fingerprint, matches_fingerprint,
                                   rebuild_global_path, rebuilt_tables)
from raft_gym.data.compact_write import DemoRow, rows_to_columns, shard_bytes, upgrade_shard, write_compact_shard
from raft_gym.data.demo_set import read_manifest, regenerate_shard, upgrade_demo_set, verified_shards
from raft_gym.data.generate import GenerateConfig, generate
from raft_gym.data.leakage import check_disjoint, problem_keys, row_keys
from raft_gym.data.shards import SCENE_MIX, TRAINING_SEED_OFFSET, shard_path
from raft_gym.data.splits import available_splits, load_split
from raft_gym.formats import write_problem_file
from raft_gym.problems import PROBLEM_TYPES, sample_problem
from raft_gym.scene.primitives import Primitives
from raft_gym.sim.verifier import BulletVerifier

from demo_data import demo_problem, smooth_path  # tests/ is on the path (its conftest.py lives there)


def _rows(scenes, rng, hybrid_every=2) -> list[DemoRow]:
    rows = []
    for j, (scene, seed) in enumerate(scenes):
        p = demo_problem(scene, seed, rng)
        rows.append(DemoRow(j, j % 3, p, smooth_path(p.q_start, p.q_goal, rng),
                            smooth_path(p.q_start, p.q_goal, rng) if j % hybrid_every == 0 else None, 0.25 * j))
    return rows


def test_round_trip_is_exact(tmp_path):
    rng = np.random.default_rng(0)
    rows = _rows([("tabletop", 1), ("dresser", 2), ("cubby", 3)], rng)
    rows[1] = DemoRow(1, 0, rows[1].problem, None, rows[1].hybrid_path, 0.0)  # a hybrid-only row
    write_compact_shard(tmp_path / "s.npz", rows, {"note": "x"})
    shard = CompactShard(tmp_path / "s.npz")
    assert len(shard) == 3 and shard.summary == {"note": "x"}
    for expert, attr in (("global", "global_path"), ("hybrid", "hybrid_path")):
        written = [(i, getattr(r, attr)) for i, r in enumerate(rows) if getattr(r, attr) is not None]
        got_rows, got = shard.paths(expert)
        assert got_rows.tolist() == [i for i, _ in written]
        assert got.dtype == np.float32 and np.array_equal(got, np.stack([p.astype(np.float32) for _, p in written]))
    for i, r in enumerate(rows):
        assert shard.problem(i) == r.problem  # obstacles, start, goal, volumes, q_goal, seed: bit for bit
    assert shard.columns["attempt"].tolist() == [0, 0, 2] and shard.columns["planning_time"][2] == np.float32(0.5)
    with np.load(tmp_path / "s.npz", allow_pickle=False) as plain:  # a plain npz too
        assert np.array_equal(plain["problem_seed"], shard.columns["problem_seed"])


def test_the_same_rows_give_the_same_bytes(tmp_path):
    rows = _rows([("cubby", 5), ("merged_cubby", 6)], np.random.default_rng(1))
    assert shard_bytes(rows_to_columns(rows), {"a": 1}) == shard_bytes(rows_to_columns(rows), {"a": 1})
    assert write_compact_shard(tmp_path / "a.npz", rows, {}) == (tmp_path / "a.npz").read_bytes()


def test_scene_columns_are_the_primitives_of_each_row(tmp_path):
    rows = _rows([("tabletop", 7), ("dresser", 8), ("merged_cubby", 9)], np.random.default_rng(2))
    write_compact_shard(tmp_path / "s.npz", rows, {})
    shard = CompactShard(tmp_path / "s.npz")
    cols = shard.scene_columns()
    for i, r in enumerate(rows):
        expected = Primitives.from_scene(r.problem.obstacles, dtype=torch.float64)
        for key in ("cuboid", "cylinder"):
            mask = cols[f"{key}_mask"][i]
            assert mask.sum() == expected.__getattribute__(f"{key}_mask").sum()
            for field in ("centers", "quats"):
                got = cols[f"{key}_{field}"][i][mask]
                want = getattr(expected, f"{key}_{field}")[getattr(expected, f"{key}_mask")].numpy()
                assert np.array_equal(got, want), (key, field)
    assert not cols["cuboid_mask"][:, -1].all()  # the zero-volume board is masked out
    picked = shard.scene_columns([2, 0])
    assert np.array_equal(picked["cylinder_radii"][1], cols["cylinder_radii"][0][:picked["cylinder_radii"].shape[1]])


def test_a_corrupt_member_is_one_line(tmp_path):
    rows = _rows([("cubby", 1)], np.random.default_rng(3))
    data = shard_bytes(rows_to_columns(rows), {})
    out = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(data)) as src, zipfile.ZipFile(out, "w") as dst:
        for name in src.namelist():
            content = src.read(name)
            if name == "q_start.npy":
                buf = io.BytesIO()
                np.save(buf, np.zeros((1, 7), np.float32))
                content = buf.getvalue()
            dst.writestr(name, content)
    (tmp_path / "bad.npz").write_bytes(out.getvalue())
    with pytest.raises(ValueError, match=r"bad.npz: member 'q_start' has shape \(1, 7\) dtype float32") as e:
        CompactShard(tmp_path / "bad.npz")
    assert "\n" not in str(e.value)
    (tmp_path / "junk.npz").write_bytes(b"PK\x03\x04junk")
    with pytest.raises(ValueError, match="junk.npz: not a readable raft_gym.compact_demos shard"):
        CompactShard(tmp_path / "junk.npz")


def _write_members(path: Path, members: dict, meta: dict) -> None:
    with zipfile.ZipFile(path, "w") as zf:
        for key, value in members.items():
            buf = io.BytesIO()
            np.save(buf, value)
            zf.writestr(f"{key}.npy", buf.getvalue())
        zf.writestr(META, json.dumps({"format": "raft_gym.compact_demos", **meta}))


def test_format_1_shards_are_read_and_other_versions_refused(tmp_path):
    rows = _rows([("tabletop", 1), ("cubby", 2)], np.random.default_rng(6))
    cols = rows_to_columns(rows)
    for version, drop in ((1, REBUILD_MEMBERS), (4, ())):
        _write_members(tmp_path / f"v{version}.npz", {k: v for k, v in cols.items() if k not in drop},
                       {"version": version, "num_rows": 2})
    old = CompactShard(tmp_path / "v1.npz")
    assert [old.problem(i) for i in range(2)] == [r.problem for r in rows]
    assert np.array_equal(old.paths("global")[1], np.stack([r.global_path for r in rows]).astype(np.float32))
    with pytest.raises(ValueError, match=r"v4.npz: format version 4, this reader supports 1, 2, 3$"):
        CompactShard(tmp_path / "v4.npz")


def test_fingerprints_pass_last_bit_noise_and_catch_real_changes():
    """Format 3's check: another CPU's BLAS rounding (a few ulp on every value) passes; moving one obstacle by
    1e-6 m, swapping two values or a NaN turned into a number does not."""
    rng = np.random.default_rng(3)
    table, q = rng.uniform(-1.5, 1.5, (20, 10)), np.r_[rng.uniform(-2, 2, 7), np.full(7, np.nan)]
    check = fingerprint(table, q)
    noisy = table * (1 + rng.choice([-1, 1], table.shape) * 4 * np.finfo(float).eps)
    assert matches_fingerprint(check, noisy, q) and not np.array_equal(noisy, table)
    moved, swapped = table.copy(), table.copy()
    moved[3, 0] += 1e-6
    swapped[[2, 5], 1] = swapped[[5, 2], 1]
    assert not matches_fingerprint(check, moved, q) and not matches_fingerprint(check, swapped, q)
    assert not matches_fingerprint(check, table, np.nan_to_num(q, nan=1.0))


def test_bytes_per_demo_stay_within_budget(tmp_path):
    """100 rows in the families' proportions, every row with both experts' paths (the largest rows "both" writes),
    plus the cylinder, board and volumes demo_problem adds: ≤ 5,000 bytes a demo, file size ÷ rows."""
    rng = np.random.default_rng(4)
    families = [f for f, share in SCENE_MIX.items() for _ in range(round(share * 96))] + ["dresser"] * 4
    path = tmp_path / "s.npz"
    write_compact_shard(path, _rows([(f, 100 + i) for i, f in enumerate(families)], rng, hybrid_every=1),
                        {"stats": {"x": 1}})
    assert path.stat().st_size / len(families) <= 5000, path.stat().st_size / len(families)


# ---------------------------------------------------------------------------------------------- a real run
@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A tiny generate run: one shard of two tabletop demos, one worker."""
    out = tmp_path_factory.mktemp("run")
    generate(GenerateConfig(out=str(out), num_demos=2, shard_size=2, scene="tabletop", time_limit=20.0, seed=11,
                            progress=False))
    return out


def test_a_shard_regenerates_from_its_manifest_entry(run, tmp_path):
    again = regenerate_shard(run, 0, tmp_path)
    assert again == tmp_path / "shard_00000.npz"
    original, regenerated = CompactShard(shard_path(run, 0)), CompactShard(again)
    a, b = original.identity(), regenerated.identity()
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k], equal_nan=True) for k in a)
    assert regenerated.summary["settings"] == original.summary["settings"]
    with pytest.raises(ValueError, match="no shard 5"):
        regenerate_shard(run, 5, tmp_path)


def test_generated_rows_store_what_regenerates_them(run, tmp_path):
    """A generated row stores no primitives and no dense global path: its scene and volumes rebuild from the seed
    (= sample_problem's), its path from the expert's vertices (hash-checked; a wrong hash is one line)."""
    shard = CompactShard(shard_path(run, 0))
    c = shard.columns
    assert (c["rejected_scenes"] >= 0).all() and c["global_sparse"].all() and len(c["primitives"]) == 0
    assert len(c["global_paths"]) == 0 and len(c["global_vertices"]) == c["global_vertex_counts"].sum()
    for i in range(len(shard)):
        sampled = sample_problem("tabletop", PROBLEM_TYPES[c["problem_type"][i]], int(c["problem_seed"][i]))
        assert shard.problem(i).to_dict() == {**sampled.to_dict(), "scene": None,
                                              "info": {"scene_seed": sampled.info["scene_seed"]}}
        assert shard.rebuilt_scene_seed(i) == sampled.scene.seed
    for key, call in (("scene_check", lambda s: s.problem(1)), ("global_check", lambda s: s.paths("global"))):
        cols = {k: v.copy() for k, v in c.items()}
        cols[key][-1] += 1e-3
        (tmp_path / "bad.npz").write_bytes(shard_bytes(cols, {}))
        with pytest.raises(ValueError, match=r"bad.npz: row 1: the .* rebuilt from .* does not match its stored "
                                             r"check: this raft_gym / numpy build") as e:
            call(CompactShard(tmp_path / "bad.npz"))
        assert "\n" not in str(e.value)


def _as_format_2(shard: CompactShard, path: Path, flip_row: int | None = None) -> None:
    """``shard`` written as format 2 (exact 32-bit hashes of the rebuilt rows; ``flip_row``'s scene hash wrong,
    as another machine's BLAS makes it)."""
    rebuilt, cols = shard.rebuilt(), dict(shard.columns)
    scene_hash = np.zeros(len(shard), np.uint32)
    for i, table in rebuilt_tables(rebuilt).items():
        scene_hash[i] = digest(*table) ^ (i == flip_row)
    cols["scene_hash"], cols["global_hash"] = scene_hash, np.array([digest(p) for p in rebuilt["sparse_paths"]],
                                                                   np.uint32)
    _write_members(path, {k: v for k, v in cols.items() if k not in ("scene_check", "global_check")},
                   {"version": 2, "num_rows": len(shard), "summary": shard.summary})


def test_format_2_shards_are_read_where_exact_and_upgraded_to_format_3(run, tmp_path):
    """A format 2 shard (exact hashes) reads where it rebuilds bit for bit; upgrade_demo_set rewrites it as
    format 3 with the same rows and updates the manifest's sha256 / bytes (a resumed generate keeps the record);
    where a hash fails (another CPU's BLAS) the error says to upgrade it where it rebuilds, nothing written."""
    import shutil

    original = CompactShard(shard_path(run, 0))
    shutil.copytree(run, tmp_path / "set")
    _as_format_2(original, Path(shard_path(tmp_path / "set", 0)))
    manifest = read_manifest(tmp_path / "set")
    manifest["shards"][0]["sha256"] = "stale"
    (tmp_path / "set" / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="sha256 .* does not match"):
        upgrade_demo_set(tmp_path / "set")
    from raft_gym.files import sha256_file
    manifest["shards"][0]["sha256"] = sha256_file(shard_path(tmp_path / "set", 0))
    (tmp_path / "set" / "manifest.json").write_text(json.dumps(manifest))
    v2 = CompactShard(shard_path(tmp_path / "set", 0))
    assert v2.meta["version"] == 2 and [v2.problem(i) for i in range(2)] == [original.problem(i) for i in range(2)]
    assert upgrade_demo_set(tmp_path / "set") == 1 and upgrade_demo_set(tmp_path / "set") == 0
    upgraded, after = CompactShard(shard_path(tmp_path / "set", 0)), read_manifest(tmp_path / "set")
    assert upgraded.meta["version"] == 3 and verified_shards(tmp_path / "set")
    a, b = original.identity(), upgraded.identity()
    assert a.keys() == b.keys() and all(np.allclose(a[k], b[k], equal_nan=True, rtol=0, atol=1e-12) for k in a)
    assert after["upgrades"][0]["shards"] == 1 and after["bytes"] == after["shards"][0]["bytes"]
    generate(GenerateConfig(out=str(tmp_path / "set"), num_demos=2, shard_size=2, scene="tabletop", time_limit=20.0,
                            seed=11, progress=False))  # resumed: nothing to do, the upgrade stays on record
    assert read_manifest(tmp_path / "set")["upgrades"] == after["upgrades"]
    _as_format_2(original, tmp_path / "foreign.npz", flip_row=1)
    before = (tmp_path / "foreign.npz").read_bytes()
    with pytest.raises(ValueError, match=r"foreign.npz: row 1: .* does not match its stored check: format 2 checks "
                                         r"exact bytes, .* upgrade the shard \(raft-gym upgrade-shards\)"):
        upgrade_shard(tmp_path / "foreign.npz")
    assert (tmp_path / "foreign.npz").read_bytes() == before


def test_neutral_configurations_rebuild_from_the_scene_seed(tmp_path):
    rng = np.random.default_rng(8)
    rows = [DemoRow(j, 0, p, smooth_path(p.q_start, p.q_goal, rng), None, 0.0) for j, p in
            enumerate(sample_problem("cubby", kind, TRAINING_SEED_OFFSET + 5) for kind in PROBLEM_TYPES)]
    write_compact_shard(tmp_path / "s.npz", rows, {})
    shard = CompactShard(tmp_path / "s.npz")
    c = shard.columns
    assert c["neutral_draw"][0] == -1 and (c["neutral_draw"][1:] >= 0).all() and (c["rejected_scenes"] >= 0).all()
    assert not c["q_start"][1].any() and not c["q_goal"][2].any()  # stored as zeros, rebuilt at load
    assert [shard.problem(i).to_dict() for i in range(3)] == [
        {**r.problem.to_dict(), "scene": None, "info": {"scene_seed": r.problem.info["scene_seed"]}} for r in rows]
    cols = {k: v.copy() for k, v in c.items()}
    cols["neutral_draw"][2] += 1
    (tmp_path / "bad.npz").write_bytes(shard_bytes(cols, {}))
    with pytest.raises(ValueError, match="bad.npz: row 2: the cubby scene rebuilt from problem seed .* does not match"):
        CompactShard(tmp_path / "bad.npz").problem(2)


def test_a_sparse_path_must_rebuild_the_given_one():
    rng = np.random.default_rng(7)
    p = demo_problem("cubby", 1, rng)
    vertices = np.stack([p.q_start, (p.q_start + p.q_goal) / 2 + 0.1, p.q_goal])
    path = rebuild_global_path(vertices, 0.025)
    cols = rows_to_columns([DemoRow(0, 0, p, path, None, 0.0, vertices, 0.025)])
    assert cols["global_sparse"].tolist() == [True] and cols["global_vertices"].shape == (1, 7)
    for bad, words in (((path, vertices, 0.1), "not the retiming of its global_vertices with max_deviation 0.1"),
                       ((path.astype(np.float32), vertices, 0.025), "not the retiming"),
                       ((path, vertices[1:], 0.025), "must be .* from the problem's q_start to its q_goal")):
        with pytest.raises(ValueError, match=f"row 0: .*{words}"):
            rows_to_columns([DemoRow(0, 0, p, bad[0], None, 0.0, bad[1], bad[2])])


def test_loaded_paths_pass_the_rule_on_the_loaded_problems(run):
    shard = CompactShard(shard_path(run, 0))
    rows, paths = shard.paths("global")
    for row, path in zip(rows, paths):
        problem = shard.problem(row)
        with BulletVerifier(problem.obstacles) as verifier:
            q = path.astype(np.float64)
            result = verifier.evaluate(q, problem.goal_pose, problem.target_volume, problem.negative_volumes)
            assert result["success"] and verifier.dense_valid(q, resolution=0.005), row


def test_no_split_problem_is_in_the_training_shards(run, tmp_path):
    report = check_disjoint(run)
    assert report["rows"] == 2 and report["splits"] == available_splits() and report["split_problems"] > 0
    # by construction: training problem seeds lie in [2**62, 2**63), every bundled split's below 2**62
    assert (CompactShard(shard_path(run, 0)).columns["problem_seed"] >= TRAINING_SEED_OFFSET).all()
    assert all(p.seed < TRAINING_SEED_OFFSET for name in available_splits() for p in load_split(name))


def test_a_leaked_scene_or_start_goal_is_named(tmp_path):
    rng = np.random.default_rng(5)
    test_problem = load_split("mini")[3]
    path = rng.uniform(-1, 1, (50, 7))
    write_compact_shard(tmp_path / "shard_00000.npz", [DemoRow(0, 0, test_problem, path, None, 0.0)], {})
    with pytest.raises(ValueError, match=r"shard_00000.npz: row 0 shares its seed with problem 3 of split 'mini'"):
        check_disjoint(tmp_path, ["mini"])
    other = demo_problem(test_problem.scene_type, 1, rng)
    for field, kind in (("obstacles", "scene"), ("q_start", "start/goal")):
        d = other.to_dict()
        d[field] = test_problem.to_dict()[field]
        if field == "q_start":
            d["goal_pose"] = test_problem.to_dict()["goal_pose"]
        leaked = type(test_problem).from_dict(d)
        write_compact_shard(tmp_path / "shard_00000.npz", [DemoRow(0, 0, leaked, path, None, 0.0)], {})
        with pytest.raises(ValueError, match=f"shares its {kind} with problem 3 of split 'mini'"):
            check_disjoint(tmp_path / "shard_00000.npz", ["mini"])
    assert json.loads(json.dumps(check_disjoint(tmp_path, [])))["rows"] == 1
    problems_file = write_problem_file(tmp_path / "validation.json", [load_split("mini")[0], test_problem])
    with pytest.raises(ValueError, match=r"shares its start/goal with problem 1 of split '.*validation.json'"):
        check_disjoint(tmp_path / "shard_00000.npz", [problems_file])


def test_a_rebuilt_scene_is_compared_by_its_seed_or_its_obstacles(run, tmp_path):
    """Rows whose scene the shard rebuilds: keyed by their scene seed where every split problem records one
    (no scene built), by the rebuilt obstacles otherwise; both keys agree with the row's problem."""
    shard = CompactShard(shard_path(run, 0))
    for i in range(len(shard)):
        problem, fast, exact = shard.problem(i), row_keys(shard, i), row_keys(shard, i, rebuild_scene=True)
        keys = problem_keys(problem)
        assert fast == {k: keys[k] for k in ("seed", "start_goal", "scene_seed")}
        assert exact == {k: keys[k] for k in ("seed", "start_goal", "scene")}
    assert check_disjoint(run, ["mini"])["rebuilt_scenes"] == 0  # split problems record their scene seeds
    assert check_disjoint(run, ["mini"], rebuild_scenes=True)["rebuilt_scenes"] == len(shard)
    # a split problem with the row's scene seed (and nothing else in common) is a leaked scene
    d = load_split("mini")[7].to_dict()
    d["info"] = {"scene_seed": shard.rebuilt_scene_seed(1)}
    d["scene_type"] = "tabletop"
    seeded = write_problem_file(tmp_path / "seeded.json", [type(shard.problem(1)).from_dict(d)])
    with pytest.raises(ValueError, match=r"row 1 shares its scene \(its seed\) with problem 0 of split .*seeded.json"):
        check_disjoint(shard_path(run, 0), [seeded])
    # problems without a recorded seed (another tool's file): the rows' scenes are rebuilt and compared
    d["info"], d["obstacles"] = {}, shard.problem(1).to_dict()["obstacles"]
    unseeded = write_problem_file(tmp_path / "unseeded.json", [type(shard.problem(1)).from_dict(d)])
    with pytest.raises(ValueError, match=r"row 1 shares its scene with problem 0 of split .*unseeded.json"):
        check_disjoint(shard_path(run, 0), [unseeded])


COMMITTED_SETS = sorted(p.parent for p in (Path(__file__).resolve().parents[2] / "demos").glob("*/manifest.json"))


@pytest.mark.parametrize("demo_dir", COMMITTED_SETS, ids=lambda p: p.name)
def test_a_committed_demo_set_passes_its_checksums(demo_dir):
    """Every committed set under demos/: its finished shards match their manifest sha256, hold the demos the
    manifest counts, and are format 3 (format 2's exact hashes fail on other CPUs' BLAS)."""
    manifest = json.loads((demo_dir / "manifest.json").read_text())
    shards = verified_shards(demo_dir)
    done = [s for s in manifest["shards"] if s.get("status") == "done"]
    if not done:
        pytest.skip(f"{demo_dir.name}: no finished shard yet")
    assert [demo_dir / s["file"] for s in done] == shards
    opened = [CompactShard(p) for p in shards]
    assert sum(map(len, opened)) == sum(s["demos"] for s in done)
    assert {s.meta["version"] for s in opened} == {FORMAT_VERSION}


def test_the_committed_demo_sets_leak_no_split_problem():
    """No row of any committed set shares a problem seed, scene or start / goal with a bundled split (one pass:
    the splits' keys are built once; rebuilt scenes compared by their seeds)."""
    shards = [p for d in COMMITTED_SETS for p in verified_shards(d)]
    if not shards:
        pytest.skip("no committed demo set has a finished shard")
    report = check_disjoint(shards)
    assert report["rows"] == sum(len(CompactShard(p)) for p in shards) and report["rebuilt_scenes"] == 0
