"""Frozen splits, building side: build, write and resume; the classified definitions with scripted experts
(hindsight goal revision, work logs shared between builds), versions, the make-split command and one slot
with the real experts."""
import json

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

import raft_gym.data.split_build as split_build_module
import raft_gym.data.split_classified as split_classified_module
import raft_gym.data.split_global as split_global_module
from raft_gym.cli import main as cli_main
from raft_gym.data.classify import DEFAULT_EXPERT, revise_goal
from raft_gym.data.split_build import build_split, make_split
from raft_gym.data.splits import available_splits, load_split, split_info, write_split
from raft_gym.experts.global_expert import GlobalExpert
from raft_gym.problems import PROBLEM_TYPES, PlanningProblem, sample_problem
from raft_gym.robot import fk
from raft_gym.scene.scenes import SCENE_TYPES, primitive_to_dict


@pytest.fixture(scope="module")
def mini():
    return load_split("mini")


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


def test_the_committed_class_log_of_a_build_in_progress_still_resumes(tmp_path):
    """splits_work/*.jsonl.gz (a paper-split build carried between sessions) is named for the default experts'
    settings and today's rule: a change of either would silently orphan it, so it fails here instead (rebuild or
    drop the snapshot deliberately). Every line is a classified problem, each key once."""
    import gzip
    import json
    from pathlib import Path

    from raft_gym.data.classify import DEFAULT_EXPERT, DEFAULT_HYBRID_EXPERT, global_settings, hybrid_settings
    from raft_gym.data.split_work import work_log_path

    snapshots = sorted((Path(__file__).resolve().parents[2] / "splits_work").glob("split-classes-*.jsonl.gz"))
    if not snapshots:
        pytest.skip("no split build in progress is committed")
    expected = work_log_path(tmp_path, "classes", [global_settings(dict(DEFAULT_EXPERT)),
                                                   hybrid_settings(DEFAULT_HYBRID_EXPERT)]).name
    for snapshot in snapshots:
        assert snapshot.name == expected + ".gz"
        rows = [json.loads(line) for line in gzip.decompress(snapshot.read_bytes()).decode().splitlines() if line]
        assert rows and all({"key", "class", "seconds", "sha256"} <= set(r) for r in rows)
        assert len({tuple(r["key"]) for r in rows}) == len(rows)
