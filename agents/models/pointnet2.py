"""PointNet++ encoder in torch (no compiled extension; farthest-point sampling runs as a numba loop on the CPU):
farthest-point sampling, ball query, grouping, set abstraction and the global feature of a labelled point cloud.

The layout follows the MπNets encoder (Qi et al. 2017 single-scale grouping, as used by `pointnet2_ops`):
SA(M₁ centroids, r₁, k₁) → SA(M₂, r₂, k₂) → global SA (group all) → MLP head. Choices where the
reference is silent or where this implementation differs:

* Input features: the label (0 robot, 1 obstacle, 2 target gripper) as a 3-channel one-hot vector (MπNets feeds
  the raw label as one channel).
* Grouping: neighbour coordinates relative to their centroid, divided by the radius (so every scale sees O(1)
  inputs; `pointnet2_ops` leaves them unscaled), concatenated with the neighbour features. The global layer
  concatenates the absolute centroid coordinates with the features, as `GroupAll(use_xyz=True)` does.
* Set-abstraction MLPs: Linear + ReLU per layer (the 1×1 convolutions of the reference without batch norm,
  as MπNets builds them), max-pooled over the neighbours; evaluated on the distinct neighbours only (ragged
  pairs from :func:`ball_pairs`, max by ``segment_reduce``), which gives the reference's padded result exactly.
  The head is Linear → GroupNorm(16) → LeakyReLU per hidden layer, then a Linear to the feature (MπNets').
* FPS starts at point 0 (the reference's choice) unless a generator draws the start; ties go to the lowest
  index. The reference CUDA kernel also skips points of norm ≤ 1e-3; this one does not.
* Ball query: the first ``k`` points in index order with ‖p − c‖² < r², padded with the first hit (the
  reference rule); a centroid with no hit gets index 0 everywhere. Inside a set-abstraction layer the ball
  masks come out of the FPS loop, which computes every centroid's squared distances anyway.

Index computations (FPS, ball query) carry no gradient and run in float32 for half-precision inputs.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from numba import njit
from torch import Tensor, nn

from raft_gym.validate import check_int, check_positive

__all__ = ["farthest_point_sample", "ball_pairs", "ball_query", "gather_points", "SetAbstraction",
           "GlobalSetAbstraction", "PointNet2Encoder", "NUM_LABELS", "HEAD_GROUPS"]

NUM_LABELS = 3          # robot, obstacle, target gripper
HEAD_GROUPS = 16        # GroupNorm groups in the head (MπNets)
_PAIRS_PER_CHUNK = 1 << 18  # centroid × point pairs per step of the stand-alone ball query (bounds its memory)


def _check_xyz(xyz, name: str) -> None:
    if not isinstance(xyz, Tensor) or xyz.ndim != 3 or xyz.shape[-1] != 3 or not xyz.is_floating_point():
        raise ValueError(f"{name} must be a floating (B, P, 3) tensor, got "
                         f"{tuple(xyz.shape) if isinstance(xyz, Tensor) else type(xyz).__name__}")
    if not bool(torch.isfinite(xyz).all()):
        raise ValueError(f"{name} holds NaN or inf")


def _index_dtype(x: Tensor) -> Tensor:
    return x.float() if x.dtype in (torch.float16, torch.bfloat16) else x


def _fps(xyz: Tensor, num_samples: int, generator: torch.Generator | None, radius: float | None = None
         ) -> tuple[Tensor, Tensor | None]:
    """FPS indices (B, M) and, given ``radius``, the ball mask (M, B, P) of every centroid: the loop already
    computes ‖p − sᵢ‖² for all points, so the ball query costs one comparison per step. On the CPU a compiled
    loop (:func:`_fps_cpu`), elsewhere seven torch kernels per step (:func:`_fps_torch`): the same indices and
    masks bit for bit (the same float operations in the same order; tests/agents/test_models.py)."""
    B, P, _ = xyz.shape
    if generator is None:
        far = torch.zeros(B, 1, dtype=torch.long, device=xyz.device)
    else:
        far = torch.randint(P, (B, 1), generator=generator, device=generator.device).to(xyz.device)
    if xyz.device.type == "cpu":
        return _fps_cpu(_index_dtype(xyz), far, num_samples, radius)
    return _fps_torch(_index_dtype(xyz), far, num_samples, radius)


@njit(cache=True)
def _fps_kernel(x, y, z, start, r2, out, mask):
    """Coordinates x, y, z (B, P) each, start (B,), out (M, B), mask (M, B, P) or (0, 0, 0) for none; r2 in the
    coordinates' dtype. ‖p − s‖² = (dx² + dy²) + dz², as the torch loop rounds it."""
    with_mask = mask.shape[0] > 0
    dist = np.empty(x.shape[1], dtype=x.dtype)
    for b in range(x.shape[0]):
        dist[:] = np.inf
        far = start[b]
        for i in range(out.shape[0]):
            out[i, b] = far
            cx, cy, cz = x[b, far], y[b, far], z[b, far]
            for j in range(x.shape[1]):
                dx, dy, dz = x[b, j] - cx, y[b, j] - cy, z[b, j] - cz
                d = dx * dx + dy * dy + dz * dz
                if with_mask:
                    mask[i, b, j] = d < r2
                dist[j] = min(dist[j], d)
            far = np.argmax(dist)                                             # the first maximum


def _fps_cpu(xyz: Tensor, far: Tensor, num_samples: int, radius: float | None) -> tuple[Tensor, Tensor | None]:
    x, y, z = xyz.detach().permute(2, 0, 1).contiguous().numpy()              # (3, B, P)
    B, P = x.shape
    out = np.empty((num_samples, B), np.int64)
    mask = np.empty((num_samples, B, P) if radius is not None else (0, 0, 0), np.bool_)
    r2 = x.dtype.type(0.0 if radius is None else radius * radius)            # r² rounded to the points' dtype
    _fps_kernel(x, y, z, far[:, 0].numpy(), r2, out, mask)
    return torch.from_numpy(out).t(), None if radius is None else torch.from_numpy(mask)


def _fps_torch(xyz: Tensor, far: Tensor, num_samples: int, radius: float | None) -> tuple[Tensor, Tensor | None]:
    B, P, _ = xyz.shape
    pts = xyz.permute(2, 0, 1).contiguous()                                   # (3, B, P)
    out = torch.empty(num_samples, B, 1, dtype=torch.long, device=xyz.device)
    mask = None if radius is None else torch.empty(num_samples, B, P, dtype=torch.bool, device=xyz.device)
    dist = torch.full((B, P), float("inf"), dtype=pts.dtype, device=xyz.device)
    diff = torch.empty_like(pts)
    d = torch.empty_like(dist)
    best = torch.empty(B, 1, dtype=pts.dtype, device=xyz.device)
    inside = torch.empty_like(dist)
    far_xyz = far.expand(3, B, 1)                                             # a view: follows `far` in place
    dx, dy, dz = diff.unbind(0)
    for i in range(num_samples):
        out[i] = far
        torch.sub(pts, torch.gather(pts, 2, far_xyz), out=diff)
        diff.square_()
        torch.add(dx, dy, out=d).add_(dz)                                     # same rounding as _ball_mask
        if mask is not None:                                                  # via float: 3× faster on CPU
            mask[i].copy_(torch.lt(d, radius * radius, out=inside))
        torch.minimum(dist, d, out=dist)
        torch.max(dist, 1, keepdim=True, out=(best, far))
    return out.view(num_samples, B).t(), mask


@torch.no_grad()
def farthest_point_sample(xyz: Tensor, num_samples: int, generator: torch.Generator | None = None) -> Tensor:
    """Indices (B, M) of ``num_samples`` farthest points of ``xyz`` (B, P, 3).

    Greedy: s₀ = 0 (or uniform from ``generator``), sᵢ = argmaxₚ minⱼ<ᵢ ‖p − s_j‖²; ties take the lowest index.
    On the CPU a compiled loop over batch, centroids and points; elsewhere one loop over the M centroids,
    vectorised over batch and points (seven kernels per step); the same indices (:func:`_fps`).
    """
    _check_xyz(xyz, "xyz")
    return _fps(xyz, check_int("num_samples", num_samples, 1, xyz.shape[1]), generator)[0]


def _ball_mask(xyz: Tensor, centroids: Tensor, radius: float) -> Tensor:
    """(M, B, P) bool: ‖p − c‖² < r² by coordinate differences (the FPS kernel's rounding), chunked over M."""
    dtype = torch.promote_types(_index_dtype(xyz).dtype, _index_dtype(centroids).dtype)
    pts = xyz.to(dtype).permute(2, 0, 1).unsqueeze(1)                       # (3, 1, B, P)
    cen = centroids.to(dtype).permute(2, 1, 0).unsqueeze(-1)                # (3, M, B, 1)
    (B, P), M = xyz.shape[:2], centroids.shape[1]
    chunk = max(1, _PAIRS_PER_CHUNK // (B * P))
    mask = torch.empty(M, B, P, dtype=torch.bool, device=xyz.device)
    for s in range(0, M, chunk):
        sq = (pts - cen[:, s:s + chunk]).square_()
        torch.lt(sq[0] + sq[1] + sq[2], radius * radius, out=mask[s:s + chunk])
    return mask


def _hits(mask: Tensor, k: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Ball mask (M, B, P) → the first k hits of each centroid in index order as (seg, col, rank, lengths):
    seg = m·B + b ascending (one contiguous segment per centroid), col the point, rank its position in the
    segment, lengths (M·B,) the segment sizes."""
    M, B, P = mask.shape
    seg, col = mask.view(M * B, P).nonzero(as_tuple=True)                  # row-major ⇒ columns ascending
    counts = torch.bincount(seg, minlength=M * B)
    rank = torch.arange(seg.numel(), device=mask.device) - (counts.cumsum(0) - counts)[seg]
    keep = (rank < k).nonzero().squeeze(1)
    return seg[keep], col[keep], rank[keep], counts.clamp(max=k)


@torch.no_grad()
def ball_pairs(xyz: Tensor, centroids: Tensor, radius: float, num_neighbours: int
               ) -> tuple[Tensor, Tensor, Tensor]:
    """The ball query as ragged pairs (row, col, rank): row = b·M + m the centroid, col ∈ [0, P) one of its
    first ``num_neighbours`` points with ‖p − c‖² < r² in index order, rank its position among them."""
    _check_xyz(xyz, "xyz")
    _check_xyz(centroids, "centroids")
    if centroids.shape[0] != xyz.shape[0]:
        raise ValueError(f"centroids batch {centroids.shape[0]} must match xyz batch {xyz.shape[0]}")
    B, M = centroids.shape[:2]
    seg, col, rank, _ = _hits(_ball_mask(xyz, centroids, check_positive("radius", radius)), check_int("num_neighbours", num_neighbours, 1))
    return (seg % B) * M + torch.div(seg, B, rounding_mode="floor"), col, rank


def ball_query(xyz: Tensor, centroids: Tensor, radius: float, num_neighbours: int) -> Tensor:
    """Indices (B, M, k) into ``xyz`` (B, P, 3) of the first ``k`` points with ‖p − c‖² < r² of each centroid
    (B, M, 3), in index order, padded with the first hit (0 where there is none): the reference layout."""
    row, col, rank = ball_pairs(xyz, centroids, radius, num_neighbours)
    B, M = centroids.shape[:2]
    first = torch.zeros(B * M, dtype=torch.long, device=xyz.device)
    first[row[rank == 0]] = col[rank == 0]
    out = first.unsqueeze(1).repeat(1, num_neighbours)
    out[row, rank] = col
    return out.view(B, M, num_neighbours)


def gather_points(values: Tensor, idx: Tensor) -> Tensor:
    """values (B, P, C), idx (B, ...) long → (B, ..., C) with out[b, ...] = values[b, idx[b, ...]]."""
    B, P, C = values.shape
    flat = (idx + torch.arange(B, device=idx.device).view(B, *([1] * (idx.ndim - 1))) * P).reshape(-1)
    return values.reshape(B * P, C).index_select(0, flat).view(*idx.shape, C)


def _mlp(widths: Sequence[int]) -> nn.Sequential:
    layers = []
    for a, b in zip(widths[:-1], widths[1:]):
        layers += [nn.Linear(a, b), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


def _init_mlp(mlp: nn.Sequential, generator: torch.Generator | None, slope: float = 0.0) -> None:
    """He-uniform weights for (leaky) ReLU layers, zero biases; GroupNorm to the identity affine."""
    for layer in mlp:
        if isinstance(layer, nn.Linear):
            nn.init.kaiming_uniform_(layer.weight, a=slope, nonlinearity="leaky_relu", generator=generator)
            nn.init.zeros_(layer.bias)
        elif isinstance(layer, nn.GroupNorm):
            layer.reset_parameters()


class SetAbstraction(nn.Module):
    """Sample M centroids (FPS), group k neighbours within r, shared MLP, max-pool:
    (xyz (B, P, 3), features (B, P, C)) → (centroids (B, M, 3), features (B, M, mlp[-1]))."""

    def __init__(self, in_channels: int, num_centroids: int, radius: float, num_neighbours: int,
                 mlp: Sequence[int]):
        super().__init__()
        self.num_centroids, self.radius, self.num_neighbours = num_centroids, float(radius), num_neighbours
        self.mlp = _mlp([in_channels + 3, *mlp])
        self.reset_parameters()

    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        _init_mlp(self.mlp, generator)

    def forward(self, xyz: Tensor, features: Tensor, generator: torch.Generator | None = None):
        """The MLP runs once per (centroid, distinct neighbour) pair and is max-pooled per centroid
        (``segment_reduce``): the reference's padding repeats the first hit, which cannot change a max, so this
        is the same function without the padded rows (most of them for sparse balls). No ball is empty: each
        centroid is a point of the cloud at distance exactly 0."""
        (B, P, _), M = xyz.shape, self.num_centroids
        idx, mask = _fps(xyz, M, generator, self.radius)
        centroids = gather_points(xyz, idx)
        seg, col, _, lengths = _hits(mask, self.num_neighbours)
        b = seg % B
        point, centroid = b * P + col, b * M + torch.div(seg, B, rounding_mode="floor")
        rel = xyz.reshape(B * P, 3).index_select(0, point) - centroids.reshape(B * M, 3).index_select(0, centroid)
        grouped = torch.cat([rel / self.radius, features.reshape(B * P, -1).index_select(0, point)], dim=-1)
        pooled = torch.segment_reduce(self.mlp(grouped), "max", lengths=lengths, axis=0, unsafe=True)
        return centroids, pooled.view(M, B, -1).transpose(0, 1)


class GlobalSetAbstraction(nn.Module):
    """Group all: shared MLP on (xyz, features) of every point, max-pooled → (B, mlp[-1])."""

    def __init__(self, in_channels: int, mlp: Sequence[int]):
        super().__init__()
        self.mlp = _mlp([in_channels + 3, *mlp])
        self.reset_parameters()

    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        _init_mlp(self.mlp, generator)

    def forward(self, xyz: Tensor, features: Tensor) -> Tensor:
        return self.mlp(torch.cat([xyz, features], dim=-1)).amax(dim=1)


class PointNet2Encoder(nn.Module):
    """Labelled cloud (B, P, 4) = xyz + label → global feature (B, feature_dim).

    ``sa1`` / ``sa2`` are (num_centroids, radius, num_neighbours, mlp widths); ``global_mlp`` the widths of the
    group-all layer; ``head`` the hidden widths of the head (each divisible by 16 for its GroupNorm).
    """

    def __init__(self, sa1: tuple, sa2: tuple, global_mlp: Sequence[int], head: Sequence[int], feature_dim: int):
        super().__init__()
        self.sa1 = SetAbstraction(NUM_LABELS, *sa1)
        self.sa2 = SetAbstraction(sa1[3][-1], *sa2)
        self.global_sa = GlobalSetAbstraction(sa2[3][-1], global_mlp)
        layers, width = [], global_mlp[-1]
        for h in head:
            layers += [nn.Linear(width, h), nn.GroupNorm(HEAD_GROUPS, h), nn.LeakyReLU(inplace=True)]
            width = h
        self.head = nn.Sequential(*layers, nn.Linear(width, feature_dim))
        self.reset_parameters()

    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        """He-uniform weights (ReLU in the SA layers, LeakyReLU(0.01) in the head), zero biases."""
        for sa in (self.sa1, self.sa2, self.global_sa):
            sa.reset_parameters(generator)
        _init_mlp(self.head, generator, slope=0.01)

    def forward(self, points: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """``points`` (B, P, 4) with labels in {0, 1, 2} (checked by the caller); ``generator`` draws the FPS
        start points of both SA layers (None: start at index 0, deterministic)."""
        xyz = points[..., :3].contiguous()
        features = F.one_hot(points[..., 3].long(), NUM_LABELS).to(points.dtype)
        xyz, features = self.sa1(xyz, features, generator)
        xyz, features = self.sa2(xyz, features, generator)
        return self.head(self.global_sa(xyz, features))
