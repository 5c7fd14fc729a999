"""The NeurRAFT network: PointNet++ scene encoder + AdaLN long-skip transformer over the N anchor tokens.

    feature = encode(points)                               # (B, P, 4) → (B, feature_dim), once per scene
    x1_hat  = model(x_t, t, feature)                        # (B, N, 7), (B, N), (B, F) → (B, N, 7)

Anchors are in normalised joint space (``raft_gym.robot.normalize_joints``); the output is the x1-prediction
(clean anchors, Li & He 2025), from which the flow velocity is (x̂₁ − x_t)/(1 − t) (``agents.flow``).

Token i: hᵢ = W_in x_t,i + pᵢ (learned positional embedding pᵢ, N fixed by the config).
Condition of token i: cᵢ = W_f·feature + TimeMLP(sinusoid(1000·tᵢ)), so each anchor is modulated by its own flow
time (the pinned endpoints carry t = 1); the modulations are computed once per distinct (sample, t).
Backbone and output layer: :mod:`agents.models.transformer` (skips 1↔5 and 2↔4 for the paper's 5 layers).
Initialisation (DiT): xavier-uniform linears, N(0, 0.02²) positional and time-MLP weights, zero adaLN and
output layers (a fresh model predicts x̂₁ = 0); He-uniform encoder. ``generator`` makes it reproducible.

Inputs are moved to the parameters' device and dtype; shapes and values are checked (ValueError).
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields

import torch
from torch import Tensor, nn

from agents.models.pointnet2 import HEAD_GROUPS, PointNet2Encoder
from agents.models.transformer import FinalLayer, LongSkipTransformer, TimestepEmbedder, init_linear
from raft_gym.validate import check_int, check_number, check_positive

__all__ = ["FlowModelConfig", "AnchorFlowModel", "NUM_JOINTS"]

NUM_JOINTS = 7
_WIDTHS = ("sa1_mlp", "sa2_mlp", "global_mlp", "head_mlp")


@dataclass(frozen=True)
class FlowModelConfig:
    """Network sizes. Defaults = the paper (``paper()``): d 512, 5 layers with skips 1↔5 / 2↔4, 8 heads, FFN 1024,
    dropout 0.2, 2048-d feature from 2048 robot + 4096 obstacle points. The PointNet++ sizes are MπNets':
    SA(512 centroids, r 0.05 m, k 128, 64-64-64), SA(128, r 0.3 m, k 128, 128-128-256), global 512-512-1024,
    head 4096-2048 (GroupNorm(16) + LeakyReLU) → feature. ``head_mlp`` may be empty (one Linear to the feature).
    """
    num_anchors: int = 8
    d_model: int = 512
    num_layers: int = 5
    num_heads: int = 8
    ffn_dim: int = 1024
    dropout: float = 0.2
    feature_dim: int = 2048
    num_robot_points: int = 2048
    num_obstacle_points: int = 4096
    sa1_centroids: int = 512
    sa1_radius: float = 0.05
    sa1_neighbours: int = 128
    sa1_mlp: tuple = (64, 64, 64)
    sa2_centroids: int = 128
    sa2_radius: float = 0.3
    sa2_neighbours: int = 128
    sa2_mlp: tuple = (128, 128, 256)
    global_mlp: tuple = (512, 512, 1024)
    head_mlp: tuple = (4096, 2048)

    @classmethod
    def paper(cls) -> FlowModelConfig:
        return cls()

    @classmethod
    def cpu_small(cls) -> FlowModelConfig:
        """Sized to pretrain on a 2-core CPU: 512 robot + 1024 obstacle points, d 128, feature 256.

        With 4× fewer points than the paper the first radius grows to 0.1 m so a ball still holds ~10 robot
        points. No dropout: a model this small trained for an hour underfits, and on a CPU the dropout masks
        cost ~15 % of a step. Training step timings: benchmarks/bench_models.py."""
        return cls(d_model=128, num_layers=5, num_heads=4, ffn_dim=256, dropout=0.0, feature_dim=256,
                   num_robot_points=512, num_obstacle_points=1024,
                   sa1_centroids=128, sa1_radius=0.1, sa1_neighbours=32, sa1_mlp=(16, 16, 32),
                   sa2_centroids=32, sa2_radius=0.3, sa2_neighbours=32, sa2_mlp=(32, 64),
                   global_mlp=(128, 256), head_mlp=())

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in _WIDTHS:
                value = _widths(f.name, value, allow_empty=f.name == "head_mlp")
            elif f.type in ("int", int):
                value = check_int(f.name, value, 2 if f.name == "num_anchors" else 1)
            elif f.name == "dropout":
                if check_number(f.name, value, 0.0) >= 1.0:
                    raise ValueError(f"dropout must be in [0, 1), got {value!r}")
                value = float(value)
            else:
                value = check_positive(f.name, value)
            object.__setattr__(self, f.name, value)
        if self.d_model % self.num_heads:
            raise ValueError(f"d_model ({self.d_model}) must be divisible by num_heads ({self.num_heads})")
        if any(w % HEAD_GROUPS for w in self.head_mlp):
            raise ValueError(f"head_mlp widths must be multiples of {HEAD_GROUPS} (GroupNorm), got {self.head_mlp}")
        if self.sa1_centroids > self.num_robot_points + self.num_obstacle_points:
            raise ValueError(f"sa1_centroids ({self.sa1_centroids}) must not exceed num_robot_points + "
                             f"num_obstacle_points ({self.num_robot_points + self.num_obstacle_points})")
        if self.sa2_centroids > self.sa1_centroids:
            raise ValueError(f"sa2_centroids ({self.sa2_centroids}) must not exceed sa1_centroids "
                             f"({self.sa1_centroids})")

    def to_dict(self) -> dict:
        """Plain ints / floats / lists (loadable with ``torch.load(weights_only=True)``, YAML, JSON)."""
        return {f.name: list(v) if isinstance(v := getattr(self, f.name), tuple) else v for f in fields(self)}

    @classmethod
    def from_dict(cls, d: Mapping) -> FlowModelConfig:
        """Inverse of :meth:`to_dict`; missing keys take the defaults, unknown keys raise ValueError."""
        if not isinstance(d, Mapping):
            raise ValueError(f"FlowModelConfig.from_dict needs a mapping, got {type(d).__name__}")
        unknown = sorted(set(d) - {f.name for f in fields(cls)})
        if unknown:
            raise ValueError(f"unknown FlowModelConfig keys: {unknown}")
        return cls(**d)


def _widths(name: str, value, allow_empty: bool) -> tuple:
    if isinstance(value, (str, bytes)) or not isinstance(value, (tuple, list)):
        raise ValueError(f"{name} must be a list of positive ints, got {value!r}")
    widths = tuple(check_int(f"{name}[{i}]", w, 1) for i, w in enumerate(value))
    if not widths and not allow_empty:
        raise ValueError(f"{name} must not be empty")
    return widths


def _shape(x: Tensor) -> tuple:
    return tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__


class AnchorFlowModel(nn.Module):
    """x1-prediction network f_θ(x_t, c, t) of NeurRAFT (module docstring)."""

    def __init__(self, cfg: FlowModelConfig, generator: torch.Generator | None = None):
        super().__init__()
        if not isinstance(cfg, FlowModelConfig):
            raise ValueError(f"cfg must be a FlowModelConfig, got {type(cfg).__name__}")
        self.cfg = cfg
        d = cfg.d_model
        self.encoder = PointNet2Encoder(
            (cfg.sa1_centroids, cfg.sa1_radius, cfg.sa1_neighbours, cfg.sa1_mlp),
            (cfg.sa2_centroids, cfg.sa2_radius, cfg.sa2_neighbours, cfg.sa2_mlp),
            cfg.global_mlp, cfg.head_mlp, cfg.feature_dim)
        self.input_proj = nn.Linear(NUM_JOINTS, d)
        self.pos_embed = nn.Parameter(torch.zeros(1, cfg.num_anchors, d))
        self.feature_proj = nn.Linear(cfg.feature_dim, d)
        self.time_embed = TimestepEmbedder(d)
        self.backbone = LongSkipTransformer(d, cfg.num_layers, cfg.num_heads, cfg.ffn_dim, cfg.dropout)
        self.final = FinalLayer(d, NUM_JOINTS)
        self.reset_parameters(generator)

    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        self.encoder.reset_parameters(generator)
        init_linear(self.input_proj, "xavier", generator)
        init_linear(self.feature_proj, "xavier", generator)
        nn.init.normal_(self.pos_embed, std=0.02, generator=generator)
        self.time_embed.reset_parameters(generator)
        self.backbone.reset_parameters(generator)
        self.final.reset_parameters(generator)

    def _like_params(self, x: Tensor) -> Tensor:
        p = self.pos_embed
        return x.to(device=p.device, dtype=p.dtype)

    def encode(self, points: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """Labelled cloud (B, P, 4) (xyz + label ∈ {0, 1, 2}) → scene feature (B, feature_dim).

        ``generator`` draws the FPS start points (default: index 0, deterministic). P ≥ sa1_centroids."""
        if (not isinstance(points, Tensor) or points.ndim != 3 or points.shape[-1] != 4
                or not points.is_floating_point()):
            raise ValueError(f"points must be a floating (B, P, 4) tensor (xyz + label), got {_shape(points)}")
        if points.shape[1] < self.cfg.sa1_centroids:
            raise ValueError(f"points must hold at least sa1_centroids = {self.cfg.sa1_centroids} points, "
                             f"got P = {points.shape[1]}")
        points = self._like_params(points)
        label = points[..., 3]
        valid_label = (label == 0) | (label == 1) | (label == 2)
        if not bool(torch.isfinite(points).all() & valid_label.all()):
            if not bool(torch.isfinite(points).all()):
                raise ValueError("points hold NaN or inf")
            raise ValueError(f"points[..., 3] must be a label in {{0, 1, 2}} (robot, obstacle, target), got "
                             f"{label[~valid_label].unique()[:5].tolist()}")
        return self.encoder(points, generator)

    def forward(self, x_t: Tensor, t: Tensor, feature: Tensor) -> Tensor:
        """x_t (B, N, 7) normalised noisy anchors, t (B, N) per-anchor flow time in [0, 1], feature (B, F)
        → x̂₁ (B, N, 7) normalised clean anchors."""
        N, F_dim = self.cfg.num_anchors, self.cfg.feature_dim
        if not isinstance(x_t, Tensor) or x_t.ndim != 3 or x_t.shape[1:] != (N, NUM_JOINTS):
            raise ValueError(f"x_t must have shape (B, {N}, {NUM_JOINTS}), got {_shape(x_t)}")
        B = x_t.shape[0]
        if not isinstance(t, Tensor) or t.shape != (B, N):
            raise ValueError(f"t must have shape (B, N) = ({B}, {N}), got {_shape(t)}")
        if not isinstance(feature, Tensor) or feature.shape != (B, F_dim):
            raise ValueError(f"feature must have shape (B, feature_dim) = ({B}, {F_dim}), got {_shape(feature)}")
        x_t, t, feature = self._like_params(x_t), self._like_params(t), self._like_params(feature)
        finite = [torch.isfinite(v).all() for v in (x_t, t, feature)]
        t_ok = (t >= 0).all() & (t <= 1).all()
        if not bool(torch.stack([*finite, t_ok]).all()):
            for name, ok in zip(("x_t", "t", "feature"), finite):
                if not bool(ok):
                    raise ValueError(f"{name} holds NaN or inf")
            raise ValueError(f"t must lie in [0, 1], got range [{t.min().item()}, {t.max().item()}]")
        h = self.input_proj(x_t) + self.pos_embed
        c, index = self.conditions(t, feature)
        return self.final(self.backbone(h, c, index), c, index)

    def conditions(self, t: Tensor, feature: Tensor) -> tuple[Tensor, Tensor]:
        """The distinct conditions c (U, d) over the (sample, t) pairs and each token's row index (B, N).

        Tokens of one sample with equal flow times (all interior anchors, and the two pinned endpoints) share
        their condition, so the adaLN modulations run on ~2 rows per sample instead of N (exact: equal inputs)."""
        B, N = t.shape
        times, rank = torch.unique(t.reshape(-1), return_inverse=True)  # sorted distinct flow times
        sample = torch.arange(B, device=t.device).repeat_interleave(N)
        keys, index = torch.unique(sample * len(times) + rank, return_inverse=True)  # (sample, t) in lexical order
        c = self.feature_proj(feature).index_select(0, keys // len(times)) + self.time_embed(times[keys % len(times)])
        return c, index.view(B, N)
