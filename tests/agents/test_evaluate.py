"""agents.evaluate: records and per-family / per-type counts, candidate feasibility against pybullet directly,
the dense privileged expert through a 50-anchor env, the JSON schema and Markdown, --save round trip re-verified
independently with BulletVerifier, CLI errors, and (when agents.planner exists) the planner regimes with a tiny
randomly initialised model."""
import json
from types import SimpleNamespace

import h5py
import numpy as np
import pytest
import torch

from agents.baselines import RandomAnchorAgent, StraightLineIKAgent
from agents.eval_report import save_h5, summarize_records, to_json, to_markdown
from agents.evaluate import build_agents, build_parser, evaluate, main, score_candidates, select_problems, split_problems
from agents.references import DenseHybridAgent, PointCloudOMPLAgent
from raft_gym.envs import PlanningVectorEnv
from raft_gym.geometry.clearance import min_clearance
from raft_gym.geometry.spline import interpolate
from raft_gym.problems import PlanningProblem, save_problems
from raft_gym.robot import fk, within_limits
from raft_gym.robot.spheres import self_collision
from raft_gym.scene.primitives import Cuboid, Cylinder
from raft_gym.sim import BulletVerifier

#: mini-split slots: tabletop task / neutral_goal, cubby neutral_start, merged_cubby task, dresser task
SUBSET = (0, 14, 25, 30, 40)


@pytest.fixture(scope="module")
def subset(tmp_path_factory):
    _, problems = split_problems("mini")
    chosen = [problems[i] for i in SUBSET]
    path = tmp_path_factory.mktemp("split") / "subset.json"
    save_problems(path, chosen)
    return path, chosen


class CandidateAgent(StraightLineIKAgent):
    """A stand-in with the planner's ``plan`` interface: per problem the straight segment (chosen) and two
    random perturbations of it; every candidate is logged for the independent check."""

    num_anchors = 6

    def __init__(self):
        super().__init__(num_anchors=6, seed=3)
        self.log = []

    def plan(self, obs):
        base = self.predict_action(obs).astype(np.float64)                       # (B, N, 7)
        noise = self.rng.normal(0, 0.4, (len(base), 2, *base.shape[1:]))
        noise[:, :, [0, -1]] = 0
        cands = np.concatenate([base[:, None], base[:, None] + noise], 1)        # (B, 3, N, 7)
        self.log.extend(cands)
        return [SimpleNamespace(anchors=c[0], candidates=c, chosen=0, timings={"filter": 0.001}) for c in cands]


def test_records_counts_and_clearance(subset):
    path, problems = subset
    records = evaluate({"straight": StraightLineIKAgent(), "random": RandomAnchorAgent(seed=1)}, path, num_envs=2,
                       verify="spheres", progress=False)
    assert [r["agent"] for r in records] == ["straight"] * 5 + ["random"] * 5
    assert [r["problem_index"] for r in records] == list(range(5)) * 2        # padding of the last batch dropped
    tables = summarize_records(records)
    for table in tables.values():
        overall = table.groups["overall"]["num_problems"]
        for field in ("scene_type", "problem_type"):
            parts = [g["num_problems"] for label, g in table.groups.items() if list(table.filters[label]) == [field]]
            assert sum(parts) == overall == 5
        combos = [g["num_problems"] for label, g in table.groups.items() if len(table.filters[label]) == 2]
        assert sum(combos) == 5
    for r in records:   # the scored trajectory is the spline of the pinned anchors; reward = true sphere d_min
        p = problems[r["problem_index"]]
        a = torch.as_tensor(r["arrays"]["anchors"])
        a[0] = torch.as_tensor(p.q_start)
        traj = interpolate(a, 50)
        np.testing.assert_allclose(r["arrays"]["trajectory"], traj.numpy(), atol=1e-6)
        d = float(min_clearance(traj[None].float(), p.primitives())[0])
        assert r["min_clearance"] == pytest.approx(d, abs=1e-5) and r["reward"] == pytest.approx(d, abs=1e-5)
        assert r["time"] >= 0 and "num_candidates" not in r
    md = to_markdown(records, "t")
    assert md.count("\n| straight |") == 3 and "merged_cubby (n)" in md and "neutral_start (n)" in md


@pytest.mark.parametrize("verify", ["spheres", "bullet"])
def test_candidate_feasibility_matches_direct_checks(subset, verify):
    path, problems = subset
    agent = CandidateAgent()
    records = evaluate({"cands": agent}, path, num_envs=5, verify=verify, progress=False)
    verifier = BulletVerifier()
    total = feasible = 0
    for r, cands in zip(records, agent.log):
        p = problems[r["problem_index"]]
        a = torch.as_tensor(cands)
        a[:, 0] = torch.as_tensor(p.q_start)
        traj = interpolate(a, 50)
        if verify == "bullet":
            verifier.set_scene(p.obstacles)
            ok = [not verifier.check_trajectory(t.numpy()).physical_violation for t in traj]
        else:
            ok = ((min_clearance(traj.float(), p.primitives()) >= 0) & ~self_collision(traj.float()).any(-1)
                  & within_limits(traj).all(-1)).tolist()
        assert r["num_candidates"] == 3 and r["num_feasible_candidates"] == sum(ok)
        assert r["chosen"] == 0 and r["chosen_feasible"] == ok[0]
        assert r["chosen_feasible"] == (not (r["collision"] or r["self_collision"] or r["joint_limit_violation"]))
        assert r["time_filter"] == 0.001
        total, feasible = total + 3, feasible + sum(ok)
    verifier.close()
    overall = summarize_records(records)["cands"].groups["overall"]
    assert overall["num_candidates"] == total and overall["feasibility_pct"] == pytest.approx(100 * feasible / total)


def test_score_candidates_rejects_bad_shapes(subset):
    p = subset[1][0]
    with pytest.raises(ValueError, match=r"\(M, N, 7\)"):
        score_candidates(np.zeros((8, 7)), p, "spheres")
    with pytest.raises(ValueError, match="NaN"):
        score_candidates(np.full((1, 8, 7), np.nan), p, "spheres")


def test_evaluate_rejects_bad_arguments(subset):
    with pytest.raises(ValueError, match="at least one agent"):
        evaluate({}, subset[0])
    with pytest.raises(ValueError, match="verify"):
        evaluate({"s": StraightLineIKAgent()}, subset[0], verify="meshes")
    with pytest.raises(ValueError, match="num_envs"):
        evaluate({"s": StraightLineIKAgent()}, subset[0], num_envs=0)
    with pytest.raises(ValueError, match="shape"):
        evaluate({"w": TruncatedAgent()}, subset[0], progress=False, num_problems=1)


def test_stride_selects_every_kth_problem_of_the_split(subset, capsys):
    """select_problems worked by hand; evaluate with a stride scores exactly those problems, each record
    keeping its index in the split; the CLI rejects a stride < 1."""
    assert select_problems(10, stride=3) == [0, 3, 6, 9]
    assert select_problems(10, 2, stride=3) == [0, 3]
    assert select_problems(4) == [0, 1, 2, 3]
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="stride must be an int >= 1"):
            select_problems(10, stride=bad)
    path, problems = subset
    records = evaluate({"s": StraightLineIKAgent()}, path, num_envs=2, verify="spheres", progress=False, stride=2)
    assert [r["problem_index"] for r in records] == [0, 2, 4]
    assert [r["scene_type"] for r in records] == [problems[i].scene_type for i in (0, 2, 4)]
    assert [p.seed for p in split_problems(path, stride=2)[1]] == [problems[i].seed for i in (0, 2, 4)]
    with pytest.raises(SystemExit):
        main(["--split", str(path), "--references", "none", "--stride", "0"])
    assert "--stride must be >= 1" in capsys.readouterr().err


class TruncatedAgent(StraightLineIKAgent):
    """Says 8 anchors, returns 5."""

    def predict_action(self, obs):
        return super().predict_action(obs)[:, :5]


def test_pointcloud_agent_actions_and_the_no_motion_plan(subset):
    path, problems = subset
    env = PlanningVectorEnv(2, split=path, verify="spheres")
    obs, _ = env.reset(seed=0)
    env.close()
    obs["goal_pose"][1, :3] = [2.5, 0.0, 0.5]                  # out of reach: no IK solution
    plans = PointCloudOMPLAgent(seed=0).plan(obs)
    assert not plans[1].found and "IK" in plans[1].reason
    np.testing.assert_array_equal(plans[1].anchors, np.repeat(obs["q_start"][1:2].astype(np.float64), 50, 0))
    assert plans[0].found and plans[0].anchors.shape == (50, 7) and plans[0].anchors.dtype == np.float64
    np.testing.assert_array_equal(plans[0].anchors[0], obs["q_start"][0].astype(np.float64))
    end = fk(torch.as_tensor(plans[0].anchors[-1])).numpy()
    assert np.linalg.norm(end[:3, 3] - obs["goal_pose"][0, :3]) < 1e-3
    assert plans[0].timings["total"] >= plans[0].timings["plan"] > 0


def test_hybrid_reference_plans_a_batch_and_keeps_its_dense_paths(subset):
    """DenseHybridAgent: one batched hybrid run per observation batch; a found plan is the expert's own verified
    50 waypoints (from q_start, ending at its reached pose within the 5 cm rule), a failure the no-motion plan;
    the CLI builds it from --references hybrid_expert."""
    path, problems = subset
    env = PlanningVectorEnv(2, split=path, verify="spheres")
    obs, _ = env.reset(seed=0)
    env.close()
    agent = DenseHybridAgent(seed=0, time_limit=5.0)
    plans = agent.plan(obs, problems[:2])
    assert len(plans) == 2 and any(p.found for p in plans)
    for b, p in enumerate(plans):
        assert p.anchors.shape == (50, 7) and p.timings["total"] > 0
        np.testing.assert_array_equal(p.anchors[0], obs["q_start"][b].astype(np.float64))
        if p.found:
            end = fk(torch.as_tensor(p.anchors[-1])).numpy()[:3, 3]
            assert np.linalg.norm(end - problems[b].goal_pose[:3, 3]) <= 0.05 + 1e-9
            assert within_limits(torch.as_tensor(p.anchors)).all()
        else:
            np.testing.assert_array_equal(p.anchors, np.repeat(obs["q_start"][b:b + 1].astype(np.float64), 50, 0))
    args = build_parser().parse_args(["--split", "mini", "--references", "hybrid_expert", "--hybrid-time-limit", "3"])
    (name, built), = build_agents(args).items()
    assert name == "hybrid_expert" and isinstance(built, DenseHybridAgent) and built.expert.time_limit == 3.0


def _obstacles(f, i):
    """Row i's obstacles rebuilt from the MπNets keys alone (all-zero quaternion = padding)."""
    out = [Cuboid(c, d, q) for c, d, q in zip(f["cuboid_centers"][i], f["cuboid_dims"][i],
                                             f["cuboid_quaternions"][i]) if np.any(q)]
    out += [Cylinder(c, r[0], h[0], q) for c, r, h, q in zip(f["cylinder_centers"][i], f["cylinder_radii"][i],
                                                         f["cylinder_heights"][i], f["cylinder_quaternions"][i])
            if np.any(q)]
    return out


def test_cli_expert_json_markdown_save_and_independent_reverification(subset, tmp_path, capsys):
    path, problems = subset
    out = tmp_path / "run"
    assert main(["--split", str(path), "--references", "expert", "--verify", "bullet", "--num-envs", "5",
                 "--json", str(out / "e.json"), "--markdown", str(out / "e.md"), "--save", str(out / "e.h5"),
                 "--png", str(out / "e.png"), "--quiet", "--seed", "0"]) == 0
    doc = json.loads((out / "e.json").read_text())
    assert doc["format"] == "raft_gym.evaluation" and doc["version"] == 1 and doc["num_problems"] == 5
    assert set(doc) == {"format", "version", "split", "split_file", "num_problems", "settings", "agents"}
    entry = doc["agents"]["expert"]
    assert entry["num_anchors"] == 50 and len(entry["records"]) == 5
    assert {"overall", "tabletop", "dresser", "task_oriented"} <= set(entry["table"]["groups"])
    rec = entry["records"][0]
    assert {"success", "collision", "min_clearance", "plan_found", "num_candidates", "time", "scene_type",
            "problem_type", "problem_index", "agent"} <= set(rec) and "arrays" not in rec
    assert sum(r["plan_found"] for r in entry["records"]) >= 4                 # the split's problems are solvable
    assert (out / "e.md").read_text() in capsys.readouterr().out
    assert (out / "e.png").stat().st_size > 1000

    with h5py.File(out / "e.h5", "r") as f:
        assert f.attrs["format"] == "raft_gym.evaluation_rows" and len(f["agent"]) == 5
        assert f["trajectory"].shape == (5, 50, 7) and f["anchors"].shape == (5, 50, 7)
        verifier = BulletVerifier()
        for i in range(5):
            problem = PlanningProblem.from_dict(json.loads(f["problem_json"][i]))
            assert problem == problems[int(f["problem_index"][i])]
            traj = f["trajectory"][i]
            np.testing.assert_array_equal(traj, f["anchors"][i])                # dense plan = its own anchors
            np.testing.assert_array_equal(traj[0], f["q_start"][i])
            verifier.set_scene(_obstacles(f, i))
            goal = f["goal_pose"][i]
            res = verifier.evaluate(traj, (goal[:3], goal[3:]), problem.target_volume, problem.negative_volumes)
            assert bool(res["success"]) == bool(f["metrics/success"][i]) == entry["records"][i]["success"]
            assert bool(res["collision"]) == bool(f["metrics/collision"][i])
            assert res["position_error"] == pytest.approx(f["metrics/position_error"][i], abs=1e-6)
            if f["metrics/plan_found"][i]:                                        # verified plans reach the goal
                assert res["success"] and res["position_error"] < 1e-3
        verifier.close()


def test_save_h5_straight_rows(subset, tmp_path):
    path, problems = subset
    records = evaluate({"straight": StraightLineIKAgent()}, path, num_envs=5, verify="bullet", progress=False)
    file = save_h5(tmp_path / "s.h5", records, problems)
    with h5py.File(file, "r") as f:
        assert f["anchors"].shape == (5, 8, 7) and list(f["num_anchors"]) == [8] * 5
        verifier = BulletVerifier()
        for i, r in enumerate(records):
            np.testing.assert_allclose(interpolate(torch.as_tensor(f["anchors"][i]), 50).numpy(), f["trajectory"][i],
                                       atol=1e-6)
            verifier.set_scene(_obstacles(f, i))
            goal = f["goal_pose"][i]
            p = problems[r["problem_index"]]
            res = verifier.evaluate(f["trajectory"][i], (goal[:3], goal[3:]), p.target_volume, p.negative_volumes)
            assert bool(res["success"]) == bool(f["metrics/success"][i]) == r["success"]
            assert f["metrics/min_clearance"][i] == pytest.approx(r["min_clearance"])
        verifier.close()
    doc = to_json(records, "subset", path, {"seed": 0})
    assert json.loads(json.dumps(doc))["agents"]["straight"]["num_anchors"] == 8


def test_cli_errors(subset, capsys):
    for argv, message in ((["--references", "none"], "nothing to evaluate"),
                          (["--references", "rrt"], "unknown"),
                          (["--regimes", "2x2", "--references", "none"], "not of the form 1xS or KxS"),
                          (["--regimes", "Kx0", "--references", "none"], "not of the form 1xS or KxS"),
                          (["--split", "no_such_split"], "unknown split"),
                          (["--num-envs", "0"], "must be >= 1"),
                          (["--euler-steps", "2,0", "--references", "none"], "--euler-steps"),
                          (["--euler-steps", "4,4", "--references", "none"], "distinct")):
        with pytest.raises(SystemExit):
            main(argv)
        assert message in capsys.readouterr().err


def test_cloud_options_reach_every_planner_and_bad_values_are_one_line(subset, tmp_path, capsys):
    from agents.models.anchor_flow import AnchorFlowModel
    from helpers import planner_config, save_model

    ckpt = save_model(tmp_path / "tiny.pt", AnchorFlowModel(planner_config(6)))
    parser = build_parser()
    agents = build_agents(parser.parse_args(["--checkpoint", str(ckpt), "--regimes", "1x1,Kx5", "--euler-steps",
                                             "2,4", "--cloud-margin", "0.02", "--references", "none"]))
    assert len(agents) == 4 and {a.config.margin for a in agents.values()} == {0.02}
    default, = build_agents(parser.parse_args(["--checkpoint", str(ckpt), "--regimes", "1x1",
                                               "--references", "none"])).values()
    assert default.config.margin == 0.005 and default.config.endpoint_radius == 0.3
    for text, radius in (("0.5", 0.5), ("none", None), ("None", None)):
        agent, = build_agents(parser.parse_args(["--checkpoint", str(ckpt), "--regimes", "1x1", "--references",
                                                 "none", "--endpoint-radius", text])).values()
        assert agent.config.endpoint_radius == radius
    for argv, message in ((["--checkpoint", str(ckpt), "--cloud-margin", "-0.01"], "--cloud-margin"),
                          (["--checkpoint", str(ckpt), "--cloud-margin", "nan"], "--cloud-margin"),
                          (["--checkpoint", str(ckpt), "--endpoint-radius", "0"], "--endpoint-radius"),
                          (["--checkpoint", str(ckpt), "--endpoint-radius", "wide"], "--endpoint-radius")):
        with pytest.raises(SystemExit):
            main(argv)
        assert message in capsys.readouterr().err


def test_planner_regimes_with_a_tiny_random_model(subset, tmp_path):
    """The four regimes of a randomly initialised tiny model from a checkpoint file, through the CLI; the
    regimes' candidate counts follow their goals × samples, and every candidate is scored against the true
    scene (results need not be good)."""
    from agents.models.anchor_flow import AnchorFlowModel
    from helpers import planner_config, save_model

    model = AnchorFlowModel(planner_config(6), generator=torch.Generator().manual_seed(0))
    ckpt = save_model(tmp_path / "tiny.pt", model)
    path, problems = subset
    out = tmp_path / "p.json"
    assert main(["--checkpoint", str(ckpt), "--split", str(path), "--num-problems", "3", "--references", "none",
                 "--verify", "spheres", "--num-envs", "3", "--json", str(out), "--save", str(tmp_path / "p.h5"),
                 "--quiet"]) == 0
    doc = json.loads(out.read_text())
    assert list(doc["agents"]) == [f"neurraft_{r}" for r in ("1x1", "Kx1", "1x5", "Kx5")]
    counts = {}
    for name, entry in doc["agents"].items():
        assert entry["num_anchors"] == 6 and len(entry["records"]) == 3
        counts[name] = [r["num_candidates"] for r in entry["records"]]
        for r in entry["records"]:
            assert 0 <= r["num_feasible_candidates"] <= r["num_candidates"]
            assert r["chosen_feasible"] == (not (r["collision"] or r["self_collision"] or r["joint_limit_violation"]))
            assert {"time_ik", "time_encoder", "time_flow", "time_spline", "time_filter"} <= set(r)
        table = entry["table"]["groups"]["overall"]
        assert table["num_candidates"] == sum(counts[name])
    assert counts["neurraft_1x1"] == [1, 1, 1] and counts["neurraft_1x5"] == [5, 5, 5]
    assert all(k >= 1 for k in counts["neurraft_Kx1"])
    assert [5 * k for k in counts["neurraft_Kx1"]] == counts["neurraft_Kx5"]     # same IK goals, 5 samples each
    with h5py.File(tmp_path / "p.h5", "r") as f:
        assert f["anchors"].shape == (12, 6, 7) and f["trajectory"].shape == (12, 50, 7)
    skip = tmp_path / "skip.json"   # --candidates skip: the same plans and outcomes, no candidate scores
    assert main(["--checkpoint", str(ckpt), "--split", str(path), "--num-problems", "3", "--references", "none",
                 "--verify", "spheres", "--num-envs", "3", "--regimes", "Kx5", "--candidates", "skip", "--json",
                 str(skip), "--quiet"]) == 0
    skipped = json.loads(skip.read_text())
    assert skipped["settings"]["candidates"] == "skip"
    for checked, r in zip(doc["agents"]["neurraft_Kx5"]["records"], skipped["agents"]["neurraft_Kx5"]["records"]):
        assert "num_candidates" not in r and "chosen" not in r
        assert {k: v for k, v in checked.items() if k in r and not k.startswith("time")} == \
            {k: v for k, v in r.items() if not k.startswith("time")}
    assert skipped["agents"]["neurraft_Kx5"]["table"]["groups"]["overall"]["num_candidates"] == 3
    other = tmp_path / "other.json"   # any S samples a goal: 1x3, Kx2
    assert main(["--checkpoint", str(ckpt), "--split", str(path), "--num-problems", "3", "--references", "none",
                 "--verify", "spheres", "--num-envs", "3", "--regimes", "1x3,Kx2", "--json", str(other),
                 "--quiet"]) == 0
    agents = json.loads(other.read_text())["agents"]
    assert [r["num_candidates"] for r in agents["neurraft_1x3"]["records"]] == [3, 3, 3]
    assert [r["num_candidates"] for r in agents["neurraft_Kx2"]["records"]] == [2 * k for k in counts["neurraft_Kx1"]]


def test_euler_steps_axis(subset, tmp_path):
    """--euler-steps 2,3: the paper's 2 keep the plain names, 3 steps get _e3; the chains differ."""
    from agents.models.anchor_flow import AnchorFlowModel
    from helpers import planner_config, save_model

    model = AnchorFlowModel(planner_config(6), generator=torch.Generator().manual_seed(0))
    for p in model.parameters():   # a fresh DiT init predicts 0 whatever the steps: give it weights
        torch.nn.init.normal_(p, std=0.05, generator=torch.Generator().manual_seed(p.numel()))
    ckpt = save_model(tmp_path / "tiny.pt", model)
    path, _ = subset
    out = tmp_path / "e.json"
    assert main(["--checkpoint", str(ckpt), "--split", str(path), "--num-problems", "2", "--references", "none",
                 "--verify", "spheres", "--regimes", "1x1", "--euler-steps", "2,3", "--candidates", "skip",
                 "--json", str(out), "--save", str(tmp_path / "e.h5"), "--quiet"]) == 0
    assert list(json.loads(out.read_text())["agents"]) == ["neurraft_1x1", "neurraft_1x1_e3"]
    with h5py.File(tmp_path / "e.h5", "r") as f:
        anchors = f["anchors"][:]
    assert anchors.shape == (4, 6, 7) and not np.allclose(anchors[:2], anchors[2:])


def test_a_plan_without_ik_goal_counts_as_one_infeasible_candidate():
    """Its candidates are q_start loops that would score as feasible: they must not inflate feasibility."""
    from types import SimpleNamespace

    from agents.evaluate import _plan_fields

    loops = np.zeros((10, 8, 7))
    plan = SimpleNamespace(candidates=loops, chosen=0, feasible=np.ones(10, bool), ik_found=False,
                           timings={"total": 0.01})
    out = _plan_fields(plan, None, False, "spheres", None, "cpu", 50)
    assert out["num_candidates"] == 1 and out["num_feasible_candidates"] == 0 and out["plan_found"] is False


def test_unusable_file_arguments_are_one_line_errors(subset, tmp_path, capsys):
    """A checkpoint that is not one (text, truncated, another kind of file, a directory, a missing file), a split
    that is not a problems file, an output path that cannot be written: exit status 2, one line naming the file,
    no traceback, before any evaluation starts."""
    import torch

    from agents.models.anchor_flow import AnchorFlowModel
    from helpers import planner_config, save_model

    good = save_model(tmp_path / "good.pt", AnchorFlowModel(planner_config(6)))
    notes = tmp_path / "notes.txt"
    notes.write_text("my notes\n")
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[:1000])
    tensor = tmp_path / "tensor.pt"
    torch.save(torch.zeros(3), tensor)
    split = str(subset[0])
    cases = [(["--checkpoint", str(notes)], "notes.txt: not a checkpoint: not a torch.save file"),
             (["--checkpoint", str(truncated)], "truncated.pt: not a readable weights-only checkpoint"),
             (["--checkpoint", str(tensor)], "tensor.pt: not a raft_gym.checkpoint file"),
             (["--checkpoint", str(tmp_path)], "is a directory, not a checkpoint file"),
             (["--checkpoint", str(tmp_path / "absent.pt")], "absent.pt: no such checkpoint file"),
             (["--split", str(notes)], "notes.txt: not a readable problems file"),
             (["--split", str(tmp_path)], "is a directory, not a problems file"),
             (["--json", str(tmp_path)], f"--json {tmp_path}: is a directory"),
             (["--save", str(notes / "rows.h5")], f"{notes} is a file, not a directory")]
    for argv, message in cases:
        argv = ["--split", split, "--references", "none", "--checkpoint", str(good), "--quiet", *argv]
        with pytest.raises(SystemExit) as exit_:
            main(argv)
        err = capsys.readouterr().err.strip().splitlines()
        assert exit_.value.code == 2, argv
        assert len(err) == 1 and err[0].startswith("raft-gym evaluate: error: ") and message in err[0], (argv, err)


def test_the_console_script_reports_a_text_checkpoint_in_one_line(tmp_path):
    import subprocess
    import sys

    notes = tmp_path / "notes.txt"
    notes.write_text("my notes\n")
    run = subprocess.run([sys.executable, "-m", "agents.cli", "evaluate", "--checkpoint", str(notes), "--references",
                          "none"], capture_output=True, text=True, timeout=120)
    assert run.returncode == 2 and "Traceback" not in run.stderr
    assert run.stderr.strip().splitlines()[-1] == (f"raft-gym evaluate: error: {notes}: not a checkpoint: not a "
                                                   f"torch.save file (it starts with b'my n'; checkpoints are zip "
                                                   f"archives)")


def test_problems_in_other_formats_evaluate_with_every_problem_read(subset, tmp_path, capsys):
    """`--problems FILE` (= `--split FILE`) reads robometrics YAML by content; every problem is evaluated. A
    problems file whose problem breaks the env's checks ends in one line, before any evaluation."""
    from raft_gym.formats import write_problem_file

    path, problems = subset
    yaml_file = write_problem_file(tmp_path / "problems.txt", problems, "robometrics")
    out = tmp_path / "e.json"
    assert main(["--problems", str(yaml_file), "--references", "expert", "--verify", "spheres", "--num-envs", "3",
                 "--json", str(out), "--quiet"]) == 0
    records = json.loads(out.read_text())["agents"]["expert"]["records"]
    assert [r["problem_index"] for r in records] == list(range(len(problems)))
    bad = problems[0].to_dict()
    bad["q_start"][0] = 3.5  # outside the joint limits
    save_problems(tmp_path / "bad.json", [PlanningProblem.from_dict(bad)])
    with pytest.raises(SystemExit) as e:
        main(["--problems", str(tmp_path / "bad.json"), "--references", "expert"])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1 and "lies outside the joint limits" in err[0]
