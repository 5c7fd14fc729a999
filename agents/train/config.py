"""Training configs: YAML files with ``extends`` and ``--set`` overrides, config-key validators and the config
dataclass mixin (shared by pretraining, preference pairs and fine-tuning).

Config files. :func:`read_yaml` loads a mapping; a file may name ``extends: <path>`` (relative to itself), whose
dict it deep-merges over (:func:`merge`: mappings merge key by key, anything else replaces), recursively, with
cycles rejected. :func:`apply_overrides` applies ``key=value`` / ``a.b=value`` strings (values parsed as YAML)
last. Validators (:func:`check_int`, :func:`check_float`, :func:`check_choice`, :func:`check_bool`,
:func:`check_mapping`, :func:`check_paths`, :func:`check_device_name`, :func:`check_optimization`) raise
ValueError naming the config key (``config key 'lr': ...``; the rule itself is :mod:`raft_gym.validate`'s);
:class:`DictConfig` gives a config dataclass ``from_dict`` (unknown keys rejected) and ``to_dict``.
"""
from __future__ import annotations

import copy
import dataclasses
import math
import os
from pathlib import Path
from typing import Sequence

import yaml

from raft_gym import validate

__all__ = ["SCHEDULES", "fail", "check_int", "check_float", "check_choice", "check_bool", "check_mapping",
           "check_paths", "check_device_name", "check_optimization", "DictConfig", "read_yaml", "merge",
           "apply_overrides"]

SCHEDULES = ("constant", "cosine")


# ---------------------------------------------------------------------------------------------- validators
def fail(key: str, msg: str):
    raise ValueError(f"config key {key!r}: {msg}")


def _rule(key: str, error: ValueError) -> str:
    """raft_gym.validate's message without the leading name (the config key is named once, by :func:`fail`)."""
    return str(error).removeprefix(f"{key} ")


def check_int(key: str, v, lo: int, none: bool = False):
    """``v`` as an int >= ``lo`` (None allowed with ``none``)."""
    if v is None and none:
        return None
    try:
        return validate.check_int(key, v, lo)
    except ValueError as e:
        fail(key, f"{_rule(key, e)}{' (or null)' if none else ''}")


def check_float(key: str, v, lo: float | None = None, hi: float | None = None, none: bool = False):
    """``v`` as a finite float in [lo, hi] (None allowed with ``none``); strings like "1e-4" (which PyYAML reads
    as strings when they lack a dot) are parsed."""
    if v is None and none:
        return None
    if isinstance(v, str):
        try:
            v = float(v)
        except ValueError:
            pass
    try:
        number = validate.check_number(key, v, lo)
    except ValueError:
        number = math.nan
    if math.isnan(number) or (hi is not None and number > hi):
        fail(key, f"must be a finite number in [{lo}, {hi}]{' or null' if none else ''}, got {v!r}")
    return number


def check_choice(key: str, v, options):
    """``v`` itself if it is one of ``options``."""
    try:
        return validate.check_choice(key, v, options)
    except ValueError as e:
        fail(key, _rule(key, e))


def check_bool(key: str, v):
    if not isinstance(v, bool):
        fail(key, f"must be true or false, got {v!r}")
    return v


def check_mapping(key: str, v, defaults: dict) -> dict:
    """``defaults`` updated with the mapping ``v`` (None: the defaults); ValueError naming unknown sub-keys."""
    if v is None:
        return copy.deepcopy(defaults)
    if not isinstance(v, dict):
        fail(key, f"must be a mapping, got {v!r}")
    unknown = sorted(set(v) - set(defaults))
    if unknown:
        fail(key, f"unknown keys {unknown}; known: {sorted(defaults)}")
    return {**copy.deepcopy(defaults), **copy.deepcopy(v)}


def check_paths(key: str, v) -> list:
    """``v`` (a path or a non-empty list of paths) as a list."""
    paths = [v] if isinstance(v, str) else v
    if not isinstance(paths, list) or not paths or not all(isinstance(p, str) and p for p in paths):
        fail(key, f"must be a path or a non-empty list of paths, got {v!r}")
    return list(paths)


def check_device_name(key: str, v) -> str:
    """``v`` as a device setting: auto, cpu, cuda or cuda:<i> (:func:`resolve_device` makes it a device)."""
    if not isinstance(v, str) or not (v == "auto" or v.split(":")[0] in ("cpu", "cuda")):
        fail(key, f"must be auto, cpu, cuda or cuda:<i>, got {v!r}")
    return v


def check_optimization(cfg) -> None:
    """Validate the optimiser and flow-matching keys that the pretraining and fine-tuning configs share, on ``cfg``
    (numbers made floats in place): lr > 0, weight_decay ≥ 0, betas a pair in [0, 1), schedule in
    :data:`SCHEDULES`, warmup_steps ≥ 0, min_lr in [0, lr], grad_clip > 0 or null (off), use_kin, kin_weight ≥ 0,
    eps in (0, 1), time_distribution in :data:`agents.flow.TIME_DISTRIBUTIONS`."""
    from agents.flow import TIME_DISTRIBUTIONS

    cfg.lr = check_float("lr", cfg.lr, 0.0)
    if cfg.lr <= 0:
        fail("lr", "must be > 0")
    cfg.weight_decay = check_float("weight_decay", cfg.weight_decay, 0.0)
    if not isinstance(cfg.betas, (list, tuple)) or len(cfg.betas) != 2:
        fail("betas", f"must be a pair [beta1, beta2], got {cfg.betas!r}")
    cfg.betas = [check_float("betas", b, 0.0, 1.0) for b in cfg.betas]
    if max(cfg.betas) >= 1:
        fail("betas", f"must lie in [0, 1), got {cfg.betas!r}")
    check_choice("schedule", cfg.schedule, SCHEDULES)
    check_int("warmup_steps", cfg.warmup_steps, 0)
    cfg.min_lr = check_float("min_lr", cfg.min_lr, 0.0, cfg.lr)
    cfg.grad_clip = check_float("grad_clip", cfg.grad_clip, 0.0, none=True)
    if cfg.grad_clip is not None and cfg.grad_clip <= 0:
        fail("grad_clip", "must be > 0 or null (off)")
    check_bool("use_kin", cfg.use_kin)
    cfg.kin_weight = check_float("kin_weight", cfg.kin_weight, 0.0)
    cfg.eps = check_float("eps", cfg.eps, 0.0, 1.0)
    if not 0 < cfg.eps < 1:
        fail("eps", f"must be in (0, 1), got {cfg.eps}")
    check_choice("time_distribution", cfg.time_distribution, TIME_DISTRIBUTIONS)


class DictConfig:
    """Mixin for the config dataclasses: ``from_dict`` (ValueError on a non-mapping or unknown keys) and
    ``to_dict`` (a deep copy); ``KIND`` names the config in the errors."""

    KIND = "training"

    @classmethod
    def from_dict(cls, d: dict):
        if not isinstance(d, dict):
            raise ValueError(f"a {cls.KIND} config must be a mapping, got {type(d).__name__}")
        known = sorted(f.name for f in dataclasses.fields(cls))
        unknown = sorted(set(d) - set(known))
        if unknown:
            raise ValueError(f"unknown config keys {unknown}; known: {known}")
        return cls(**copy.deepcopy(d))

    def to_dict(self) -> dict:
        return copy.deepcopy(dataclasses.asdict(self))


# ---------------------------------------------------------------------------------------------- YAML
def read_yaml(path: str | os.PathLike, chain: tuple = ()) -> dict:
    """The mapping in ``path`` with its ``extends`` chain merged in (module docstring)."""
    path = Path(path).resolve()
    if path in chain:
        raise ValueError(f"{path}: 'extends' cycle through {[str(p) for p in chain]}")
    if not path.is_file():
        raise ValueError(f"{path}: no such config file" + (f" (extended by {chain[-1]})" if chain else ""))
    try:
        d = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as e:
        raise ValueError(f"{path}: invalid YAML: {e}") from None
    if not isinstance(d, dict):
        raise ValueError(f"{path}: a config must be a mapping, got {type(d).__name__}")
    base = d.pop("extends", None)
    if base is None:
        return d
    if not isinstance(base, str):
        raise ValueError(f"{path}: 'extends' must be a path string, got {base!r}")
    return merge(read_yaml(path.parent / base, chain + (path,)), d)


def merge(base: dict, top: dict) -> dict:
    """``top`` deep-merged over ``base`` (new dict; mappings merge key by key, anything else replaces)."""
    out = dict(base)
    for k, v in top.items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def apply_overrides(d: dict, overrides: Sequence[str]) -> dict:
    """``key=value`` / ``a.b=value`` strings (value parsed as YAML) applied to a copy of ``d``."""
    out = copy.deepcopy(d)
    for item in overrides:
        key, sep, text = item.partition("=")
        if not sep or not key or any(not part for part in key.split(".")):
            raise ValueError(f"override {item!r} must look like key=value or a.b=value")
        try:
            value = yaml.safe_load(text)
        except yaml.YAMLError as e:
            raise ValueError(f"override {item!r}: value is not valid YAML ({e})") from None
        *parents, leaf = key.split(".")
        node = out
        for p in parents:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ValueError(f"override {item!r}: {p!r} is not a mapping")
        node[leaf] = value
    return out
