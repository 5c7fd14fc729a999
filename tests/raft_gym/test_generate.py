"""raft-gym generate / merge: shards, seed derivation, SIGKILL + resume, merging, the ray backend, the CLI."""
import json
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

from raft_gym.cli import main
from raft_gym.data.generate import RAY_MISSING, GenerateConfig, generate, merge_run
from raft_gym.data.shards import PROBLEM_MIX, shard_path
from raft_gym.data.hdf5 import DatasetReader
from raft_gym.problems import PROBLEM_TYPES
from raft_gym.robot import fk

REPO = Path(__file__).resolve().parents[2]
# 3 shards x 2 cubby demos; with this seed every attempt plans in < 1 s, far below the time limit, so the rows
# do not depend on the machine's speed (a plan that hits the limit would)
SETTINGS = dict(num_demos=6, shard_size=2, scene="cubby", time_limit=20.0, seed=7)
CLI_ARGS = ["--num-demos", "6", "--shard-size", "2", "--scene", "cubby", "--time-limit", "20", "--seed", "7",
            "--no-progress"]


def _seeds(out) -> list[list[int]]:
    """Seeds of each shard's rows, in shard order."""
    manifest = json.loads((Path(out) / "manifest.json").read_text())
    return [DatasetReader(Path(out) / s["file"]).get_batch(np.arange(s["demos"]))["seed"].tolist()
            for s in manifest["shards"]]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted run on two worker processes."""
    out = tmp_path_factory.mktemp("reference")
    manifest = generate(GenerateConfig(out=str(out), workers=2, progress=False, **SETTINGS))
    return out, manifest


def test_shards_open_with_the_right_counts(reference):
    out, manifest = reference
    assert manifest["status"] == "complete" and [s["file"] for s in manifest["shards"]] == \
        ["shard_00000.h5", "shard_00001.h5", "shard_00002.h5"]
    total = 0
    for shard in manifest["shards"]:
        reader = DatasetReader(out / shard["file"])
        assert len(reader) == shard["demos"] == shard["slots"] == 2
        assert json.loads(reader.attrs["raft_gym_shard"])["demos"] == 2
        total += len(reader)
        for i in range(len(reader)):
            item = reader[i]
            problem = reader.problem(i)
            assert item["scene_type"] == problem.scene_type == "cubby" and item["expert"] == "global"
            assert problem.seed == item["seed"]
            traj = item["trajectory"].astype(np.float64)
            assert traj.shape == (50, 7)
            np.testing.assert_allclose(traj[0], problem.q_start, atol=1e-6)  # float32 storage
            # the last configuration reaches the goal pose (1 mm, float32)
            end = fk(torch.as_tensor(traj[-1])).numpy()
            assert np.linalg.norm(end[:3, 3] - problem.goal_pose[:3, 3]) < 1e-3
    counts = manifest["counts"]
    assert counts["demos"] == total == 6 and counts["empty_slots"] == 0
    assert counts["attempts"] >= 6 and counts["solved_fraction"] == pytest.approx(6 / counts["attempts"])
    assert sum(v["demos"] for v in counts["by_family"]["cubby"].values()) == 6
    assert counts["demos_per_s_per_core"]["cubby"] > 0
    assert manifest["runs"][-1]["shards_done"] == 3 and manifest["runs"][-1]["workers"] == 2


def test_rows_follow_the_documented_seed_derivation(reference):
    """Slot j of shard k: default_rng([seed, k, j]) draws the problem type from PROBLEM_MIX, then one seed per
    attempt; each row is the slot's first successful attempt, so its seed is among the slot's attempt seeds."""
    out, _ = reference
    for k, seeds in enumerate(_seeds(out)):
        reader = DatasetReader(shard_path(out, k))
        for j, seed in enumerate(seeds):
            rng = np.random.default_rng([SETTINGS["seed"], k, j])
            kind = PROBLEM_TYPES[int(rng.choice(3, p=[PROBLEM_MIX[t] for t in PROBLEM_TYPES]))]
            attempts = [int(rng.integers(2**62)) for _ in range(10)]
            assert seed in attempts and reader[j]["problem_type"] == kind


def _run_until_first_shard(out: Path) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-m", "raft_gym.cli", "generate", "--out", str(out), *CLI_ARGS],
                            cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.monotonic() + 120
    while not os.path.exists(shard_path(out, 0)):
        assert proc.poll() is None, "generate exited before writing its first shard"
        assert time.monotonic() < deadline, "no shard after 120 s"
        time.sleep(0.01)
    return proc


def test_sigkill_then_rerun_gives_the_same_rows(reference, tmp_path):
    ref_out, _ = reference
    out = tmp_path / "killed"
    proc = _run_until_first_shard(out)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    present = sorted(p.name for p in out.glob("shard_*.h5"))
    assert "shard_00000.h5" in present and len(present) < 3  # killed mid-run
    for name in present:  # every file at a shard's name is complete
        assert len(DatasetReader(out / name)) == 2
    first = (out / "shard_00000.h5").stat()
    assert main(["generate", "--out", str(out), *CLI_ARGS]) == 0
    assert (out / "shard_00000.h5").stat().st_mtime_ns == first.st_mtime_ns  # finished shards are not redone
    assert not list(out.glob("*.tmp*"))  # the killed writers' temporaries are gone too
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "complete" and len(manifest["runs"]) == 2
    assert manifest["runs"][1]["shards_skipped"] == len(present)
    assert manifest["runs"][1]["shards_done"] == 3 - len(present)
    seeds = _seeds(out)
    flat = [s for shard in seeds for s in shard]
    assert len(set(flat)) == len(flat) == 6  # no duplicated rows
    assert seeds == _seeds(ref_out)  # no missing rows: the same rows as the uninterrupted 2-worker run


def test_other_settings_are_refused(reference):
    out, _ = reference
    with pytest.raises(ValueError, match="another --out"):
        generate(GenerateConfig(out=str(out), progress=False, **{**SETTINGS, "seed": 8}))


def test_merge_concatenates_the_shards(reference, tmp_path):
    out, _ = reference
    merged = tmp_path / "all.h5"
    assert main(["merge", str(out), "--out", str(merged)]) == 0
    reader = DatasetReader(merged)
    assert len(reader) == 6
    shards = [DatasetReader(shard_path(out, k)) for k in range(3)]
    batch = reader.get_batch(np.arange(6), dtype=torch.float64)
    for key in ("seed", "trajectory", "q_start", "goal_pose", "planning_time"):
        expected = torch.cat([r.get_batch(np.arange(2), dtype=torch.float64)[key] for r in shards])
        assert torch.equal(batch[key], expected), key
    # scenes too (each shard is padded to its own widest scene; the stored problems compare them exactly)
    assert [reader.problem(i) for i in range(6)] == [r.problem(j) for r in shards for j in range(2)]


def test_merge_refuses_an_unfinished_run(reference, tmp_path):
    out, _ = reference
    partial = tmp_path / "partial"
    partial.mkdir()
    for name in ("manifest.json", "shard_00000.h5"):
        (partial / name).write_bytes((out / name).read_bytes())
    with pytest.raises(ValueError, match=r"2 shard\(s\) not finished \(shard_00001.h5, shard_00002.h5"):
        merge_run(partial, tmp_path / "x.h5")
    with pytest.raises(ValueError, match="no readable manifest.json"):
        merge_run(tmp_path / "nothing", tmp_path / "x.h5")


def test_ray_backend(tmp_path, monkeypatch, capsys):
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
        manifest = generate(GenerateConfig(out=str(out), workers=1, backend="ray", progress=False,
                                           **{**SETTINGS, "num_demos": 1}))
        assert manifest["counts"]["demos"] == 1 and len(DatasetReader(shard_path(out, 0))) == 1
        ray.shutdown()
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
    out = tmp_path / "fake_ray"
    manifest = generate(GenerateConfig(out=str(out), workers=3, backend="ray", progress=False,
                                       **{**SETTINGS, "num_demos": 2}))
    assert calls == {"init": {"num_cpus": 3, "include_dashboard": False}, "num_cpus": 1}
    assert manifest["counts"]["demos"] == 2 and len(DatasetReader(shard_path(out, 0))) == 2


def test_config_validation():
    for kwargs, word in (({"num_demos": 0}, "num_demos"), ({"scene": "kitchen"}, "scene"),
                         ({"planner": "rrt"}, "planner"), ({"time_limit": -1}, "time_limit"),
                         ({"backend": "dask"}, "backend"), ({"workers": 0}, "workers"),
                         ({"problem_type": "x"}, "problem_type")):
        with pytest.raises(ValueError, match=word):
            GenerateConfig(**{"out": "x", "num_demos": 1, **kwargs})


def test_cli_help_lists_the_options(capsys):
    for command, options in (("generate", ["--num-demos", "--workers", "--shard-size", "--planner", "--time-limit",
                                           "--backend", "--seed"]),
                             ("merge", ["--out"]), ("make-split", ["--counts", "--work-dir", "--version"])):
        with pytest.raises(SystemExit) as exc:
            main([command, "--help"])
        assert exc.value.code == 0
        text = capsys.readouterr().out
        assert all(o in text for o in options), command


def test_shards_without_the_expert_key_are_resumed_by_a_default_run(reference):
    """Shards written before the ``expert`` option existed carry settings without the key: a default run (or one
    naming expert="global") skips them untouched; a hybrid run refuses the directory."""
    out, _ = reference
    for k in range(3):
        stored = json.loads(DatasetReader(shard_path(out, k)).attrs["raft_gym_shard"])["settings"]
        assert "expert" not in stored  # the pre-option layout
    assert "expert" not in GenerateConfig(out="x", num_demos=1).fingerprint()
    mtimes = [os.stat(shard_path(out, k)).st_mtime_ns for k in range(3)]
    for kwargs in ({}, {"expert": "global"}):
        manifest = generate(GenerateConfig(out=str(out), progress=False, **SETTINGS, **kwargs))
        assert manifest["runs"][-1]["shards_skipped"] == 3 and manifest["runs"][-1]["shards_done"] == 0
    assert [os.stat(shard_path(out, k)).st_mtime_ns for k in range(3)] == mtimes
    with pytest.raises(ValueError, match="another --out"):
        generate(GenerateConfig(out=str(out), progress=False, expert="hybrid", **SETTINGS))


def test_hybrid_and_both_experts_write_hybrid_solutions(tmp_path):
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
        hybrid = DatasetReader(shard_path(out, 0), expert="hybrid")
        assert len(hybrid) == counts["hybrid_demos"] == (1 if expert == "hybrid" else len(hybrid))
        glob = DatasetReader(shard_path(out, 0), expert="global")
        assert len(glob) == (0 if expert == "hybrid" else 1)  # hybrid rows leave global_solutions at zeros
        for i in range(len(hybrid)):
            item, problem = hybrid[i], hybrid.problem(i)
            assert item["expert"] == expert
            traj = item["trajectory"].astype(np.float64)
            np.testing.assert_allclose(traj[0], problem.q_start, atol=1e-6)
            end = fk(torch.as_tensor(traj[-1])).numpy()
            assert np.linalg.norm(end[:3, 3] - problem.goal_pose[:3, 3]) <= 0.05 + 1e-6  # the hybrid miss rule
            np.testing.assert_allclose(item["target_pose"][:3], end[:3, 3], atol=1e-5)  # hindsight target
        # rerun with the same arguments: the finished shard is kept (resume works for the new settings too)
        again = generate(GenerateConfig(out=str(out), expert=expert, **common))
        assert again["runs"][-1]["shards_skipped"] == 1
    with pytest.raises(ValueError, match="expert"):
        GenerateConfig(out="x", num_demos=1, expert="lula")
