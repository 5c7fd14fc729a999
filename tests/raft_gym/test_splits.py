"""Frozen splits: the bundled mini split, checksums, building + resuming, the registry, env access by name; the
paper splits (definitions, disjointness, hindsight goal revision) with scripted and with the real experts."""
import gzip
import hashlib
import json
import shutil
from collections import Counter

import gymnasium as gym
import numpy as np
import pytest

import torch
from scipy.spatial.transform import Rotation

import raft_gym  # noqa: F401  (registers the env)
import raft_gym.data.split_build as split_build_module
import raft_gym.data.split_classified as split_classified_module
import raft_gym.data.split_global as split_global_module
from raft_gym.cli import main as cli_main
from raft_gym.data.classify import DEFAULT_EXPERT, revise_goal
from raft_gym.data.split_build import build_split, make_split
from raft_gym.data.splits import (FULL_COUNTS, MINI_COUNTS, PAPER_SPLITS, RECIPES, SPLITS_DIR, available_splits,
                                  checksum, defined_splits, load_split, split_info, type_counts, write_split)
from raft_gym.experts.global_expert import GlobalExpert
from raft_gym.engine import BUNDLED_SPLITS, resolve_split
from raft_gym.envs.common import EnvConfig
from raft_gym.problems import PROBLEM_TYPES, PlanningProblem, sample_problem
from raft_gym.robot import JOINT_LIMITS, fk
from raft_gym.robot.spheres import self_collision
from raft_gym.scene.scenes import SCENE_TYPES, primitive_to_dict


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
            np.testing.assert_array_equal(p.q_start, sampled.q_start)
            if definition == "global":
                assert p == sampled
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
def _outcome(seed: int) -> int:
    """Scripted classification of a problem seed: 0 global only, 1 hybrid only, 2 both, 3 neither."""
    return (seed >> 7) % 4


def _unsampled(seed: int) -> bool:
    return (seed >> 3) % 9 == 0


SCRIPTED = {0: "global_only", 1: "hybrid_only", 2: "both", 3: "neither"}
KEPT = {"global_only": {0}, "hybrid_only": {1}, "both": {2}, "hybrid": {1, 2}}  # the outcomes each definition keeps
SHIFT = np.array([0.01, -0.01, 0.01, 0.0, 0.01, 0.0, 0.01])


class _Result:
    def __init__(self, success, reason=None, trajectory=None):
        self.success, self.reason, self.trajectory = success, reason, trajectory


class _ScriptedGlobal:
    """GlobalExpert's plan / last_result: solves a problem iff its seed's outcome is 0 or 2."""

    def __init__(self):
        self.calls, self.last_result = [], None

    def plan(self, problem, seed=None):
        assert seed == problem.seed
        self.calls.append(problem)
        self.last_result = _Result(_outcome(problem.seed) in (0, 2), None if _outcome(problem.seed) in (0, 2)
                                   else "scripted failure")
        return self.last_result if self.last_result.success else None


class _ScriptedHybrid:
    """HybridExpert's solve_batch: succeeds iff the outcome is 1 or 2, ending at q_goal + SHIFT."""

    def __init__(self):
        self.batches = []

    def solve_batch(self, problems, seeds):
        assert list(seeds) == [p.seed for p in problems]
        self.batches.append([p.seed for p in problems])
        return [_Result(True, None, np.stack([p.q_start, p.q_goal + SHIFT])) if _outcome(p.seed) in (1, 2)
                else _Result(False, "scripted miss") for p in problems]


class _Refuse(_ScriptedGlobal, _ScriptedHybrid):
    def plan(self, *args, **kwargs):
        raise AssertionError("a resumed build must not classify again")

    solve_batch = plan


@pytest.fixture()
def fake_sampler(monkeypatch, mini):
    """sample_problem stand-in: mini's first tabletop problem of the type, relabelled with the seed (instant);
    some seeds fail to sample."""
    by_kind = {t: next(p for p in mini if p.scene_type == "tabletop" and p.problem_type == t) for t in PROBLEM_TYPES}

    def sample(scene, kind, seed):
        if _unsampled(seed):
            raise RuntimeError("no valid problem")
        return PlanningProblem.from_dict({**by_kind[kind].to_dict(), "seed": seed})

    for module in (split_global_module, split_classified_module):
        monkeypatch.setattr(module, "sample_problem", sample)
    return by_kind


def _same(a, b) -> bool:
    """Primitives (or lists of them) equal in their serialised form."""
    if isinstance(a, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return primitive_to_dict(a) == primitive_to_dict(b)


def _stream(kind: str, j: int, n: int = 200) -> list[int]:
    rng = np.random.default_rng([0, SCENE_TYPES.index("tabletop"), PROBLEM_TYPES.index(kind), j])
    return [int(rng.integers(2**62)) for _ in range(n)]


def test_classified_splits_follow_their_definitions(fake_sampler, tmp_path):
    """Scripted experts, one seed: each slot holds the first problem of its seed stream whose outcome the
    definition accepts (global_only: the sampled problem; the others: the goal revised to the hybrid demo's
    end, planned by the global expert); the exclusive classes share no problem, "hybrid" holds "hybrid_only"
    and "both" problems; with one work dir no problem is classified twice; a second build replays everything
    from the class log."""
    counts, built, hybrid_seeds = {"tabletop": 6}, {}, []
    glob = _ScriptedGlobal()
    for definition in ("global_only", "hybrid_only", "both", "hybrid"):
        hyb = _ScriptedHybrid()
        problems, record = build_split(definition, counts, 0, glob, definition=definition, hybrid_expert=hyb,
                                       max_attempts=60, batch_size=4, work_dir=tmp_path, progress=False)
        built[definition] = problems
        hybrid_seeds += [s for b in hyb.batches for s in b]
        assert record["definition"] == definition and record["num_problems"] == 6
        for p in problems:
            kind = p.problem_type
            j = [q for q in problems if q.problem_type == kind].index(p)
            first = next(s for s in _stream(kind, j) if not _unsampled(s) and _outcome(s) in KEPT[definition])
            assert p.seed == first
            sampled = fake_sampler[kind]
            if definition == "global_only":
                np.testing.assert_array_equal(p.goal_pose, sampled.goal_pose)
                assert _same(p.target_volume, sampled.target_volume) and "hindsight" not in p.info
            else:
                np.testing.assert_allclose(p.q_goal, sampled.q_goal + SHIFT, atol=0)
                np.testing.assert_allclose(p.goal_pose, fk(torch.as_tensor(p.q_goal)).numpy(), atol=1e-12)
                np.testing.assert_allclose(p.target_volume.center, p.goal_pose[:3, 3], atol=1e-12)
        by_family = record["build"]["by_family"]["tabletop"]
        assert sum(v["classes"].get(SCRIPTED[c], 0) for v in by_family.values() for c in KEPT[definition]) == 6
    assert len(hybrid_seeds) == len(set(hybrid_seeds))  # each problem classified once across the four builds
    # the global expert ran on the revised problem exactly when the hybrid expert succeeded
    assert all(("hindsight" in p.info) == (_outcome(p.seed) in (1, 2)) for p in glob.calls)
    keys = {d: {(p.scene_type, p.problem_type, p.seed) for p in ps} for d, ps in built.items()}
    assert not keys["global_only"] & keys["hybrid_only"]
    assert not keys["global_only"] & keys["both"]
    assert not keys["hybrid_only"] & keys["both"]
    assert keys["hybrid"] & keys["both"] and keys["hybrid"] & keys["hybrid_only"]
    for definition, problems in built.items():
        again, _ = build_split(definition, counts, 0, _Refuse(), definition=definition, hybrid_expert=_Refuse(),
                               max_attempts=60, work_dir=tmp_path, progress=False)
        assert again == problems
    # a log written before the outcomes were renamed replays the same problems
    (log,) = tmp_path.glob("split-classes-*.jsonl")
    old = {"global_only": "global_solvable", "hybrid_only": "hybrid_solvable", "both": "both_solvable"}
    entries = [json.loads(line) for line in log.read_text().splitlines()]
    log.write_text("".join(json.dumps({**e, "class": old.get(e["class"], e["class"])}) + "\n" for e in entries))
    for definition in ("hybrid", "global_only"):
        again, _ = build_split(definition, counts, 0, _Refuse(), definition=definition, hybrid_expert=_Refuse(),
                               max_attempts=60, work_dir=tmp_path, progress=False)
        assert again == built[definition]


def test_hybrid_failures_skip_the_global_expert_unless_global_only_needs_it(fake_sampler, tmp_path):
    """Builds of hybrid / both log a hybrid failure as "hybrid_failed" without running the global expert; a
    later global_only build in the same work dir completes those entries with the global expert alone (the
    hybrid expert runs on no logged problem), keeping the logged hybrid reason, and its problems are those of
    a build from scratch."""
    counts = {"tabletop": 3}
    glob, hyb = _ScriptedGlobal(), _ScriptedHybrid()
    build_split("b", counts, 0, glob, definition="both", hybrid_expert=hyb, max_attempts=60, work_dir=tmp_path,
                progress=False)
    assert glob.calls and all(_outcome(p.seed) in (1, 2) for p in glob.calls)  # only after hybrid successes
    (log,) = tmp_path.glob("split-classes-*.jsonl")
    entries = [json.loads(line) for line in log.read_text().splitlines()]
    failed = {e["key"][2] for e in entries if e["class"] == "hybrid_failed"}
    assert failed and all(_outcome(seed) in (0, 3) for seed in failed) and all(
        e["global"] is None for e in entries if e["class"] == "hybrid_failed")
    hyb2, glob2 = _ScriptedHybrid(), _ScriptedGlobal()
    problems, _ = build_split("g", counts, 0, glob2, definition="global_only", hybrid_expert=hyb2,
                              max_attempts=60, work_dir=tmp_path, progress=False)
    assert not {s for b in hyb2.batches for s in b} & {e["key"][2] for e in entries}
    completed = {p.seed for p in glob2.calls} & failed
    assert completed
    latest = {e["key"][2]: e for e in map(json.loads, log.read_text().splitlines())}
    for seed in completed:
        assert latest[seed]["class"] in ("global_only", "neither") and latest[seed]["hybrid"] == "scripted miss"
    fresh, _ = build_split("g", counts, 0, _ScriptedGlobal(), definition="global_only",
                           hybrid_expert=_ScriptedHybrid(), max_attempts=60, work_dir=tmp_path / "fresh",
                           progress=False)
    assert problems == fresh


def test_paper_split_stops_at_the_first_exhausted_slot(fake_sampler, tmp_path):
    """A slot without a match in max_attempts stops the build at once (one batch here), reporting the class's
    observed fraction; the classified problems stay in the log."""
    hyb = _NeverHybrid()
    with pytest.raises(RuntimeError, match=r"split 'x': slot \('tabletop', 'task_oriented', 0\) found no "
                                           r"both problem in 2 attempts, build stopped \(1 of 30 slots.*"
                                           r"both among the classified problems: tabletop/task_oriented 0/1$"):
        build_split("x", {"tabletop": 30}, 0, _ScriptedGlobal(), definition="both", hybrid_expert=hyb,
                    max_attempts=2, batch_size=1, work_dir=tmp_path, progress=False)
    first, second = _stream("task_oriented", 0, 2)
    assert _unsampled(second) and hyb.batches == [[first]]  # the unsampled second attempt exhausts the slot
    assert sum(1 for _ in open(next(tmp_path.glob("split-classes-*.jsonl")))) == 2


class _NeverHybrid(_ScriptedHybrid):
    def solve_batch(self, problems, seeds):
        self.batches.append([p.seed for p in problems])
        return [_Result(False, "scripted miss") for _ in problems]


def test_revise_goal(mini):
    """Tabletop: the 5 cm cube moves to FK(q) with its orientation; cubby: the pocket is kept while the new goal
    lies in it (checked in the pocket's frame with scipy) and the demo is rejected once it leaves it."""
    tab = next(p for p in mini if p.scene_type == "tabletop" and p.problem_type == "task_oriented")
    q = tab.q_goal + SHIFT
    revised = revise_goal(tab, q)
    pose = fk(torch.as_tensor(q)).numpy()
    np.testing.assert_allclose(revised.goal_pose, pose, atol=1e-12)
    np.testing.assert_array_equal(revised.q_goal, q)
    cube = revised.target_volume
    np.testing.assert_allclose(cube.center, pose[:3, 3], atol=1e-12)
    np.testing.assert_allclose(cube.dims, [0.05] * 3)
    np.testing.assert_allclose(Rotation.from_quat(np.roll(cube.quat, -1)).as_matrix(), pose[:3, :3], atol=1e-9)
    assert revised.info["hindsight"]["position_shift"] == pytest.approx(
        np.linalg.norm(pose[:3, 3] - tab.goal_pose[:3, 3]), abs=1e-12)
    assert revised.info["hindsight"]["orientation_shift_deg"] > 0
    for field in ("scene_type", "problem_type", "seed", "scene"):
        assert getattr(revised, field) == getattr(tab, field)
    assert _same(revised.obstacles, tab.obstacles) and _same(revised.negative_volumes, tab.negative_volumes)
    np.testing.assert_array_equal(revised.q_start, tab.q_start)

    cub = next(p for p in mini if p.scene_type == "cubby" and p.problem_type == "task_oriented")
    pocket = cub.target_volume

    def inside(q):
        p = fk(torch.as_tensor(q)).numpy()[:3, 3]
        local = Rotation.from_quat(np.roll(pocket.quat, -1)).inv().apply(p - pocket.center)
        return bool((np.abs(local) <= pocket.dims / 2).all())

    near, far = cub.q_goal + 0.01, cub.q_goal + np.array([0.6, -0.4, 0.0, 0.5, 0.0, 0.0, 0.0])
    assert inside(near) and not inside(far)
    kept = revise_goal(cub, near)
    assert _same(kept.target_volume, pocket) and _same(kept.negative_volumes, cub.negative_volumes)
    assert revise_goal(cub, far) is None
    with pytest.raises(ValueError, match="q_reached must be a finite"):
        revise_goal(cub, [0.0] * 6)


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


def test_versions_only_go_up(mini, tmp_path):
    write_split("s", mini[:2], {"num_problems": 2}, version=1, root=tmp_path)
    write_split("s", mini[:2], {"num_problems": 2}, version=1, root=tmp_path)  # same problems: allowed
    with pytest.raises(ValueError, match=r"split 's' version 1 is registered .* needs a higher version than 1"):
        write_split("s", mini[2:4], {"num_problems": 2}, version=1, root=tmp_path)
    assert load_split("s", root=tmp_path) == mini[:2]
    write_split("s", mini[2:4], {"num_problems": 2}, version=2, root=tmp_path)
    with pytest.raises(ValueError, match="needs a higher version"):  # before any planning
        make_split("s", {"tabletop": 1}, 0, _Refuse(), version=1, root=tmp_path)


def test_cli_make_split_passes_the_definition(monkeypatch):
    seen = {}

    def fake(*args, **kwargs):
        seen.update(args=args, **kwargs)
        raise SystemExit(7)

    monkeypatch.setattr(split_build_module, "make_split", fake)
    with pytest.raises(SystemExit) as exc:
        cli_main(["make-split", "both_solvable_mini", "--definition", "both", "--hybrid-time-limit", "2",
                  "--batch-size", "4", "--no-progress"])
    assert exc.value.code == 7
    assert seen["definition"] == "both" and seen["hybrid_expert"] == {"planner": "rrtconnect",
                                                                               "time_limit": 2.0}
    assert seen["batch_size"] == 4 and seen["version"] is None and seen["max_attempts"] is None
    assert seen["args"][2] is None  # the seed: the recipe's
    with pytest.raises(SystemExit) as exc:
        cli_main(["make-split", "x", "--definition", "nope"])
    assert exc.value.code == 2


def test_real_experts_both_solvable_slot(tmp_path):
    """The real experts on one tabletop slot: the stored problem is the slot's first sampled problem, its goal
    revised to the end of a hybrid demo that the global expert (planning to that configuration) solves."""
    problems, record = build_split("t", {"tabletop": 1}, 0, definition="both", batch_size=1,
                                   max_attempts=3, work_dir=tmp_path, progress=False)
    (p,) = problems
    seeds = _stream("task_oriented", 0, record["build"]["attempts"])
    assert p.seed == seeds[-1]
    sampled = sample_problem("tabletop", "task_oriented", p.seed)
    np.testing.assert_array_equal(p.q_start, sampled.q_start)
    np.testing.assert_allclose(p.goal_pose, fk(torch.as_tensor(p.q_goal)).numpy(), atol=1e-12)
    assert p.info["hindsight"]["position_shift"] < 0.05  # the hybrid expert's miss bound
    result = GlobalExpert(**DEFAULT_EXPERT).plan(p, seed=p.seed)
    assert result is not None
    np.testing.assert_allclose(result.trajectory[-1], p.q_goal, atol=1e-9)
    assert record["hybrid_expert"]["time_limit"] == 5.0 and record["hybrid_expert"]["controller"]["dt"] == 0.005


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
