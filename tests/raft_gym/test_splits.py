"""Frozen splits, reading side: the bundled mini split, checksums, the registry, env access by name, the
bundled paper splits (definitions, disjointness) and recipes not built yet."""
import gzip
import hashlib
import json
import shutil
from collections import Counter

import gymnasium as gym
import numpy as np
import pytest
import torch

import raft_gym  # noqa: F401  (registers the env)
from raft_gym.data.splits import (FULL_COUNTS, MINI_COUNTS, PAPER_SPLITS, RECIPES, SPLITS_DIR, available_splits,
                                  checksum, defined_splits, load_split, split_info, type_counts, write_split)
from raft_gym.engine import BUNDLED_SPLITS, resolve_split
from raft_gym.envs.common import EnvConfig
from raft_gym.experts.global_expert import GlobalExpert
from raft_gym.problems import PROBLEM_TYPES, sample_problem
from raft_gym.robot import JOINT_LIMITS, fk
from raft_gym.robot.spheres import self_collision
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
    assert info["version"] == 2 and info["rule"]["name"] == "mpinets-evaluator" and info["num_problems"] == 60 and info["expert"]["planner"] == "rrtconnect"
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
                                         r"registry .* records [0-9a-f]{64} \(version 2\)"):
        load_split("mini", root=root)


def test_a_truncated_split_file_is_one_clear_error(tmp_path):
    root = _copy_registry(tmp_path)
    raw = (root / "mini.json.gz").read_bytes()
    (root / "mini.json.gz").write_bytes(raw[:len(raw) // 2])
    with pytest.raises(ValueError, match=r"^split 'mini' \(.*\) is not a readable problems file \(EOFError: .*\): "
                                         r"restore it or rebuild it with raft-gym make-split mini$"):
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


@pytest.mark.parametrize("name", list(PAPER_SPLITS))
def test_full_split_when_built(name, mini):
    """A built full split has its recipe's definition and seed, upstream's counts and thirds of types; its mini
    version <name>_mini (same seed and definition) holds its first slots of each (family, type)."""
    if name not in available_splits():
        pytest.skip(f"{name} is not built (raft-gym make-split {name})")
    full, info = load_split(name), split_info(name)
    assert (info["definition"], info["seed"]) == (RECIPES[name]["definition"], RECIPES[name]["seed"])
    assert Counter(p.scene_type for p in full) == Counter(FULL_COUNTS)
    kinds = Counter((p.scene_type, p.problem_type) for p in full)
    for family, n in FULL_COUNTS.items():
        assert {t: kinds[family, t] for t in PROBLEM_TYPES} == type_counts(n)
    small_name = f"{name}_mini"
    if small_name not in available_splits():
        pytest.skip(f"{small_name} is not built")
    small_info = split_info(small_name)
    assert (small_info["definition"], small_info["seed"]) == (info["definition"], info["seed"])
    small_split = load_split(small_name)
    for family in MINI_COUNTS:
        for t in PROBLEM_TYPES:
            small = [p for p in small_split if (p.scene_type, p.problem_type) == (family, t)]
            large = [p for p in full if (p.scene_type, p.problem_type) == (family, t)]
            assert large[:len(small)] == small


def _close(a, b, atol: float = 1e-12) -> bool:
    """Equal problem dicts, floats within ``atol``: a split's file against a resample on this machine, whose BLAS
    kernels may round the scene's and the goal's floats differently from the builder's (docs/DATA.md § Checked)."""
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_close(a[k], b[k], atol) for k in a)
    if isinstance(a, (list, tuple)):
        return isinstance(b, (list, tuple)) and len(a) == len(b) and all(_close(x, y, atol) for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, float):
        return abs(a - b) <= atol or a == b
    return a == b


def _built_paper_splits() -> dict:
    """name → problems of every bundled paper split and paper-split mini."""
    return {name: load_split(name) for name in available_splits() if name.removesuffix("_mini") in PAPER_SPLITS}


def test_bundled_paper_splits_follow_their_definitions_and_are_disjoint():
    """Bundled paper splits and their minis: their recipe's definition, counts, thirds of types, the stored
    problem as the definition says (revised to an in-limits, self-collision-free reached configuration for
    hybrid / both, as sampled for global), the env loads them by name, and no sampled problem is in two paper
    splits (a mini shares its split's)."""
    assert len({seed for _, seed, _ in PAPER_SPLITS.values()}) == len(PAPER_SPLITS)  # own seed streams each
    built = _built_paper_splits()
    if not built:
        pytest.skip("no paper split is built (raft-gym make-split both_solvable_mini)")
    owner = {}
    lim = JOINT_LIMITS.numpy()
    for name, problems in built.items():
        definition = split_info(name)["definition"]
        assert definition == RECIPES[name]["definition"]
        counts = MINI_COUNTS if name.endswith("_mini") else FULL_COUNTS
        assert Counter(p.scene_type for p in problems) == Counter(counts)
        kinds = Counter((p.scene_type, p.problem_type) for p in problems)
        for family, n in counts.items():
            assert {t: kinds[family, t] for t in PROBLEM_TYPES} == type_counts(n)
        for p in problems[::max(1, len(problems) // 60)]:  # replaying 60 problems per split is enough
            sampled = sample_problem(p.scene_type, p.problem_type, p.seed)
            np.testing.assert_allclose(p.q_start, sampled.q_start, rtol=0, atol=1e-12)
            # the scene is generate_scene of the seed it records (raft_gym.data.leakage compares scenes by it)
            assert _close(p.to_dict()["obstacles"], sampled.to_dict()["obstacles"])
            assert p.info["scene_seed"] == sampled.scene.seed
            if definition == "global":
                assert _close(p.to_dict(), sampled.to_dict())
            else:
                assert "hindsight" in p.info and p.info["hindsight"]["position_shift"] < 0.05
                np.testing.assert_allclose(p.goal_pose, fk(torch.as_tensor(p.q_goal)).numpy(), atol=1e-12)
                assert ((p.q_goal >= lim[:, 0]) & (p.q_goal <= lim[:, 1])).all()
                assert not bool(self_collision(torch.as_tensor(p.q_goal)))
        for p in problems:
            key = (p.scene_type, p.problem_type, p.seed)
            base = name.removesuffix("_mini")
            assert owner.setdefault(key, base) == base, (key, owner[key], name)
        env = gym.make("RaftGym/FrankaPlanning-v0", split=name, verify="spheres")
        env.reset(seed=0)
        assert env.unwrapped.problem == problems[0]
        env.close()


# ---------------------------------------------------------------------------------------------- paper splits


def test_unbuilt_recipes_name_their_build_command(tmp_path):
    """Recipe names without a file are defined but not built: loading them (directly or through the env)
    raises a ValueError naming make-split with the recipe's definition; the bundled paper splits are at their
    recipes' versions."""
    root = _copy_registry(tmp_path)
    info = defined_splits(root)
    assert set(RECIPES) <= set(info)
    assert info["mini"] == {"built": True, "version": 2, "definition": "global",
                            "recipe": {"definition": "global", "version": 2}}
    for name in ("global_solvable", "hybrid_solvable", "both_solvable", "hybrid_solvable_mini"):
        definition = PAPER_SPLITS[name.removesuffix("_mini")][0]
        assert not info[name]["built"] and info[name]["recipe"]["definition"] == definition
        with pytest.raises(ValueError, match=rf"split '{name}' is defined \({definition}: .*\) "
                                             rf"but not built yet in .*; build it with raft-gym make-split {name} "):
            load_split(name, root=root)
    with pytest.raises(ValueError, match=r"unknown split 'nope'; .*; defined but not built: \[.*'hybrid_solvable'"):
        split_info("nope", root=root)
    bundled = defined_splits()
    for name in PAPER_SPLITS:
        if bundled[name]["built"]:
            assert bundled[name]["version"] == bundled[name]["recipe"]["version"]
            assert bundled[name]["definition"] == bundled[name]["recipe"]["definition"]
    unbuilt = [n for n, d in bundled.items() if not d["built"]]
    if not unbuilt:
        pytest.skip("every recipe is built")
    assert unbuilt[0] in BUNDLED_SPLITS and unbuilt[0] not in list(BUNDLED_SPLITS)
    with pytest.raises(ValueError, match=rf"split '{unbuilt[0]}' is defined .* make-split {unbuilt[0]}"):
        gym.make("RaftGym/FrankaPlanning-v0", split=unbuilt[0])


def test_records_of_old_definition_names_read_as_the_new(mini, tmp_path):
    """A registry written before the rename: "global_solvable" meant the exclusive class, "both_solvable" both."""
    for name, old, new in (("a", "global_solvable", "global_only"), ("b", "hybrid_solvable", "hybrid_only"),
                           ("c", "both_solvable", "both"), ("d", None, "global")):
        write_split(name, mini[:1], {"num_problems": 1, **({"definition": old} if old else {})}, root=tmp_path)
        assert split_info(name, root=tmp_path)["definition"] == new
        assert defined_splits(tmp_path)[name]["definition"] == new


def test_every_bundled_split_starts_and_ends_valid_under_the_rule():
    """MπNets' generator never emits a problem whose start or goal is invalid: every bundled split's q_start
    and q_goal pass the evaluator's rule (BulletVerifier: both bullet models, MπNets' self spheres, limits),
    the sphere checker on its own included, and each split was built under the current rule."""
    from raft_gym.sim.verifier import BulletVerifier, rule_fingerprint

    names = available_splits()
    assert "mini" in names
    with BulletVerifier() as verifier:
        for name in names:
            assert split_info(name)["rule"]["fingerprint"] == rule_fingerprint(), name
            problems = load_split(name)
            ends = torch.as_tensor(np.stack([q for p in problems for q in (p.q_start, p.q_goal)]))
            assert not self_collision(ends).any(), name
            for i, p in enumerate(problems):
                verifier.set_scene(p.obstacles)
                assert verifier.valid(np.stack([p.q_start, p.q_goal])).all(), (name, i)
