"""Make a small, inference-only copy of a training checkpoint (what ships in ``agents/checkpoints/``).

    python scripts/export_checkpoint.py runs/pretrain/cpu_small/last.pt agents/checkpoints/cpu_small.pt

Keeps the model config, the weights (cast to float16 by default: half the bytes; :func:`agents.checkpoint.
load_model` copies them into a float32 model), the step, kind, training / fine-tuning config and metrics; drops
the optimizer state. Adds an ``export`` entry: the source path and its SHA-256, the weight dtype and the git
commit of the exporting tree. The output is written atomically and loads with ``weights_only=True``.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import torch

from agents.checkpoint import load_checkpoint, load_model, save_checkpoint
from raft_gym.files import sha256_file

KEEP = ("kind", "model_config", "model", "step", "epoch", "train_config", "metrics", "finetune")
DTYPES = {"float16": torch.float16, "bfloat16": torch.bfloat16, "float32": torch.float32}


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              check=True, cwd=Path(__file__).resolve().parent).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def export(source: Path, out: Path, dtype: str = "float16") -> Path:
    ckpt = load_checkpoint(source)
    state = {k: ckpt[k] for k in KEEP if k in ckpt}
    state["model"] = {k: (v.to(DTYPES[dtype]) if v.is_floating_point() else v) for k, v in ckpt["model"].items()}
    state["export"] = {"source": str(source), "source_sha256": sha256_file(source), "weights_dtype": dtype,
                       "commit": _commit()}
    save_checkpoint(out, state)
    load_model(out)                                         # the copy must load into the model it describes
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("source", type=Path, help="a training checkpoint (e.g. runs/pretrain/cpu_small/last.pt)")
    parser.add_argument("out", type=Path, help="the inference-only copy")
    parser.add_argument("--dtype", default="float16", choices=sorted(DTYPES), help="weight dtype of the copy")
    args = parser.parse_args(argv)
    out = export(args.source, args.out, args.dtype)
    print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB, weights {args.dtype}) from {args.source}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
