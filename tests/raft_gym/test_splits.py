"""Frozen splits: the bundled mini split, checksums, building + resuming, the registry, env access by name."""
import gzip
import hashlib
import json
import shutil
from collections import Counter

import gymnasium as gym
import numpy as np
import pytest

import raft_gym  # noqa: F401  (registers the env)
from raft_gym.data.splits import (DEFAULT_EXPERT, FULL_COUNTS, MINI_COUNTS, SPLITS_DIR, available_splits,
                                  build_split, checksum, load_split, split_info, type_counts, write_split)
from raft_gym.experts.global_expert import GlobalExpert
from raft_gym.envs.common import BUNDLED_SPLITS, EnvConfig, resolve_split
from raft_gym.problems import PROBLEM_TYPES, sample_problem
from raft_gym.scene.scenes import SCENE_TYPES


@pytest.fixture(scope="module")
def mini():
    return load_split("mini")


def test_type_counts_hand_cases():
    assert type_counts(600) == {"task_oriented": 200, "neutral_start": 200, "neutral_goal": 200}
    assert type_counts(20) == {"task_oriented": 8, "neutral_start": 6, "neutral_goal": 6}
    assert type_counts(10) == {"task_oriented": 4, "neutral_start": 3, "neutral_goal": 3}
    assert type_counts(1) == {"task_oriented": 1, "neutral_start": 0, "neutral_goal": 0}


def test_mini_counts_and_checksum(mini):
    assert "mini" in available_splits() and sum(MINI_COUNTS.values()) == len(mini) == 60
    families = Counter(p.scene_type for p in mini)
    assert families == Counter(MINI_COUNTS)
    # proportional to the full split: 1/30 of each family
    assert all(FULL_COUNTS[f] == 30 * n for f, n in MINI_COUNTS.items())
    kinds = Counter((p.scene_type, p.problem_type) for p in mini)
    for family, n in MINI_COUNTS.items():
        assert {t: kinds[family, t] for t in PROBLEM_TYPES} == type_counts(n)
        assert kinds[family, "neutral_start"] == kinds[family, "neutral_goal"]
    # stored in SCENE_TYPES, then PROBLEM_TYPES order; one scene seed per problem (no repeats)
    order = [(SCENE_TYPES.index(p.scene_type), PROBLEM_TYPES.index(p.problem_type)) for p in mini]
    assert order == sorted(order)
    assert len({p.seed for p in mini}) == 60
    info = split_info("mini")
    assert info["version"] == 1 and info["num_problems"] == 60 and info["expert"]["planner"] == "rrtconnect"
    # the checksum: SHA-256 of the stored problem dicts as sorted-key, whitespace-free JSON
    with gzip.open(SPLITS_DIR / "mini.json.gz", "rt") as f:
        stored = json.load(f)
    assert stored["format"] == "raft_gym.problems"
    canonical = json.dumps(stored["problems"], sort_keys=True, separators=(",", ":"))
    assert info["sha256"] == hashlib.sha256(canonical.encode()).hexdigest() == checksum(stored["problems"])


def test_mini_problems_replay_and_are_solvable(mini):
    """A stored problem is exactly the one its seed samples, and the global expert joins its start and goal."""
    problem = next(p for p in mini if p.scene_type == "tabletop" and p.problem_type == "neutral_goal")
    assert sample_problem(problem.scene_type, problem.problem_type, problem.seed) == problem
    expert = GlobalExpert(**split_info("mini")["expert"])
    result = expert.plan(problem, seed=problem.seed)
    assert result is not None and result.trajectory.shape == (50, 7)
    np.testing.assert_allclose(result.trajectory[0], problem.q_start)


def test_checksum_ignores_the_file_encoding(tmp_path):
    """The same problems re-encoded (plain JSON, indented, keys reversed) still pass the registered checksum."""
    root = _copy_registry(tmp_path)
    with gzip.open(root / "mini.json.gz", "rt") as f:
        data = json.load(f)

    def reverse(x):
        if isinstance(x, dict):
            return {k: reverse(x[k]) for k in reversed(list(x))}
        return [reverse(v) for v in x] if isinstance(x, list) else x

    (root / "mini.json.gz").write_text(json.dumps(reverse(data), indent=2))
    assert len(load_split("mini", root=root)) == 60


def _copy_registry(tmp_path):
    for name in ("index.json", "mini.json.gz"):
        shutil.copy(SPLITS_DIR / name, tmp_path / name)
    return tmp_path


def test_tampered_split_fails_the_checksum(tmp_path):
    root = _copy_registry(tmp_path)
    with gzip.open(root / "mini.json.gz", "rt") as f:
        data = json.load(f)
    data["problems"][5]["q_start"][0] += 1e-9
    with gzip.open(root / "mini.json.gz", "wt") as f:
        json.dump(data, f)
    with pytest.raises(ValueError, match=r"split 'mini' \(.*\) fails its checksum: sha256 [0-9a-f]{64}, the "
                                         r"registry .* records [0-9a-f]{64} \(version 1\)"):
        load_split("mini", root=root)


def test_unknown_names_list_the_valid_ones(tmp_path):
    with pytest.raises(ValueError, match=r"unknown split 'nope'; available splits: \[.*'mini'.*\]"):
        load_split("nope")
    with pytest.raises(ValueError, match=r"^unknown split 'nope'; bundled splits: \[.*'mini'.*\]; or pass a path"):
        resolve_split("nope")
    with pytest.raises(ValueError, match=r"bundled splits: \[.*'mini'"):
        gym.make("RaftGym/FrankaPlanning-v0", split="nope")
    assert available_splits(tmp_path) == []  # an empty root has no registry


def test_env_with_split_name(mini):
    assert "mini" in BUNDLED_SPLITS and resolve_split("mini") == SPLITS_DIR / "mini.json.gz"
    assert EnvConfig(split="mini").split == "mini"
    env = gym.make("RaftGym/FrankaPlanning-v0", split="mini", verify="spheres")
    obs, _ = env.reset(seed=0)
    assert env.unwrapped.problem == mini[0]  # sequential order starts at the first problem
    np.testing.assert_allclose(obs["q_start"], mini[0].q_start, atol=1e-6)
    _, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert terminated and not truncated and np.isfinite(reward) and reward == info["min_clearance"]
    env.close()


class _NoPlanning(GlobalExpert):
    """DEFAULT_EXPERT's settings; fails the test if it is asked to plan."""

    def plan(self, *args, **kwargs):
        raise AssertionError("a resumed build must not plan again")


def test_build_write_resume_and_subset_of_mini(mini, tmp_path):
    """One merged-cubby slot per problem type, seed 0: slot 0 of each type is slot 0 of mini's, so the tiny
    split equals mini's first merged-cubby problem of each type; a second build reads the slot log."""
    counts = {"merged_cubby": 3}
    problems, record = build_split("tiny", counts, 0, DEFAULT_EXPERT, work_dir=tmp_path / "work", progress=False)
    firsts = [next(p for p in mini if p.scene_type == "merged_cubby" and p.problem_type == t) for t in PROBLEM_TYPES]
    assert problems == firsts
    assert record["num_problems"] == 3 and record["counts"] == counts and record["build"]["attempts"] >= 3
    path = write_split("tiny", problems, record, version=2, root=tmp_path / "root")
    assert available_splits(tmp_path / "root") == ["tiny"] and path.name == "tiny.json.gz"
    assert load_split("tiny", root=tmp_path / "root") == problems
    assert split_info("tiny", root=tmp_path / "root")["version"] == 2
    resumed, _ = build_split("tiny", counts, 0, _NoPlanning(**DEFAULT_EXPERT), work_dir=tmp_path / "work",
                             progress=False)
    assert resumed == problems


def test_build_validation():
    with pytest.raises(ValueError, match="unknown scene types"):
        build_split("x", {"kitchen": 1})
    with pytest.raises(ValueError, match="has no recipe"):
        build_split("x")
    with pytest.raises(ValueError, match="counts\\['cubby'\\]"):
        build_split("x", {"cubby": -1})


def test_global_solvable_when_built(mini):
    if "global_solvable" not in available_splits():
        pytest.skip("global_solvable is not built (raft-gym make-split global_solvable)")
    full = load_split("global_solvable")
    assert Counter(p.scene_type for p in full) == Counter(FULL_COUNTS)
    kinds = Counter((p.scene_type, p.problem_type) for p in full)
    for family, n in FULL_COUNTS.items():
        assert {t: kinds[family, t] for t in PROBLEM_TYPES} == type_counts(n)
    # mini holds the first slots of each (family, type) of the full split
    for family in MINI_COUNTS:
        for t in PROBLEM_TYPES:
            small = [p for p in mini if (p.scene_type, p.problem_type) == (family, t)]
            large = [p for p in full if (p.scene_type, p.problem_type) == (family, t)]
            assert large[:len(small)] == small
