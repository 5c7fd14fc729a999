"""AdaLN-modulated transformer with U-ViT long skips, the backbone of the anchor flow model.

* :func:`timestep_embedding` / :class:`TimestepEmbedder`: sinusoidal embedding of the flow time, then an MLP
  (DiT). The time t ∈ [0, 1] is scaled by 1000 first, so the 10⁴ max period resolves it like DiT's integer steps.
* :class:`AdaLNBlock`: DiT's adaLN-Zero block with a per-token condition c (B, N, d):
  (β₁, γ₁, α₁, β₂, γ₂, α₂) = W·SiLU(c) + b with W, b zero at initialisation, and
  h ← h + α₁ ⊙ Drop(Attn(LN(h) ⊙ (1 + γ₁) + β₁)),  h ← h + α₂ ⊙ Drop(FFN(LN(h) ⊙ (1 + γ₂) + β₂)),
  so a fresh block is the identity. Dropout as in ``nn.TransformerEncoderLayer``: on the attention weights, the
  FFN hidden layer and each residual branch. FFN = Linear → GELU(tanh) → Dropout → Linear.
* :class:`LongSkipTransformer`: L blocks; the first ⌊L/2⌋ are "shallow", a middle block exists when L is odd,
  and the last ⌊L/2⌋ are "deep". Deep block j (0-based) takes Linear([h, s]) (2d → d) where s is the output of
  shallow block ⌊L/2⌋ − 1 − j (U-ViT). L = 5: 1↔5, 2↔4 with block 3 in the middle; L = 4: 1↔4, 2↔3; L = 1: no skip.
* :class:`FinalLayer`: adaLN (shift, scale; zero-initialised) → Linear to the output (zero-initialised, DiT).
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["timestep_embedding", "TimestepEmbedder", "AdaLNBlock", "LongSkipTransformer", "FinalLayer",
           "init_linear", "modulate", "TIME_SCALE", "FREQUENCY_DIM"]

TIME_SCALE = 1000.0     # t ∈ [0, 1] → [0, 1000] before the sinusoids (DiT's step range)
FREQUENCY_DIM = 256     # sinusoidal embedding width (DiT)


def timestep_embedding(t: Tensor, dim: int = FREQUENCY_DIM, max_period: float = 10000.0) -> Tensor:
    """t (...) → (..., dim) = [cos(s·ωₖ), sin(s·ωₖ)], s = 1000·t, ωₖ = max_period^(−k/(dim/2)), k < dim/2."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=t.dtype, device=t.device) / half)
    args = (TIME_SCALE * t).unsqueeze(-1) * freqs
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    return F.pad(emb, (0, dim % 2))


def modulate(x: Tensor, shift: Tensor, scale: Tensor) -> Tensor:
    return x * (1 + scale) + shift


def _per_token(values: Tensor, index: Tensor | None) -> Tensor:
    """(B, N, k) as given, or rows (U, k) of distinct conditions spread to the tokens by index (B, N).

    ``index_select`` rather than ``values[index]``: the same rows, ~10× faster on CPU forward and backward."""
    if index is None:
        return values
    return values.index_select(0, index.reshape(-1)).view(*index.shape, values.shape[-1])


def init_linear(layer: nn.Linear, kind: str, generator: torch.Generator | None = None) -> None:
    """DiT initialisation, bias zero: ``"xavier"`` (uniform), ``"normal"`` (std 0.02) or ``"zero"``."""
    if kind == "xavier":
        nn.init.xavier_uniform_(layer.weight, generator=generator)
    elif kind == "normal":
        nn.init.normal_(layer.weight, std=0.02, generator=generator)
    else:
        nn.init.zeros_(layer.weight)
    nn.init.zeros_(layer.bias)


class TimestepEmbedder(nn.Module):
    """Flow time t (...) → (..., d_model): sinusoids → Linear → SiLU → Linear."""

    def __init__(self, d_model: int, frequency_dim: int = FREQUENCY_DIM):
        super().__init__()
        self.frequency_dim = frequency_dim
        self.mlp = nn.Sequential(nn.Linear(frequency_dim, d_model), nn.SiLU(), nn.Linear(d_model, d_model))
        self.reset_parameters()

    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        init_linear(self.mlp[0], "normal", generator)
        init_linear(self.mlp[2], "normal", generator)

    def forward(self, t: Tensor) -> Tensor:
        return self.mlp(timestep_embedding(t, self.frequency_dim))


class AdaLNBlock(nn.Module):
    """Self-attention + FFN, each modulated per token by shift / scale / gate from the condition c (B, N, d)."""

    def __init__(self, d_model: int, num_heads: int, ffn_dim: int, dropout: float):
        super().__init__()
        self.num_heads, self.dropout = num_heads, dropout
        self.norm1 = nn.LayerNorm(d_model, elementwise_affine=False, eps=1e-6)
        self.qkv = nn.Linear(d_model, 3 * d_model)
        self.proj = nn.Linear(d_model, d_model)
        self.norm2 = nn.LayerNorm(d_model, elementwise_affine=False, eps=1e-6)
        self.ffn = nn.Sequential(nn.Linear(d_model, ffn_dim), nn.GELU(approximate="tanh"), nn.Dropout(dropout),
                                 nn.Linear(ffn_dim, d_model))
        self.drop = nn.Dropout(dropout)
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(d_model, 6 * d_model))
        self.reset_parameters()

    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        """Xavier-uniform weights, zero biases; the modulation output layer zero (adaLN-Zero)."""
        for layer in (self.qkv, self.proj, self.ffn[0], self.ffn[3]):
            init_linear(layer, "xavier", generator)
        init_linear(self.modulation[1], "zero")

    def attention(self, x: Tensor) -> Tensor:
        B, N, D = x.shape
        q, k, v = self.qkv(x).view(B, N, 3, self.num_heads, D // self.num_heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(q, k, v, dropout_p=self.dropout if self.training else 0.0)
        return self.proj(out.transpose(1, 2).reshape(B, N, D))

    def forward(self, x: Tensor, c: Tensor, index: Tensor | None = None) -> Tensor:
        """x (B, N, d); c (B, N, d) per-token conditions, or (U, d) distinct conditions with ``index`` (B, N)
        the row of each token (the modulation then runs once per distinct condition)."""
        shift1, scale1, gate1, shift2, scale2, gate2 = _per_token(self.modulation(c), index).chunk(6, dim=-1)
        x = x + gate1 * self.drop(self.attention(modulate(self.norm1(x), shift1, scale1)))
        return x + gate2 * self.drop(self.ffn(modulate(self.norm2(x), shift2, scale2)))


class LongSkipTransformer(nn.Module):
    """``num_layers`` AdaLN blocks with long skips from the shallow half to the deep half (module docstring)."""

    def __init__(self, d_model: int, num_layers: int, num_heads: int, ffn_dim: int, dropout: float):
        super().__init__()
        half = num_layers // 2
        block = lambda: AdaLNBlock(d_model, num_heads, ffn_dim, dropout)  # noqa: E731
        self.shallow = nn.ModuleList(block() for _ in range(half))
        self.middle = nn.ModuleList(block() for _ in range(num_layers % 2))
        self.deep = nn.ModuleList(block() for _ in range(half))
        self.skips = nn.ModuleList(nn.Linear(2 * d_model, d_model) for _ in range(half))
        self.reset_parameters()

    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        for blk in self.blocks:
            blk.reset_parameters(generator)
        for skip in self.skips:
            init_linear(skip, "xavier", generator)

    @property
    def blocks(self) -> list[AdaLNBlock]:
        """The blocks in execution order (layer 1 … L)."""
        return [*self.shallow, *self.middle, *self.deep]

    def forward(self, h: Tensor, c: Tensor, index: Tensor | None = None) -> Tensor:
        """h (B, N, d); c and ``index`` as in :meth:`AdaLNBlock.forward`."""
        shallow_outputs = []
        for blk in self.shallow:
            h = blk(h, c, index)
            shallow_outputs.append(h)
        for blk in self.middle:
            h = blk(h, c, index)
        for blk, skip in zip(self.deep, self.skips):
            h = blk(skip(torch.cat([h, shallow_outputs.pop()], dim=-1)), c, index)
        return h


class FinalLayer(nn.Module):
    """LN(h) ⊙ (1 + γ) + β with (β, γ) = W·SiLU(c) + b, then Linear to ``out_dim``."""

    def __init__(self, d_model: int, out_dim: int):
        super().__init__()
        self.norm = nn.LayerNorm(d_model, elementwise_affine=False, eps=1e-6)
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(d_model, 2 * d_model))
        self.linear = nn.Linear(d_model, out_dim)
        self.reset_parameters()

    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        """Zero modulation and zero output layer: a fresh model predicts 0 (DiT)."""
        init_linear(self.modulation[1], "zero")
        init_linear(self.linear, "zero")

    def forward(self, h: Tensor, c: Tensor, index: Tensor | None = None) -> Tensor:
        shift, scale = _per_token(self.modulation(c), index).chunk(2, dim=-1)
        return self.linear(modulate(self.norm(h), shift, scale))
