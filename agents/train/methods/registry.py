"""The registry of fine-tuning methods: the built-ins (DPO, RWR, PPO) and any method a user registers from a file
of their own, so that ``method: <name>`` in a fine-tuning config runs it through the same trainer, budget, tags and
checkpoints (docs/custom_method.md).

:func:`register_method` adds a class to :data:`FINETUNE_METHODS` under its ``name`` after checking that it has
what the trainer and the config need (:data:`REQUIRED`, a ``Settings`` dataclass constructible from its defaults,
``LOSS_TERMS``); registering the same class again is a no-op, another class under a taken name a ValueError.
:func:`load_plugins` imports the modules a config's ``plugins`` key names (a dotted module name, or a ``.py``
file path relative to the working directory, imported once per process), whose import registers their methods.
"""
from __future__ import annotations

import dataclasses
import hashlib
import importlib
import importlib.util
import sys
from pathlib import Path

__all__ = ["FINETUNE_METHODS", "REQUIRED", "register_method", "load_plugins"]

#: fine-tuning config ``method`` → method class
FINETUNE_METHODS: dict[str, type] = {}

#: what a method class must provide: the Trainer's TrainingMethod interface and the config's hooks
REQUIRED = ("kind", "distributed", "round", "compute_loss", "step_scalars", "log_scalars", "evaluate",
            "checkpoint_state", "check_resumable", "restore", "summary", "close", "check_config")


def register_method(method_cls: type) -> type:
    """Register ``method_cls`` under ``method_cls.name`` (module docstring); returns it, so it works as a class
    decorator too."""
    name = getattr(method_cls, "name", None)
    where = f"fine-tuning method {getattr(method_cls, '__qualname__', method_cls)!r}"
    if not isinstance(method_cls, type):
        raise ValueError(f"register_method takes a class, got {method_cls!r}")
    if not (isinstance(name, str) and name.isidentifier() and name.islower()):
        raise ValueError(f"{where}: name must be a lowercase identifier (its config section), got {name!r}")
    missing = [a for a in REQUIRED if not hasattr(method_cls, a)]
    if missing:
        raise ValueError(f"{where}: missing {missing} (subclass agents.train.methods.FineTuning)")
    settings = getattr(method_cls, "Settings", None)
    if not (isinstance(settings, type) and dataclasses.is_dataclass(settings)):
        raise ValueError(f"{where}: Settings must be a dataclass (the {name!r} config section), got {settings!r}")
    try:
        settings()
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}: Settings() must build from its defaults: {e}") from None
    terms = getattr(method_cls, "LOSS_TERMS", None)
    if not (isinstance(terms, tuple) and terms and all(isinstance(t, str) and t for t in terms)):
        raise ValueError(f"{where}: LOSS_TERMS must be a non-empty tuple of loss-term names, got {terms!r}")
    taken = FINETUNE_METHODS.get(name)
    if taken is not None and taken is not method_cls:
        raise ValueError(f"{where}: the name {name!r} is taken by {taken.__module__}.{taken.__qualname__}")
    FINETUNE_METHODS[name] = method_cls
    return method_cls


def load_plugins(entries) -> None:
    """Import each entry of a config's ``plugins`` (module docstring); ValueError naming the entry that fails."""
    for entry in entries:
        try:
            if entry.endswith(".py"):
                _import_file(Path(entry))
            else:
                importlib.import_module(entry)
        except Exception as e:  # a plugin's own error, whatever it is, becomes one line naming the plugin
            raise ValueError(f"config key 'plugins': cannot import {entry!r}: {type(e).__name__}: {e}") from None


def _import_file(path: Path) -> None:
    """Import the Python file ``path`` as a module named after its resolved path (so once per process)."""
    path = path.resolve()
    if not path.is_file():
        raise FileNotFoundError(f"no such file {path}")
    name = f"raft_gym_plugin_{path.stem}_{hashlib.sha256(str(path).encode()).hexdigest()[:12]}"
    if name in sys.modules:
        return
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses and pickling resolve the module by name
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[name]
        raise
