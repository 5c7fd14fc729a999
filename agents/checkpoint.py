"""Training checkpoints: atomic writes, ``weights_only`` loading, and the model loader the planner uses.

A checkpoint is one ``torch.save`` file of a plain dict that ``torch.load(weights_only=True)`` accepts (tensors,
numbers, strings, bools, None, lists / tuples / dicts of those), so loading one never runs pickled code::

    {"format": "raft_gym.checkpoint", "version": 1, "kind": "pretrain",
     "model_config": FlowModelConfig.to_dict(), "model": state_dict, "optimizer": state_dict,
     "step": int, "epoch": int, "rng": {...}, "train_config": dict, "metrics": dict,
     "torch_version": str, "created_utc": str}

:func:`save_checkpoint` writes ``<path>.tmp``, fsyncs it, ``os.replace``-s it onto ``path`` and fsyncs the
directory, so a process killed at any instant (SIGKILL included) leaves either the previous complete file or
the new one at ``path``, never a partial one. :func:`load_checkpoint` turns every way a file can be unusable —
truncated, not a torch file, unsafe pickle, another format or version — into a ValueError naming the file.
"""
from __future__ import annotations

import collections
import datetime
import os
import pickle
import zipfile
from pathlib import Path

import torch

__all__ = ["FORMAT_NAME", "FORMAT_VERSION", "save_checkpoint", "load_checkpoint", "load_model"]

FORMAT_NAME = "raft_gym.checkpoint"
FORMAT_VERSION = 1
REQUIRED = ("model_config", "model", "step")
PLAIN = (int, float, bool, str, type(None), torch.Tensor, torch.dtype, torch.Size)


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # directories cannot be opened / fsync'ed on every platform
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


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
    path.parent.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    payload = {**state, "format": FORMAT_NAME, "version": FORMAT_VERSION, "torch_version": str(torch.__version__),
               "created_utc": now}
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    _fsync_dir(path.parent)
    return path


def load_checkpoint(path: str | os.PathLike, map_location=None) -> dict:
    """The checkpoint dict at ``path`` (tensors moved by ``map_location``), loaded with ``weights_only=True``.

    FileNotFoundError if there is no file; ValueError naming the file if it is truncated or corrupt, holds
    anything but plain data, or is not a raft_gym checkpoint of a supported version."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint file")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except (RuntimeError, EOFError, pickle.UnpicklingError, zipfile.BadZipFile, OSError, ValueError) as e:
        msg = str(e)
        detail = msg.split("WeightsUnpickler error:")[-1].strip().split(". ")[0] if "WeightsUnpickler" in msg \
            else (msg.splitlines() or [""])[0]
        raise ValueError(f"{path}: not a readable weights-only checkpoint (truncated, corrupt or unsafe "
                         f"pickle): {type(e).__name__}: {detail}") from None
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
        raise ValueError(f"{path}: model does not match its stored config: {e}") from None
    return model.to(device).eval(), ckpt
