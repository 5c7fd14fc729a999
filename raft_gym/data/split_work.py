"""The work of a split build shared by its two rules (:mod:`raft_gym.data.split_global`,
:mod:`raft_gym.data.split_classified`): the slots to fill, the resumable work logs in ``work_dir`` and the
experts of a worker process.

Work logs are JSON lines named ``split-<kind>-<tag>.jsonl``, the tag a hash of the rule geometry's fingerprint
and the build's settings, so a log is only ever resumed by a build it applies to; a line cut short by a kill
is ignored.
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm import tqdm

from raft_gym.data.classify import make_global_expert, make_hybrid_expert
from raft_gym.sim.verifier import rule_fingerprint

__all__ = ["SlotRun", "work_log_path", "read_jsonl", "init_split_worker", "worker_expert"]

_EXPERTS: dict = {}


def init_split_worker(settings: dict, hybrid: dict | None = None) -> None:
    """Pool initialiser: one torch thread, this process's global expert (``settings``) and hybrid expert."""
    torch.set_num_threads(1)
    _EXPERTS["expert"] = make_global_expert(settings)
    if hybrid is not None:
        _EXPERTS["hybrid"] = make_hybrid_expert(hybrid)


def worker_expert(kind: str):
    """This worker's expert made by :func:`init_split_worker`: ``kind`` "expert" (global) or "hybrid"."""
    return _EXPERTS[kind]


def work_log_path(work_dir, kind: str, payload) -> Path | None:
    """The work log of ``kind`` ("slots" or "classes") for the settings ``payload`` in ``work_dir`` (created),
    None without a work dir."""
    if work_dir is None:
        return None
    payload = [rule_fingerprint(), payload]  # a log judged under other rule geometry is never reused
    tag = hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:12]
    os.makedirs(work_dir, exist_ok=True)
    return Path(work_dir) / f"split-{kind}-{tag}.jsonl"


def read_jsonl(path: Path | None) -> list:
    """The lines of a log as JSON values; a line cut short by a kill is ignored."""
    out = []
    if path is not None and path.exists():
        for line in path.read_text(encoding="utf-8").splitlines():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return out


@dataclass
class SlotRun:
    """One build's slots ((scene, kind, j) each), seed, problems tried per slot, workers and progress bar."""

    name: str
    slots: list
    seed: int
    max_attempts: int
    workers: int
    progress: bool

    def bar(self, initial: int):
        return tqdm(total=len(self.slots), initial=initial, unit="problem", desc=f"split {self.name}",
                    disable=not self.progress, dynamic_ncols=True)
