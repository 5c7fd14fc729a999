"""The ``raft-gym`` console script: the world's subcommands plus the learning ones, each with its own --help."""
import pytest

from agents.cli import LEARNING_COMMANDS, build_parser, main


def test_help_lists_world_and_learning_subcommands(capsys):
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for name in ("world-demo", "bench", "generate", "merge", "make-split", *LEARNING_COMMANDS):
        assert name in out, name


@pytest.mark.parametrize("name", sorted(LEARNING_COMMANDS))
def test_learning_subcommand_help_comes_from_its_module(name, capsys):
    with pytest.raises(SystemExit) as exc:
        main([name, "--help"])
    assert exc.value.code == 0
    assert "usage:" in capsys.readouterr().out


def test_world_subcommand_still_dispatches(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["generate", "--help"])
    assert exc.value.code == 0
    assert "--num-demos" in capsys.readouterr().out


def test_missing_high_detail_model_is_a_one_line_error(tmp_path, monkeypatch, capsys):
    import raft_gym.robot.hd_model as hd_model

    monkeypatch.setattr(hd_model, "HD_MODEL_DIR", tmp_path / "nowhere")
    assert main(["evaluate", "--split", "mini", "--num-problems", "1", "--references", "expert",
                 "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("raft-gym: error: high-detail Franka missing")
