"""agents.checkpoint: round trip through weights_only loading, atomic replacement when a save dies midway,
and a clear ValueError for every kind of unusable file."""
import os
import pathlib

import pytest
import torch

from agents import checkpoint as ck


def state(step=3):
    return {"model_config": {"num_anchors": 8, "widths": [1, 2]}, "model": {"w": torch.arange(6.0).reshape(2, 3)},
            "optimizer": {"state": {0: {"step": torch.tensor(4.0)}}, "param_groups": [{"lr": 1e-4, "betas": (0.9, 0.99)}]},
            "step": step, "rng": {"seed": 1}, "train_config": {"lr": 1e-4, "data": ["a"]}, "metrics": {"losses/fm": 0.5}}


def test_round_trip(tmp_path):
    path = ck.save_checkpoint(tmp_path / "run" / "last.pt", state())
    assert sorted(os.listdir(tmp_path / "run")) == ["last.pt"]  # no temporary left behind
    got = ck.load_checkpoint(path)
    assert got["format"] == ck.FORMAT_NAME and got["version"] == ck.FORMAT_VERSION and got["step"] == 3
    assert torch.equal(got["model"]["w"], state()["model"]["w"])
    assert got["optimizer"]["param_groups"][0]["betas"] == (0.9, 0.99) and got["train_config"]["data"] == ["a"]
    ck.save_checkpoint(path, state(step=4))
    assert ck.load_checkpoint(path)["step"] == 4


def test_save_dying_midway_keeps_the_previous_file(tmp_path, monkeypatch):
    path = ck.save_checkpoint(tmp_path / "last.pt", state(step=1))

    def dying_save(obj, f):
        f.write(b"PK\x03\x04 partial")
        raise KeyboardInterrupt

    monkeypatch.setattr(ck.torch, "save", dying_save)
    with pytest.raises(KeyboardInterrupt):
        ck.save_checkpoint(path, state(step=2))
    monkeypatch.undo()
    assert sorted(os.listdir(tmp_path)) == ["last.pt"] and ck.load_checkpoint(path)["step"] == 1


def test_unusable_files(tmp_path):
    good = ck.save_checkpoint(tmp_path / "good.pt", state())
    data = good.read_bytes()
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="truncated.pt: not a readable weights-only checkpoint"):
        ck.load_checkpoint(truncated)
    text = tmp_path / "text.pt"
    text.write_text("not a checkpoint")
    with pytest.raises(ValueError, match="text.pt"):
        ck.load_checkpoint(text)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(2)}, foreign)
    with pytest.raises(ValueError, match="foreign.pt: not a raft_gym.checkpoint"):
        ck.load_checkpoint(foreign)
    unsafe = tmp_path / "unsafe.pt"
    torch.save({**state(), "format": ck.FORMAT_NAME, "version": 1, "extra": pathlib.Path("x")}, unsafe)
    with pytest.raises(ValueError, match="unsafe.pt: not a readable weights-only"):
        ck.load_checkpoint(unsafe)
    future = tmp_path / "future.pt"
    torch.save({**state(), "format": ck.FORMAT_NAME, "version": 99}, future)
    with pytest.raises(ValueError, match="future.pt: checkpoint version 99"):
        ck.load_checkpoint(future)
    with pytest.raises(FileNotFoundError):
        ck.load_checkpoint(tmp_path / "absent.pt")
    with pytest.raises(ValueError, match="missing"):
        ck.save_checkpoint(tmp_path / "x.pt", {"model": {}})
    with pytest.raises(ValueError, match=r"state\['metrics'\]\['path'\] is a PosixPath"):
        ck.save_checkpoint(tmp_path / "x.pt", {**state(), "metrics": {"path": pathlib.Path("x")}})
    assert not (tmp_path / "x.pt").exists()


@pytest.mark.parametrize("name, data, why", [
    ("notes.txt", b"hello notes\n", "not a torch.save file"),          # torch.load: KeyError: 101
    ("paren.pt", b"(hello\n", "not a torch.save file"),                # torch.load: IndexError
    ("empty.pt", b"", "the file is empty"),
    ("config.json", b'{"step": 3}', "not a torch.save file"),
    ("random.pt", bytes(range(256)) * 4, "not a torch.save file"),
    ("zip.pt", b"PK\x03\x04" + bytes(100), "truncated, corrupt or unsafe pickle"),
])
def test_every_foreign_file_is_a_one_line_value_error_naming_it(tmp_path, name, data, why):
    path = tmp_path / name
    path.write_bytes(data)
    with pytest.raises(ValueError) as error:
        ck.load_checkpoint(path)
    message = str(error.value)
    assert message.startswith(f"{path}: ") and why in message and "\n" not in message


def test_a_directory_or_a_missing_file_is_an_os_error_naming_it(tmp_path):
    with pytest.raises(IsADirectoryError, match=f"{tmp_path}: is a directory"):
        ck.load_checkpoint(tmp_path)
    with pytest.raises(FileNotFoundError, match="absent.pt: no such checkpoint file"):
        ck.load_model(tmp_path / "absent.pt")


def test_a_model_that_does_not_match_its_config_is_one_short_line(tmp_path):
    path = ck.save_checkpoint(tmp_path / "other.pt", state())          # a model_config AnchorFlowModel refuses
    with pytest.raises(ValueError) as error:
        ck.load_model(path)
    assert str(error.value).startswith(f"{path}: model does not match its stored config")
    assert "\n" not in str(error.value) and len(str(error.value)) < 300 + len(str(path))
