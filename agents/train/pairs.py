"""Clearance preference pairs for DPO (the pass ``raft-gym prefs`` runs; paper §"Clearance-Aware Preference Tuning").

For each context c of a strided subset of the training demonstrations (``problems.stride`` / ``offset`` /
``limit`` of the fine-tuning config, over :class:`agents.data.DemoDataset` rows):

1. **Candidates** from the pretrained checkpoint, ``prefs.source``:
   ``"planner"`` (default, the paper's "multiple candidate anchor sequences from the pretrained planner" with its
   default pipeline): :meth:`agents.planner.NeurRAFTPlanner.plan` in regime Kx5, i.e. ``samples`` flow samples
   for each of up to ``num_ik`` self-collision-free IK goals of the demo's goal pose (cloud-feasible goals
   preferred), interior anchors clipped to the joint limits (a context without any IK goal, ``ik_found`` False,
   has no candidates and no pair: counted in ``totals["no_ik"]``); ``"demo_goal"``: ``samples`` flow samples
   (:func:`agents.flow.sample_anchors`, clipped the same way) all ending at the demonstration's own goal
   configuration (a fixed number per context, no IK; what the online methods of ``raft-gym finetune`` sample,
   so the equal-budget comparison draws from one candidate distribution).
2. **Score** every candidate with the env's own step computation on the TRUE scene (privileged, training only):
   :class:`agents.train.rewards.RewardScorer` (:func:`raft_gym.engine.score_anchors`: reward = sphere-model
   signed clearance d_min, metres, and the env's info flags), exactly what
   :class:`~raft_gym.envs.vector_env.PlanningVectorEnv` ``.step`` returns for the same problems and actions
   (tested), without drawing observations. Each scored candidate is one env reward evaluation. Problems come from
   the shards' stored ``problem_json`` (exact replay); rows without it (original MπNets files) get a problem
   rebuilt from the row (:class:`agents.train.rewards.DatasetProblems`).
3. **Pair** (:func:`select_pairs`): winner = argmax d_min, loser = argmin d_min (first index on ties); the pair is
   kept when Δ = d_min(w) − d_min(l) ≥ ``margin`` (paper: 0.01 m). With ``prefs.pairs`` = P > 1 (ours; default 1,
   the paper's one pair) the i-th best is paired with the i-th worst, i < min(P, ⌊M/2⌋), each kept on the same
   margin: the M candidates a context already paid to sample and score give up to P disjoint pairs instead of one.

Storage: ``prefs.dir`` holds ``chunk_XXXXX.h5`` files, one per ``chunk`` consecutive contexts, each written
atomically (:func:`raft_gym.files.atomic_path`) with the settings it was built with, and at the end ``prefs.json``
(the manifest: settings; dataset identity, i.e. the files holding the contexts by name, rows and SHA-256 and the
contexts' own hash, so files appended later leave the pairs usable; base-checkpoint SHA-256; totals incl. reward
evaluations and the three regimes of the paper: some / none / all candidates collision-free). A killed pass resumes at the first
missing chunk; every chunk's randomness is a function of (seed, chunk index), so the result does not depend on
interruptions. Per pair a chunk stores the dataset ``index`` of its context, ``winner`` / ``loser`` (N, 7)
float64 radians exactly as scored, and their rewards. Point clouds are not stored: the pair's context is the
dataset row (scene primitives, q_start, goal pose, expert demo), and DPO training draws a fresh cloud of it each
step, as pretraining does (the cloud the candidates were sampled from is ``DemoDataset.batch`` of the chunk's
contexts with a generator seeded ``derive_seed(seed, chunk, 1)``, reproducible if needed).
"""
from __future__ import annotations

import datetime
import hashlib
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import h5py
import numpy as np
import torch

from agents.data import DemoDataset, derive_seed
from agents.train.common import resolve_device
from agents.train.config import check_choice, check_float, check_int
from agents.train.rewards import DatasetProblems, RewardScorer, context_indices, demo_goal_samples, pose7
from raft_gym import engine
from raft_gym.files import atomic_path, sha256_file, write_atomic

__all__ = ["FORMAT_NAME", "FORMAT_VERSION", "SOURCES", "MANIFEST", "PrefsConfig", "select_pairs", "build_preferences",
           "PreferencePairs"]

FORMAT_NAME = "raft_gym.prefs"
FORMAT_VERSION = 1
SOURCES = ("planner", "demo_goal")
MANIFEST = "prefs.json"


def select_pairs(rewards, margin: float = 0.01, num_pairs: int = 1) -> list[tuple[int, int, float]]:
    """The kept (winner, loser, gap) of one context's candidate rewards (M,): the i-th highest reward against the
    i-th lowest (stable order: first index on ties), i < min(num_pairs, ⌊M/2⌋), gap = r_w − r_l, kept when
    gap ≥ margin. num_pairs = 1 is the paper's argmax / argmin pair; one candidate gives none."""
    r = np.asarray(rewards, dtype=np.float64).reshape(-1)
    if r.size == 0 or not np.isfinite(r).all():
        raise ValueError(f"rewards must be a non-empty finite array, got {r}")
    best, worst = np.argsort(-r, kind="stable"), np.argsort(r, kind="stable")
    pairs = [(int(w), int(lo), float(r[w] - r[lo])) for w, lo in zip(best[:min(num_pairs, r.size // 2)], worst)]
    return [p for p in pairs if p[2] >= margin]


# ---------------------------------------------------------------------------------------------- config
@dataclass
class PrefsConfig:
    """Settings of a preference pass (module docstring); ``from_finetune`` takes them from a fine-tuning config."""

    checkpoint: str
    data: list
    out: str
    expert: str = "global"
    stride: int = 1
    offset: int = 0
    limit: int | None = None
    source: str = "planner"
    samples: int = 5
    num_ik: int = 8
    num_steps: int = 2
    margin: float = 0.01
    pairs: int = 1
    chunk: int = 64
    seed: int = 0
    verify: str = "spheres"
    num_waypoints: int = 50
    reward: str = "clearance"
    device: str = "auto"

    def __post_init__(self):
        self.data = [self.data] if isinstance(self.data, str) else list(self.data)
        check_choice("prefs.source", self.source, SOURCES)
        for key, lo in (("stride", 1), ("offset", 0), ("samples", 1), ("num_ik", 1), ("num_steps", 1), ("pairs", 1),
                        ("chunk", 1), ("seed", 0), ("num_waypoints", 2)):
            check_int(key, getattr(self, key), lo)
        check_int("limit", self.limit, 1, none=True)
        self.margin = check_float("prefs.margin", self.margin, 0.0)
        check_choice("verify", self.verify, engine.VERIFY_MODES)
        check_choice("reward", self.reward, engine.REWARD_MODES)

    @classmethod
    def from_finetune(cls, cfg) -> "PrefsConfig":
        p = cfg.prefs
        return cls(checkpoint=cfg.base, data=cfg.data, out=p["dir"], expert=cfg.expert, stride=cfg.problems["stride"],
                   offset=cfg.problems["offset"], limit=cfg.problems["limit"], source=p["source"],
                   samples=p["samples"], num_ik=p["num_ik"], num_steps=cfg.num_steps, margin=p["margin"],
                   pairs=p["pairs"], chunk=p["chunk"], seed=cfg.seed, verify=cfg.env["verify"],
                   num_waypoints=cfg.env["num_waypoints"], reward=cfg.env["reward"], device=cfg.device)

    def settings(self) -> dict:
        """What determines the pairs (everything but where they go and the device; ``pairs`` only when > 1, so
        passes built before the option keep their settings)."""
        return {k: v for k, v in asdict(self).items()
                if k not in ("out", "device") and not (k == "pairs" and v == 1)}


# ---------------------------------------------------------------------------------------------- the pass
def _write_h5_atomic(path: Path, arrays: dict, attrs: dict) -> None:
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        for k, v in arrays.items():
            f.create_dataset(k, data=v)
        for k, v in attrs.items():
            f.attrs[k] = v


def _chunk_name(c: int) -> str:
    return f"chunk_{c:05d}.h5"


def _candidates(cfg: PrefsConfig, c: int, td, model, planner) -> list[torch.Tensor]:
    """Per context of the chunk its candidates (M_b, N, 7) float64 on the CPU."""
    if cfg.source == "planner":
        planner.reset(derive_seed(cfg.seed, c, 3))
        obs = {"points": td["points"].cpu().numpy(), "q_start": td["q_start"].cpu().numpy(),
               "goal_pose": pose7(td["goal_pose"])}
        plans = planner.plan(obs)  # a plan without any IK goal loops back to q_start: no candidates
        return [torch.as_tensor(r.candidates, dtype=torch.float64)[:len(r.candidates) if r.ik_found else 0]
                for r in plans]
    gen = torch.Generator().manual_seed(derive_seed(cfg.seed, c, 2))
    a = demo_goal_samples(model, td["points"], td["q_start"], td["anchors"][:, -1], cfg.samples, cfg.num_steps, gen)
    return list(a.cpu().double().reshape(len(td), cfg.samples, *a.shape[1:]))


def _process_chunk(cfg, c, idx, dataset, problems, model, planner, scorer) -> tuple[dict, dict]:
    td = dataset.batch(torch.as_tensor(idx), torch.Generator(device=dataset.device).manual_seed(
        derive_seed(cfg.seed, c, 1)))
    cands = _candidates(cfg, c, td, model, planner)
    counts = np.array([len(x) for x in cands])
    owner = np.repeat(np.arange(len(idx)), counts)
    if counts.sum():
        info = scorer.score(torch.cat(cands), problems.get(idx[owner]))
        reward, ok, success = info["reward"], engine.feasible(info), info["success"]
    n = cands[0].shape[1]
    pairs = {"index": [], "winner": [], "loser": [], "winner_reward": [], "loser_reward": []}
    ctx = {"context_index": idx, "num_candidates": counts, "best": [], "worst": [], "num_free": [],
           "num_feasible": [], "num_success": []}
    lo = 0
    for b, m in enumerate(counts):
        if m == 0:  # no IK goal: no candidates, no pair
            for k, v in (("best", np.nan), ("worst", np.nan), ("num_free", 0), ("num_feasible", 0),
                         ("num_success", 0)):
                ctx[k].append(v)
            continue
        r = reward[lo:lo + m]
        ctx["best"].append(r.max())
        ctx["worst"].append(r.min())
        ctx["num_free"].append(int((r >= 0).sum()))
        ctx["num_feasible"].append(int(ok[lo:lo + m].sum()))
        ctx["num_success"].append(int(success[lo:lo + m].sum()))
        for w, l, _ in select_pairs(r, cfg.margin, cfg.pairs):
            pairs["index"].append(idx[b])
            pairs["winner"].append(cands[b][w].numpy())
            pairs["loser"].append(cands[b][l].numpy())
            pairs["winner_reward"].append(r[w])
            pairs["loser_reward"].append(r[l])
        lo += m
    arrays = {k: np.asarray(v, dtype=np.int64 if k in ("index", "context_index", "num_candidates", "num_free",
                                                          "num_feasible", "num_success") else np.float64)
              for k, v in {**pairs, **ctx}.items()}
    for k in ("winner", "loser"):
        arrays[k] = arrays[k].reshape(-1, n, 7)
    return arrays, {"reward_evals": int(counts.sum())}


def _dataset_info(dataset: DemoDataset, contexts: np.ndarray) -> dict:
    """What pairs on ``contexts`` (dataset rows) depend on: the files holding rows 0 … max(contexts) (name, rows,
    sha256), the contexts themselves (count, sha256 of the int64 rows), expert and N. Files after them may be
    added (a demo set growing shard by shard) without changing it."""
    k = int(np.searchsorted(np.cumsum(dataset.file_rows), int(contexts.max()), side="right")) + 1
    rows = np.ascontiguousarray(contexts, dtype="<i8")
    return {"files": [p.name for p in dataset.paths[:k]], "file_rows": dataset.file_rows[:k],
            "sha256": [sha256_file(p) for p in dataset.paths[:k]], "num_contexts": len(rows),
            "contexts_sha256": hashlib.sha256(rows.tobytes()).hexdigest(), "expert": dataset.expert,
            "num_anchors": dataset.num_anchors}


def build_preferences(cfg: PrefsConfig, progress: bool = False) -> dict:
    """Run (or resume) the pass of ``cfg`` into ``cfg.out``; returns the manifest dict (module docstring)."""
    from tqdm.auto import tqdm

    from agents.checkpoint import load_model
    from agents.planner import NeurRAFTPlanner, PlannerConfig

    device = resolve_device(cfg.device)
    model, _ = load_model(cfg.checkpoint, device)
    mc = model.cfg
    dataset = DemoDataset(cfg.data, mc.num_anchors, cfg.expert, mc.num_robot_points, mc.num_obstacle_points,
                          device=device)
    contexts = context_indices(len(dataset), cfg.stride, cfg.offset, cfg.limit)
    if not len(contexts):
        raise ValueError(f"no contexts: offset {cfg.offset} with {len(dataset)} demos")
    settings = {**cfg.settings(), "checkpoint_sha256": sha256_file(cfg.checkpoint),
                "dataset": _dataset_info(dataset, contexts)}
    settings_json = json.dumps(settings, sort_keys=True)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    manifest_path = out / MANIFEST
    if manifest_path.exists():
        manifest = json.loads(manifest_path.read_text())
        if manifest.get("settings") != json.loads(settings_json):
            raise ValueError(f"{out}: holds preference pairs built with other settings (use another prefs.dir)")
        return manifest
    planner = None
    if cfg.source == "planner":
        planner = NeurRAFTPlanner(model, PlannerConfig(regime=f"Kx{cfg.samples}", num_ik=cfg.num_ik,
                                                       num_steps=cfg.num_steps, num_waypoints=cfg.num_waypoints),
                                  device=device)
    problems, scorer = DatasetProblems(dataset), RewardScorer(cfg.verify, cfg.num_waypoints, device, cfg.reward)
    num_chunks = -(-len(contexts) // cfg.chunk)
    totals = {"contexts": 0, "pairs": 0, "reward_evals": 0, "dropped_small_gap": 0,
              "no_ik": 0, "regimes": {"some_free": 0, "none_free": 0, "all_free": 0}, "feasible_candidates": 0,
              "success_candidates": 0}
    try:
        for c in tqdm(range(num_chunks), desc="prefs", unit="chunk", disable=not progress):
            path = out / _chunk_name(c)
            idx = contexts[c * cfg.chunk:(c + 1) * cfg.chunk]
            if path.exists():
                with h5py.File(path, "r") as f:
                    if f.attrs.get("settings") != settings_json:
                        raise ValueError(f"{path}: built with other settings (use another prefs.dir)")
                    arrays = {k: f[k][()] for k in f}
                    evals = int(f.attrs["reward_evals"])
            else:
                arrays, meta = _process_chunk(cfg, c, idx, dataset, problems, model, planner, scorer)
                evals = meta["reward_evals"]
                _write_h5_atomic(path, arrays, {"format": FORMAT_NAME, "version": FORMAT_VERSION, "chunk": c,
                                                "settings": settings_json, "reward_evals": evals})
            m = arrays["num_candidates"]
            scored = m > 0  # contexts with an IK goal
            totals["contexts"] += len(m)
            totals["no_ik"] += int((~scored).sum())
            totals["pairs"] += len(arrays["index"])
            totals["reward_evals"] += evals
            totals["dropped_small_gap"] += int(scored.sum()) - len(np.unique(arrays["index"]))
            num_free, m = arrays["num_free"][scored], m[scored]
            totals["regimes"]["all_free"] += int((num_free == m).sum())
            totals["regimes"]["none_free"] += int((num_free == 0).sum())
            totals["regimes"]["some_free"] += int(((num_free > 0) & (num_free < m)).sum())
            totals["feasible_candidates"] += int(arrays["num_feasible"].sum())
            totals["success_candidates"] += int(arrays["num_success"].sum())
    finally:
        scorer.close()
    manifest = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "settings": json.loads(settings_json),
                "chunks": [_chunk_name(c) for c in range(num_chunks)], "totals": totals,
                "created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}
    write_atomic(manifest_path, json.dumps(manifest, indent=1))
    return manifest


class PreferencePairs:
    """The pairs of a completed pass (``prefs.json`` + its chunks), as CPU tensors: ``index`` (M,) int64 dataset
    rows, ``winner`` / ``loser`` (M, N, 7) float64 radians, ``winner_reward`` / ``loser_reward`` (M,) float64 m;
    ``settings`` / ``totals`` from the manifest, ``reward_evals`` the evaluations the pass spent."""

    def __init__(self, directory: str | os.PathLike):
        self.directory = Path(directory)
        path = self.directory / MANIFEST
        if not path.is_file():
            raise ValueError(f"{self.directory}: no {MANIFEST} (run `raft-gym prefs` to completion first)")
        manifest = json.loads(path.read_text())
        if manifest.get("format") != FORMAT_NAME or manifest.get("version") != FORMAT_VERSION:
            raise ValueError(f"{path}: not a {FORMAT_NAME} v{FORMAT_VERSION} manifest")
        self.settings, self.totals = manifest["settings"], manifest["totals"]
        parts = []
        for name in manifest["chunks"]:
            chunk = self.directory / name
            if not chunk.is_file():
                raise ValueError(f"{chunk}: missing chunk listed in {path}")
            with h5py.File(chunk, "r") as f:
                parts.append({k: torch.as_tensor(f[k][()]) for k in
                              ("index", "winner", "loser", "winner_reward", "loser_reward")})
        for k in parts[0]:
            setattr(self, k, torch.cat([p[k] for p in parts]))
        if not len(self.index):
            raise ValueError(f"{self.directory}: the pass kept no pair (all gaps below the margin)")

    def __len__(self) -> int:
        return len(self.index)

    @property
    def reward_evals(self) -> int:
        return int(self.totals["reward_evals"])

    def check_compatible(self, dataset: DemoDataset, contexts: np.ndarray, checkpoint_sha256: str) -> None:
        """ValueError unless the pairs were built on these ``contexts`` of ``dataset`` (its files holding them
        unchanged, by sha256: :func:`_dataset_info`) from the checkpoint with this hash."""
        built = self.settings["dataset"]
        now = _dataset_info(dataset, contexts) if len(contexts) else {}
        for key, what in (("files", "files"), ("file_rows", "rows per file"), ("sha256", "file contents (sha256)"),
                          ("contexts_sha256", "context rows"), ("expert", "expert"), ("num_anchors", "anchors N")):
            if built.get(key) != now.get(key):
                raise ValueError(f"{self.directory}: the pairs were built on other {what} than this dataset's "
                                 f"{len(contexts)} contexts ({built.get(key)!r:.80} vs {now.get(key)!r:.80}): build "
                                 f"them again for this data (another prefs.dir)")
        if self.settings["checkpoint_sha256"] != checkpoint_sha256:
            raise ValueError(f"{self.directory}: pairs were sampled from another checkpoint (SHA-256 "
                             f"{self.settings['checkpoint_sha256'][:12]}…), not the fine-tuning base "
                             f"({checkpoint_sha256[:12]}…); DPO's reference must be the model that sampled them")
