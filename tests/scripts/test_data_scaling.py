"""scripts/data_scaling.py end to end at a tiny scale (a tiny model on 6 synthetic compact demos, sizes 3 and all,
budgets of 4 and 8 samples, 2 validation problems of another demo set, and a variant recipe without L_KIN at
another batch size): every step's outputs, nested subsets, statistics that are those of the per-problem records,
a resumed study that does no work, a leaking validation set refused, one-line errors; the shipped plan."""
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from agents.eval_stats import bootstrap_rate, compare_runs
from raft_gym.data.compact_write import DemoRow, write_compact_shard
from raft_gym.formats import read_problem_file

from demo_data import demo_problem, smooth_path  # tests/ is on the path (its conftest.py lives there)

ROOT = Path(__file__).resolve().parents[2]
TINY = {"preset": "cpu_small", "d_model": 16, "num_layers": 2, "num_heads": 2, "ffn_dim": 32, "feature_dim": 16,
        "num_robot_points": 24, "num_obstacle_points": 40, "sa1_centroids": 12, "sa1_neighbours": 6, "sa1_mlp": [8],
        "sa2_centroids": 6, "sa2_neighbours": 6, "sa2_mlp": [8], "global_mlp": [16], "head_mlp": [], "num_anchors": 6}


def demo_set(d: Path, scenes: list[tuple[str, int]], rng) -> list:
    """One compact shard of synthetic rows in ``d``; returns their problems."""
    d.mkdir(parents=True, exist_ok=True)
    rows = []
    for j, (scene, seed) in enumerate(scenes):
        p = demo_problem(scene, seed, rng)
        rows.append(DemoRow(j, 0, p, smooth_path(p.q_start, p.q_goal, rng), None, 0.1))
    write_compact_shard(d / "shard_00000.npz", rows, {})
    return [r.problem for r in rows]


def write_plan(d: Path, **changes) -> Path:
    recipe = {"extends": str(ROOT / "configs/pretrain/cpu_small.yaml"), "model": TINY, "batch_size": 2,
              "warmup_steps": 1, "log_every": 1, "checkpoint_every": 2}
    (d / "recipe.yaml").write_text(json.dumps(recipe))
    (d / "kin_off.yaml").write_text(json.dumps({"extends": "recipe.yaml", "use_kin": False, "batch_size": 1}))
    plan = {"recipe": "recipe.yaml", "data": [str(d / "train")], "sizes": [3, "all"], "samples": [4, 8], "seed": 1,
            "validation": {"data": str(d / "val"), "num_problems": 2}, "variants": {"kin_off": "kin_off.yaml"},
            **changes}
    (d / "plan.yaml").write_text(json.dumps(plan))
    return d / "plan.yaml"


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    d = tmp_path_factory.mktemp("scaling")
    rng = np.random.default_rng(0)
    train = demo_set(d / "train", [("tabletop", 1), ("cubby", 2), ("tabletop", 3), ("dresser", 4), ("cubby", 5),
                                   ("tabletop", 6)], rng)
    val = demo_set(d / "val", [("tabletop", 11), ("cubby", 12), ("dresser", 13)], rng)
    return d, train, val


def args(world, *extra) -> list[str]:
    d = world[0]
    return ["--plan", str(write_plan(d)), "--out", str(d / "out"), "--figure", str(d / "out" / "scaling.png"), *extra]


@pytest.fixture(scope="module")
def study(script, world):
    return script.main(["all", *args(world)])


def test_every_step_writes_its_outputs(world, study):
    d, _, val = world
    out = d / "out"
    assert read_problem_file(out / "validation_problems.json") == val[:2]
    for size, demos in ((3, 3), ("all", 6)):
        for samples, steps in ((4, 2), (8, 4)):
            for tag, batch in ((f"n{size}_s{samples}", 2), (f"kin_off-n{size}_s{samples}", 1)):
                run = out / "runs" / tag
                timing = json.loads((run / "timing.json").read_text())
                assert [(t["from_step"], t["to_step"], t["num_demos"]) for t in timing] == [(0, steps * 2 // batch,
                                                                                             demos)]
                assert timing[0]["cpu_s"] > 0 and (run / "last.pt").exists()
                assert (out / "eval" / f"{tag}.json").exists()
    assert yaml_config(out / "runs" / "kin_off-n3_s4")["use_kin"] is False
    assert yaml_config(out / "runs" / "n3_s4")["use_kin"] is True
    assert (out / "stats.md").exists() and (out / "scaling.png").stat().st_size > 10_000
    assert study["stats"]["points"]["n3_s4"]["demos"] == 3 and study["stats"]["points"]["nall_s4"]["demos"] == 6


def yaml_config(run: Path) -> dict:
    return yaml.safe_load((run / "config.yaml").read_text())


def success(path: Path, regime: str) -> np.ndarray:
    recs = sorted(json.loads(path.read_text())["agents"][f"neurraft_{regime}"]["records"],
                  key=lambda r: r["problem_index"])
    return np.array([[r["success"] for r in recs]], float)


def test_stats_are_those_of_the_per_problem_records(world, study):
    out = world[0] / "out"
    points = json.loads((out / "stats.json").read_text())["points"]
    for regime in ("1x1", "Kx5"):
        big, small = success(out / "eval" / "nall_s8.json", regime), success(out / "eval" / "n3_s8.json", regime)
        entry = points["nall_s8"][regime]
        assert entry["success"] == list(bootstrap_rate(big))
        assert json.loads(json.dumps(compare_runs(big, small))) == entry["vs_fewer_demos"]
        assert entry["vs_fewer_samples"] == json.loads(json.dumps(compare_runs(
            big, success(out / "eval" / "nall_s4.json", regime))))
        assert "vs_fewer_samples" not in points["n3_s4"][regime] and "vs_fewer_demos" not in points["n3_s4"][regime]
        variant = success(out / "eval" / "kin_off-nall_s8.json", regime)
        assert points["kin_off-nall_s8"][regime] == json.loads(json.dumps({
            "success": list(bootstrap_rate(variant)), "vs_base": compare_runs(variant, big)}))
    assert points["kin_off-n3_s8"]["variant"] == "kin_off" and points["n3_s8"]["variant"] is None
    assert "| kin_off | 6 | 8 |" in (out / "stats.md").read_text()
    assert points["nall_s8"]["epochs"] == pytest.approx(8 / 6)


def test_a_finished_study_does_no_work_again(script, world, study):
    out = world[0] / "out"
    stamps = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.suffix in (".pt", ".json") and p.parent.name != "out"}
    script.main(["train", *args(world)])
    script.main(["eval", *args(world)])
    assert stamps == {p: p.stat().st_mtime_ns for p in stamps}


def test_a_study_archived_as_timing_and_outcomes_files_is_reused(script, world, study, tmp_path):
    """What a study commits (each point's timing.json and eval/<tag>.outcomes.json, a few KB) is all a fresh --out
    needs: no training, no evaluation, the same statistics."""
    d, out = world[0], world[0] / "out"
    fresh = tmp_path / "fresh"
    kept = [*out.glob("runs/*/timing.json"), *out.glob("eval/*.outcomes.json"), out / "validation_problems.json"]
    assert len(kept) == 2 * 8 + 1 and all(p.stat().st_size < 20_000 for p in kept if "eval" in p.parts)
    for p in kept:
        (fresh / p.relative_to(out)).parent.mkdir(parents=True, exist_ok=True)
        (fresh / p.relative_to(out)).write_bytes(p.read_bytes())
    again = script.main(["all", "--plan", str(d / "plan.yaml"), "--out", str(fresh), "--figure", str(fresh / "f.png")])
    assert json.loads(json.dumps(again["stats"])) == json.loads(json.dumps(study["stats"]))
    assert not list(fresh.glob("runs/*/last.pt")) and not list(fresh.glob("eval/*[0-9].json"))


def test_stats_and_plot_cover_the_finished_points_and_list_the_rest(script, world, study, tmp_path):
    """A study part-way through (some points archived): stats and plot of those, the others pending; the paired
    comparisons only between finished points; none finished is one line."""
    d, out = world[0], world[0] / "out"
    part = tmp_path / "part"
    keep = ("n3_s4", "n3_s8", "nall_s8")
    for tag in keep:
        for p in (out / "runs" / tag / "timing.json", out / "eval" / f"{tag}.outcomes.json"):
            (part / p.relative_to(out)).parent.mkdir(parents=True, exist_ok=True)
            (part / p.relative_to(out)).write_bytes(p.read_bytes())
    argv = ["--plan", str(d / "plan.yaml"), "--out", str(part), "--figure", str(part / "f.png")]
    stats = script.main(["stats", *argv])["stats"]
    assert sorted(stats["points"]) == sorted(keep) and len(stats["pending"]) == 8 - len(keep)
    for regime in ("1x1", "Kx5"):
        assert stats["points"]["nall_s8"][regime]["vs_fewer_demos"] == study["stats"]["points"]["nall_s8"][regime][
            "vs_fewer_demos"] and "vs_fewer_samples" not in stats["points"]["nall_s8"][regime]
    assert "Not yet trained and evaluated (5): nall_s4," in (part / "stats.md").read_text()
    assert script.main(["plot", *argv])["plot"].stat().st_size > 10_000
    empty = tmp_path / "empty"
    message = one_line_error(script, ["stats", "--plan", str(d / "plan.yaml"), "--out", str(empty)])
    assert "no point of the plan is trained and evaluated" in message


def one_line_error(script, argv) -> str:
    with pytest.raises(SystemExit) as e:
        script.main(argv)
    message = str(e.value.code)
    assert message.startswith("data_scaling: error: ") and "\n" not in message
    return message


def test_a_leaking_validation_set_and_bad_plans_are_one_line(script, world, study, tmp_path):
    d = world[0]
    leaky = ["--plan", str(write_plan(d, validation={"data": str(d / "train"), "num_problems": 2})),
             "--out", str(tmp_path / "o")]
    assert "validation problems vs training data" in one_line_error(script, ["validation", *leaky])
    assert not (tmp_path / "o" / "validation_problems.json").exists()
    for changes, words in (({"sizes": [4, 3]}, "'sizes' must be increasing"), ({"samples": [1]}, "below one batch"),
                           ({"seed": -1}, "'seed'"), ({"extra": 1}, "needs exactly the keys"),
                           ({"variants": {"Big": "recipe.yaml"}}, "'variants' must map"),
                           ({"variants": {"big": "none.yaml"}}, "none.yaml does not exist")):
        plan = ["--plan", str(write_plan(d, **changes)), "--out", str(tmp_path / "o")]
        assert words in one_line_error(script, ["train", *plan]), changes
    write_plan(d)
    assert "invalid choice: 'fly'" in one_line_error(script, ["fly", *args(world)])
    assert "does not exist: run the validation step first" in one_line_error(
        script, ["eval", "--plan", str(d / "plan.yaml"), "--out", str(tmp_path / "fresh")])


def test_the_shipped_plan(script):
    plan = script.load_plan(ROOT / script.PLAN)
    assert plan.batch_size == 64 and plan.sizes == [1000, 4000, 16000, 64000, "all"]
    assert [plan.steps(s) for s in plan.samples] == [2500, 10000, 40000] and plan.validation["num_problems"] >= 300


@pytest.mark.parametrize("plan", ["configs/pretrain/scaling/models.yaml", "configs/pretrain/ablations/cpu_small/plan.yaml"])
def test_the_shipped_variant_plans(script, plan):
    from agents.train.pretrain import load_config

    plan = script.load_plan(ROOT / plan)
    assert plan.variants and all(plan.batch_sizes[v] == 64 for v in (None, *plan.variants))
    configs = {v: {k: x for k, x in load_config(plan.recipe_of(v)).to_dict().items() if k != "run_dir"}
               for v in (None, *plan.variants)}
    assert all(configs[v] != configs[None] for v in plan.variants)   # each variant changes the recipe
    assert [p.tag for p in plan.points()][:1] == [f"n{plan.sizes[0]}_s{plan.samples[0]}"]
