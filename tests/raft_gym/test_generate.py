"""raft-gym generate / merge: compact shards, seed derivation, 1 vs 2 workers, SIGKILL + resume, the HDF5
export, the ray backend, the CLI."""
import json
from collections import Counter
import os
import signal
import subprocess
import sys
import time
import types
from pathlib import Path

import numpy as np
import pytest
import torch

from raft_gym.cli import build_parser, main
from raft_gym.data.compact import CompactShard
from raft_gym.data.demo_set import merge_run, verified_shards
from raft_gym.data.generate import RAY_MISSING, GenerateConfig, generate, generate_command
from raft_gym.data.hdf5 import DatasetReader
from raft_gym.data import shards
from raft_gym.data.shards import (GENERATOR_VERSION, PROBLEM_MIX, TRAINING_SEED_OFFSET, ShardTask, draw_problem_seed,
                                  shard_path, slot_rng)
from raft_gym.problems import PROBLEM_TYPES
from raft_gym.robot import fk

REPO = Path(__file__).resolve().parents[2]
# 3 shards x 2 tabletop demos; with this seed every attempt plans in < 1 s, far below the time limit, so the rows
# do not depend on the machine's speed (a plan that hits the limit would)
SETTINGS = dict(num_demos=6, shard_size=2, scene="tabletop", time_limit=20.0, seed=7)
CLI_ARGS = ["--num-demos", "6", "--shard-size", "2", "--scene", "tabletop", "--time-limit", "20", "--seed", "7"]


def _rows(out) -> list[dict]:
    """The row-deciding columns of each shard, in shard order."""
    manifest = json.loads((Path(out) / "manifest.json").read_text())
    return [CompactShard(Path(out) / s["file"]).identity() for s in manifest["shards"]]


def _same_rows(a: list[dict], b: list[dict]) -> bool:
    return len(a) == len(b) and all(x.keys() == y.keys() and all(np.array_equal(x[k], y[k], equal_nan=True) for k in x)
                                    for x, y in zip(a, b))


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted run on two worker processes."""
    out = tmp_path_factory.mktemp("reference")
    manifest = generate(GenerateConfig(out=str(out), workers=2, progress=False, **SETTINGS))
    return out, manifest


def test_shards_open_with_the_right_counts(reference):
    out, manifest = reference
    assert manifest["status"] == "complete" and [s["file"] for s in manifest["shards"]] == \
        ["shard_00000.npz", "shard_00001.npz", "shard_00002.npz"]
    assert manifest["generator"] == manifest["settings"]["generator"] == GENERATOR_VERSION
    assert manifest["command"].startswith(f"raft-gym generate --out {out} --num-demos 6 --scene tabletop")
    total = 0
    for shard in manifest["shards"]:
        data = CompactShard(out / shard["file"])
        assert len(data) == shard["demos"] == shard["slots"] == 2 and data.summary["demos"] == 2
        assert shard["bytes"] == (out / shard["file"]).stat().st_size and len(shard["sha256"]) == 64
        rows, paths = data.paths("global")
        assert rows.tolist() == [0, 1] and paths.dtype == np.float32 and data.paths("hybrid")[0].size == 0
        total += len(data)
        for i in range(len(data)):
            problem = data.problem(i)
            assert problem.scene_type == "tabletop" and problem.seed == data.columns["problem_seed"][i]
            traj = paths[i].astype(np.float64)
            np.testing.assert_allclose(traj[0], problem.q_start, atol=1e-6)  # float32 storage
            end = fk(torch.as_tensor(traj[-1])).numpy()
            assert np.linalg.norm(end[:3, 3] - problem.goal_pose[:3, 3]) < 1e-3  # reaches the goal (1 mm)
    counts = manifest["counts"]
    assert counts["demos"] == total == 6 and counts["empty_slots"] == 0 and counts["paths"] == {"global": 6, "hybrid": 0}
    assert counts["attempts"] >= 6 and counts["solved_fraction"] == pytest.approx(6 / counts["attempts"])
    family = counts["by_family"]["tabletop"]
    assert sum(v["demos"] for v in family.values()) == sum(v["global_paths"] for v in family.values()) == 6
    assert counts["demos_per_s_per_core"]["tabletop"] > 0
    assert manifest["bytes_per_demo"] == pytest.approx(sum(s["bytes"] for s in manifest["shards"]) / 6)
    assert manifest["runs"][-1]["shards_done"] == 3 and manifest["runs"][-1]["workers"] == 2


def test_rows_follow_the_documented_seed_derivation(reference):
    """Slot j of shard k: slot_rng(seed, k, j) draws the problem type from PROBLEM_MIX, then one training-range
    problem seed per attempt; the row's seed is its attempt's."""
    out, _ = reference
    for k in range(3):
        data = CompactShard(shard_path(out, k))
        for i, j in enumerate(data.columns["slot"].tolist()):
            rng = slot_rng(SETTINGS["seed"], k, j)
            kind = PROBLEM_TYPES[int(rng.choice(3, p=[PROBLEM_MIX[t] for t in PROBLEM_TYPES]))]
            seeds = [draw_problem_seed(rng) for _ in range(10)]
            assert seeds[data.columns["attempt"][i]] == data.columns["problem_seed"][i]
            assert PROBLEM_TYPES[data.columns["problem_type"][i]] == kind
            assert all(TRAINING_SEED_OFFSET <= s < 2**63 for s in seeds)


def _run_until_first_shard(out: Path) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-m", "raft_gym.cli", "generate", "--out", str(out), *CLI_ARGS,
                             "--no-progress"], cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    deadline = time.monotonic() + 120
    while not os.path.exists(shard_path(out, 0)):
        assert proc.poll() is None, "generate exited before writing its first shard"
        assert time.monotonic() < deadline, "no shard after 120 s"
        time.sleep(0.01)
    return proc


def test_one_worker_killed_and_resumed_gives_the_rows_of_two_workers(reference, tmp_path, capsys):
    ref_out, _ = reference
    out = tmp_path / "killed"
    proc = _run_until_first_shard(out)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    present = sorted(p.name for p in out.glob("shard_*.npz"))
    assert "shard_00000.npz" in present and len(present) < 3  # killed mid-run
    for name in present:  # every file at a shard's name is complete
        assert len(CompactShard(out / name)) == 2
    first = (out / "shard_00000.npz").stat()
    assert main(["generate", "--out", str(out), *CLI_ARGS]) == 0  # one worker, with its progress bar
    err = capsys.readouterr().err
    assert "demo/s" in err and "accepted=" in err
    assert (out / "shard_00000.npz").stat().st_mtime_ns == first.st_mtime_ns  # finished shards are not redone
    assert not list(out.glob("*.tmp*"))  # the killed writers' temporaries are gone too
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "complete" and len(manifest["runs"]) == 2
    assert manifest["runs"][1]["shards_skipped"] == len(present)
    assert manifest["runs"][1]["shards_done"] == 3 - len(present)
    seeds = [s for rows in _rows(out) for s in rows["problem_seed"].tolist()]
    assert len(set(seeds)) == len(seeds) == 6  # no duplicated rows
    assert _same_rows(_rows(out), _rows(ref_out))  # no missing rows: the rows of the uninterrupted 2-worker run


def test_other_settings_and_older_generators_are_refused(reference, tmp_path):
    out, _ = reference
    with pytest.raises(ValueError, match="another --out"):
        generate(GenerateConfig(out=str(out), progress=False, **{**SETTINGS, "seed": 8}))
    old = tmp_path / "old"
    old.mkdir()
    settings = {k: v for k, v in GenerateConfig(out=str(old), **SETTINGS).fingerprint().items() if k != "generator"}
    for version in (1, 2):  # 2: format 1 compact shards (dense paths, stored primitives)
        stored = settings if version == 1 else {**settings, "generator": version}
        (old / "manifest.json").write_text(json.dumps({"settings": stored, "shards": []}))
        with pytest.raises(ValueError, match=f"generator version {version}, this raft-gym writes version "
                                             f"{GENERATOR_VERSION}"):
            generate(GenerateConfig(out=str(old), progress=False, **SETTINGS))


def test_merge_exports_mpinets_hdf5(reference, tmp_path):
    out, _ = reference
    merged = tmp_path / "all.h5"
    assert main(["merge", str(out), "--out", str(merged)]) == 0
    reader = DatasetReader(merged)
    assert len(reader) == 6 and reader.layout.solution_keys == ("global_solutions", "hybrid_solutions")
    shards = [CompactShard(shard_path(out, k)) for k in range(3)]
    batch = reader.get_batch(np.arange(6), dtype=torch.float64)
    assert np.array_equal(batch["trajectory"].float().numpy(), np.concatenate([s.paths("global")[1] for s in shards]))
    assert batch["seed"].tolist() == [int(x) for s in shards for x in s.columns["problem_seed"]]
    assert [reader.problem(i).to_dict() for i in range(6)] == [s.problem(j).to_dict() for s in shards for j in range(2)]
    assert len(DatasetReader(merged, expert="hybrid")) == 0  # zeros where an expert has no path


def test_merge_refuses_an_unfinished_or_corrupt_run(reference, tmp_path):
    out, _ = reference
    partial = tmp_path / "partial"
    partial.mkdir()
    manifest = json.loads((out / "manifest.json").read_text())
    for s in manifest["shards"][1:]:
        s["status"] = "pending"
    (partial / "manifest.json").write_text(json.dumps(manifest))
    (partial / "shard_00000.npz").write_bytes((out / "shard_00000.npz").read_bytes())
    with pytest.raises(ValueError, match=r"2 shard\(s\) not finished \(shard_00001.npz, shard_00002.npz"):
        merge_run(partial, tmp_path / "x.h5")
    data = bytearray((out / "shard_00000.npz").read_bytes())
    data[len(data) // 2] ^= 1
    (partial / "shard_00000.npz").write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"shard_00000.npz: sha256 \w+… does not match"):
        verified_shards(partial)  # the finished shards of a run in progress are checked too
    with pytest.raises(ValueError, match="no readable manifest.json"):
        merge_run(tmp_path / "nothing", tmp_path / "x.h5")


def test_ray_backend(reference, tmp_path, monkeypatch, capsys):
    try:
        import ray  # noqa: F401
    except ImportError:
        ray = None
    if ray is None:
        out = tmp_path / "ray"
        with pytest.raises(ImportError, match=r"pip install 'raft-gym\[ray\]'"):
            generate(GenerateConfig(out=str(out), num_demos=1, backend="ray", progress=False))
        assert not out.exists()  # refused before any work
        assert main(["generate", "--out", str(out), "--num-demos", "1", "--backend", "ray"]) == 2
        assert RAY_MISSING in capsys.readouterr().err
    else:
        out = tmp_path / "ray"
        monkeypatch.delenv("RAY_ADDRESS", raising=False)
        manifest = generate(GenerateConfig(out=str(out), workers=2, backend="ray", progress=False, **SETTINGS))
        ray.shutdown()
        assert manifest["status"] == "complete" and manifest["runs"][-1]["backend"] == "ray"
        assert _same_rows(_rows(out), _rows(reference[0]))  # a local 2-CPU ray cluster = the plain run
        assert len(verified_shards(out)) == 3  # the files the driver wrote match their manifest checksums
    # The orchestration against ray's API (init / remote / wait / get), with a stand-in that runs the task
    # in this process when its result is asked for.
    calls = {}

    class Ref:
        def __init__(self, fn, args):
            self.fn, self.args = fn, args

    def remote(num_cpus):
        calls["num_cpus"] = num_cpus
        return lambda fn: types.SimpleNamespace(remote=lambda *args: Ref(fn, args))

    fake = types.SimpleNamespace(is_initialized=lambda: False, init=lambda **kw: calls.update(init=kw),
                                 remote=remote, wait=lambda refs, num_returns: (refs[:1], refs[1:]),
                                 get=lambda ref: ref.fn(*ref.args))
    monkeypatch.setitem(sys.modules, "ray", fake)
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    out = tmp_path / "fake_ray"
    manifest = generate(GenerateConfig(out=str(out), workers=3, backend="ray", progress=False,
                                       **{**SETTINGS, "num_demos": 2}))
    assert calls == {"init": {"num_cpus": 3, "include_dashboard": False}, "num_cpus": 1}
    assert manifest["counts"]["demos"] == 2 and len(CompactShard(shard_path(out, 0))) == 2
    monkeypatch.setenv("RAY_ADDRESS", "ray://head.example:10001")  # an existing cluster: its CPUs, not --workers
    generate(GenerateConfig(out=str(tmp_path / "cluster"), workers=3, backend="ray", progress=False,
                            **{**SETTINGS, "num_demos": 2}))
    assert calls["init"] == {"address": "ray://head.example:10001"}


@pytest.mark.parametrize("options", [{}, {"planner_range": None, "clock": "wall"}, {"planner_range": 0.5},
                                     {"type_mix": "splits"}])
def test_the_manifest_command_makes_the_same_settings(options):
    """The command a manifest records, parsed by the CLI, gives back the run's settings (OMPL's range written
    'ompl'); settings of runs made before --planner-range / --clock existed read as OMPL's range, wall clock."""
    cfg = GenerateConfig(out="o", num_demos=5, **options)
    command = generate_command(cfg.fingerprint(), "o")
    args = build_parser().parse_args(command.split()[1:])
    parsed = GenerateConfig(out=args.out, num_demos=args.num_demos, scene=args.scene, problem_type=args.problem_type,
                            shard_size=args.shard_size, planner=args.planner, time_limit=args.time_limit,
                            seed=args.seed, max_attempts=args.max_attempts, expert=args.expert,
                            planner_range=args.planner_range, clock=args.clock, type_mix=args.type_mix)
    assert parsed.fingerprint() == cfg.fingerprint()
    old = {k: v for k, v in cfg.fingerprint().items() if k not in ("planner_range", "clock", "type_mix")}
    assert generate_command(old, "o").endswith("--planner-range ompl --clock wall --type-mix upstream")


def test_the_splits_type_mix_draws_thirds():
    """type_mix "splits": the problem types of a mixed run's slots in thirds (3,000 slots); older settings
    without the key draw upstream's mix, the rows of runs made before it unchanged."""
    def types(**settings):
        task = ShardTask(0, 3000, "x", {"seed": 3, "scene": "mixed", "problem_type": "mixed", **settings}, None)
        return Counter(kind for _, kind, _ in shards._slots(task))

    thirds, upstream = types(type_mix="splits"), types()
    assert all(920 <= thirds[t] <= 1080 for t in PROBLEM_TYPES[:3]), thirds   # 1,000 ± 3 sd
    assert upstream == types(type_mix="upstream") and 1420 <= upstream["task_oriented"] <= 1580


def test_config_validation():
    for kwargs, word in (({"num_demos": 0}, "num_demos"), ({"scene": "kitchen"}, "scene"),
                         ({"planner": "rrt"}, "planner"), ({"time_limit": -1}, "time_limit"),
                         ({"backend": "dask"}, "backend"), ({"workers": 0}, "workers"),
                         ({"problem_type": "x"}, "problem_type"), ({"expert": "lula"}, "expert"),
                         ({"planner_range": -1.0}, "planner_range"), ({"clock": "sundial"}, "clock"),
                         ({"type_mix": "even"}, "type_mix")):
        with pytest.raises(ValueError, match=word):
            GenerateConfig(**{"out": "x", "num_demos": 1, **kwargs})


def test_every_bad_argument_is_one_line(tmp_path, capsys):
    for option, value, words in (("--num-demos", "-3", "num_demos must be an int >= 1, got -3"),
                                 ("--workers", "0", "workers must be an int >= 1"),
                                 ("--shard-size", "0", "shard_size must be an int >= 1"),
                                 ("--seed", "-1", "seed must be an int >= 0"),
                                 ("--max-attempts", "0", "max_attempts must be an int >= 1"),
                                 ("--time-limit", "-2", "time_limit must be a positive number"),
                                 ("--time-limit", "nan", "time_limit must be a positive number"),
                                 ("--planner-range", "0", "planner_range must be a positive number")):
        argv = ["generate", "--out", str(tmp_path / "o"), "--num-demos", "1", option, value, "--no-progress"]
        assert main(argv) == 2, option
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"raft-gym generate: error: {words}") and "\n" not in err, err
    assert not (tmp_path / "o").exists()  # refused before any work


def test_cli_help_lists_the_options(capsys):
    for command, options in (("generate", ["--num-demos", "--workers", "--shard-size", "--planner", "--time-limit",
                                           "--backend", "--seed", "--expert", "--clock", "--planner-range"]),
                             ("merge", ["--out", "MπNets"]), ("make-split", ["--counts", "--work-dir", "--version"])):
        with pytest.raises(SystemExit) as exc:
            main([command, "--help"])
        assert exc.value.code == 0
        text = capsys.readouterr().out
        assert all(o in text for o in options), command


def test_hybrid_and_both_experts_write_hybrid_paths(tmp_path):
    common = dict(num_demos=1, shard_size=1, scene="tabletop", problem_type="task_oriented", time_limit=20.0, seed=0,
                  max_attempts=4, progress=False)
    for expert in ("hybrid", "both"):
        out = tmp_path / expert
        assert main(["generate", "--out", str(out), "--num-demos", "1", "--shard-size", "1", "--scene", "tabletop",
                     "--problem-type", "task_oriented", "--time-limit", "20", "--max-attempts", "4", "--expert", expert,
                     "--no-progress"]) == 0
        manifest = json.loads((out / "manifest.json").read_text())
        assert manifest["settings"]["expert"] == expert == GenerateConfig(out=str(out), expert=expert,
                                                                           **common).fingerprint()["expert"]
        counts = manifest["counts"]["by_family"]["tabletop"]["task_oriented"]
        data = CompactShard(shard_path(out, 0))
        rows, hybrid = data.paths("hybrid")
        assert len(rows) == counts["hybrid_paths"] == (1 if expert == "hybrid" else len(rows))
        assert len(data.paths("global")[0]) == counts["global_paths"] == (0 if expert == "hybrid" else 1)
        for i, row in enumerate(rows):
            problem = data.problem(row)
            traj = hybrid[i].astype(np.float64)
            np.testing.assert_allclose(traj[0], problem.q_start, atol=1e-6)
            end = fk(torch.as_tensor(traj[-1])).numpy()
            assert np.linalg.norm(end[:3, 3] - problem.goal_pose[:3, 3]) <= 0.05 + 1e-6  # the hybrid miss rule
        # rerun with the same arguments: the finished shard is kept (resume works for the new settings too)
        again = generate(GenerateConfig(out=str(out), expert=expert, **common))
        assert again["runs"][-1]["shards_skipped"] == 1
