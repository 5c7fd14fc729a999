"""Training checkpoints: atomic writes, ``weights_only`` loading, and the model loader the planner uses.

A checkpoint is one ``torch.save`` file of a plain dict that ``torch.load(weights_only=True)`` accepts (tensors,
numbers, strings, bools, None, lists / tuples / dicts of those), so loading one never runs pickled code::

    {"format": "raft_gym.checkpoint", "version": 1, "kind": "pretrain",
     "model_config": FlowModelConfig.to_dict(), "model": state_dict, "optimizer": state_dict,
     "step": int, "epoch": int, "rng": {...}, "train_config": dict, "metrics": dict,
     "torch_version": str, "created_utc": str}

:func:`save_checkpoint` writes through :func:`raft_gym.files.atomic_path` (a temporary file beside ``path``,
fsynced, ``os.replace``-d onto it), so a process killed at any instant (SIGKILL included) leaves either the
previous complete file or the new one at ``path``, never a partial one. :func:`load_checkpoint` turns every way
a file can be unusable — empty, truncated, not a torch file (text, JSON, HDF5, …), unsafe pickle, another format
or version — into a one-line ValueError naming the file (a missing file or a directory: an OSError naming it).
"""
from __future__ import annotations

import collections
import datetime
import os
import warnings
from pathlib import Path

import torch

from raft_gym.files import atomic_path

__all__ = ["FORMAT_NAME", "FORMAT_VERSION", "save_checkpoint", "load_checkpoint", "load_model"]

FORMAT_NAME = "raft_gym.checkpoint"
FORMAT_VERSION = 1
REQUIRED = ("model_config", "model", "step")
ZIP_MAGIC = b"PK\x03\x04"  # torch.save writes a zip archive
PLAIN = (int, float, bool, str, type(None), torch.Tensor, torch.dtype, torch.Size)


def _check_plain(obj, where: str) -> None:
    """ValueError naming the first entry that ``torch.load(weights_only=True)`` would refuse."""
    if type(obj) in (dict, collections.OrderedDict):
        for k, v in obj.items():
            if not isinstance(k, (str, int)):
                raise ValueError(f"checkpoint entry {where} has a key of type {type(k).__name__}")
            _check_plain(v, f"{where}[{k!r}]")
    elif isinstance(obj, (list, tuple)) and type(obj) in (list, tuple):
        for i, v in enumerate(obj):
            _check_plain(v, f"{where}[{i}]")
    elif type(obj) not in PLAIN and not isinstance(obj, torch.Tensor):
        raise ValueError(f"checkpoint entry {where} is a {type(obj).__name__}, not plain data (tensors, numbers, "
                         f"strings, lists, dicts)")


def save_checkpoint(path: str | os.PathLike, state: dict) -> Path:
    """Write ``state`` (plus ``format`` / ``version`` / ``torch_version`` / ``created_utc``) to ``path``
    atomically; returns ``path``. ValueError if ``state`` lacks model_config / model / step or holds anything
    but plain data (so every saved file loads with ``weights_only=True``)."""
    missing = [k for k in REQUIRED if k not in state]
    if missing:
        raise ValueError(f"checkpoint state is missing {missing}")
    _check_plain(state, "state")
    path = Path(path)
    now = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    payload = {**state, "format": FORMAT_NAME, "version": FORMAT_VERSION, "torch_version": str(torch.__version__),
               "created_utc": now}
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        torch.save(payload, f)
    return path


def _unreadable(path: Path, error: Exception) -> str:
    """Why ``torch.load`` refused ``path``, in one line naming the file."""
    with open(path, "rb") as f:
        head = f.read(4)
    if not head:
        return f"{path}: not a checkpoint: the file is empty"
    if head != ZIP_MAGIC:
        return f"{path}: not a checkpoint: not a torch.save file (it starts with {head!r}; checkpoints are zip archives)"
    text = str(error).split("WeightsUnpickler error:")[-1]
    line = next((ln.strip() for ln in text.splitlines() if ln.strip()), "").split(". ")[0]
    return (f"{path}: not a readable weights-only checkpoint (truncated, corrupt or unsafe pickle): "
            f"{type(error).__name__}: {line}")


def load_checkpoint(path: str | os.PathLike, map_location=None) -> dict:
    """The checkpoint dict at ``path`` (tensors moved by ``map_location``), loaded with ``weights_only=True``.

    FileNotFoundError if there is no file, IsADirectoryError for a directory; ValueError naming the file if it is
    empty, truncated or corrupt, not a torch file, holds anything but plain data, or is not a raft_gym checkpoint
    of a supported version."""
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{path}: is a directory, not a checkpoint file")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint file")
    try:
        with warnings.catch_warnings():  # torch warns about foreign pickle protocols before failing on them
            warnings.simplefilter("ignore")
            ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # noqa: BLE001  a foreign file fails in torch.load with any of a dozen types
        raise ValueError(_unreadable(path, e)) from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT_NAME:
        found = ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ValueError(f"{path}: not a {FORMAT_NAME} file (format {found!r})")
    if ckpt.get("version") != FORMAT_VERSION:
        raise ValueError(f"{path}: checkpoint version {ckpt.get('version')!r}, this reader supports {FORMAT_VERSION}")
    missing = [k for k in REQUIRED if k not in ckpt]
    if missing:
        raise ValueError(f"{path}: checkpoint is missing {missing}")
    return ckpt


def load_model(path: str | os.PathLike, device: torch.device | str = "cpu"):
    """(AnchorFlowModel on ``device`` in eval mode, checkpoint dict) from a checkpoint file."""
    from agents.models.anchor_flow import AnchorFlowModel, FlowModelConfig

    ckpt = load_checkpoint(path, map_location=device)
    try:
        cfg = FlowModelConfig.from_dict(ckpt["model_config"])
        model = AnchorFlowModel(cfg)
        model.load_state_dict(ckpt["model"])
    except (ValueError, RuntimeError, TypeError, KeyError) as e:
        detail = " ".join(str(e).split())  # load_state_dict lists every key: one line, cut short
        raise ValueError(f"{path}: model does not match its stored config: "
                         f"{detail if len(detail) <= 200 else detail[:200] + ' …'}") from None
    return model.to(device).eval(), ckpt
