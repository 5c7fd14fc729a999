"""``raft-gym demo``: a checkpoint plans split problems; table, JSON, PNG and TensorBoard scalars are written."""
import json

import pytest
import torch
from PIL import Image
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from agents.cli import main as cli_main
from agents.models.anchor_flow import AnchorFlowModel
from helpers import planner_config, save_model


def test_demo_writes_table_json_png_and_tensorboard(tmp_path, capsys):
    model = AnchorFlowModel(planner_config(6), generator=torch.Generator().manual_seed(0))
    ckpt = save_model(tmp_path / "tiny.pt", model)
    out = tmp_path / "demo"
    assert cli_main(["demo", "--checkpoint", str(ckpt), "--compare", str(ckpt), "--num-problems", "2",
                     "--regimes", "1x1,Kx1", "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "| pretrained_1x1 | 2 |" in printed and "| finetuned_Kx1 | 2 |" in printed
    assert (out / "results.md").read_text().startswith("# NeurRAFT demo")
    doc = json.loads((out / "metrics.json").read_text())
    assert list(doc["agents"]) == ["pretrained_1x1", "pretrained_Kx1", "finetuned_1x1", "finetuned_Kx1"]
    same = [[r["reward"] for r in doc["agents"][f"{label}_1x1"]["records"]] for label in ("pretrained", "finetuned")]
    assert same[0] == same[1]                        # one checkpoint twice: identical plans (seeded)
    assert all(len(a["records"]) == 2 for a in doc["agents"].values())
    width, height = Image.open(out / "trajectory.png").size
    assert width > 100 and height > 100
    for agent, entry in doc["agents"].items():
        events = EventAccumulator(str(out / "tensorboard" / agent))
        events.Reload()
        success = events.Scalars("charts/success_rate")[0].value
        assert abs(success - entry["table"]["groups"]["overall"]["success_pct"] / 100) < 1e-6
        assert {"charts/feasible_fraction", "charts/plan_time_s"} <= set(events.Tags()["scalars"])


def test_missing_checkpoint_is_a_clear_error(tmp_path, capsys):
    try:
        cli_main(["demo", "--checkpoint", str(tmp_path / "nope.pt")])
    except SystemExit as e:
        assert e.code == 2
    assert "nope.pt not found" in capsys.readouterr().err


def test_unusable_file_arguments_are_one_line_errors(tmp_path, capsys):
    notes = tmp_path / "notes.txt"
    notes.write_text("my notes\n")
    for argv, message in ((["--checkpoint", str(tmp_path)], "is a directory, not a checkpoint file"),
                          (["--checkpoint", str(notes), "--compare", "none"], "notes.txt: not a checkpoint"),
                          (["--out", str(notes)], f"--out {notes}: is a file, not a directory"),
                          (["--split", str(notes)], "notes.txt: not a readable problems file")):
        with pytest.raises(SystemExit) as exit_:
            cli_main(["demo", "--quiet", *argv])
        err = capsys.readouterr().err.strip().splitlines()
        assert exit_.value.code == 2 and len(err) == 1, (argv, err)
        assert err[0].startswith("raft-gym demo: error: ") and message in err[0], (argv, err)


def test_bundled_checkpoints_load_and_the_finetuned_one_names_its_base():
    import hashlib

    from agents.demo import BUNDLED_CHECKPOINT, BUNDLED_FINETUNED
    from agents.checkpoint import load_model

    pretrained, ckpt = load_model(BUNDLED_CHECKPOINT)
    finetuned, tuned = load_model(BUNDLED_FINETUNED)
    assert ckpt["kind"] == "pretrain" and tuned["kind"] == "finetune" and tuned["finetune"]["method"] == "dpo"
    assert tuned["finetune"]["base_sha256"] == hashlib.sha256(BUNDLED_CHECKPOINT.read_bytes()).hexdigest()
    assert BUNDLED_CHECKPOINT.stat().st_size < 5e6 and BUNDLED_FINETUNED.stat().st_size < 5e6
    assert pretrained.cfg.to_dict() == finetuned.cfg.to_dict()
    differs = [not torch.equal(a, b) for a, b in zip(pretrained.state_dict().values(), finetuned.state_dict().values())]
    assert any(differs)                              # fine-tuning moved the weights


def test_bundled_iterated_dpo_checkpoint_records_its_round():
    """cpu_small_dpo_r3.pt: the same network after two more DPO rounds; it records round three's pairs."""
    from agents.checkpoint import load_model
    from agents.demo import BUNDLED_CHECKPOINT, BUNDLED_FINETUNED

    path = BUNDLED_CHECKPOINT.parent / "cpu_small_dpo_r3.pt"
    model, ckpt = load_model(path)
    first, _ = load_model(BUNDLED_FINETUNED)
    assert ckpt["kind"] == "finetune" and ckpt["finetune"]["method"] == "dpo" and path.stat().st_size < 5e6
    settings = ckpt["finetune"]["prefs"]["settings"]
    assert (settings["data"], settings["offset"], settings["limit"], settings["num_steps"]) == (["demos/v1"], 18000,
                                                                                                 2000, 8)
    assert settings["checkpoint_sha256"] == ckpt["finetune"]["base_sha256"]
    assert model.cfg.to_dict() == first.cfg.to_dict()
    assert any(not torch.equal(a, b) for a, b in zip(model.state_dict().values(), first.state_dict().values()))


def test_bundled_fifth_round_records_its_four_pairs_a_context():
    """cpu_small_dpo_r5.pt: round five of the same DPO (four pairs a context, rows 22,000-23,999, 8-step pairs)."""
    from agents.checkpoint import load_model
    from agents.demo import BUNDLED_CHECKPOINT

    path = BUNDLED_CHECKPOINT.parent / "cpu_small_dpo_r5.pt"
    model, ckpt = load_model(path)
    third, _ = load_model(BUNDLED_CHECKPOINT.parent / "cpu_small_dpo_r3.pt")
    assert ckpt["kind"] == "finetune" and ckpt["finetune"]["method"] == "dpo" and path.stat().st_size < 5e6
    settings = ckpt["finetune"]["prefs"]["settings"]
    assert (settings["data"], settings["offset"], settings["limit"], settings["num_steps"], settings["pairs"]) == (
        ["demos/v1"], 22000, 2000, 8, 4)
    assert settings["checkpoint_sha256"] == ckpt["finetune"]["base_sha256"]
    assert model.cfg.to_dict() == third.cfg.to_dict()
    assert any(not torch.equal(a, b) for a, b in zip(model.state_dict().values(), third.state_dict().values()))
