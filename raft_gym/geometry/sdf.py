"""Exact batched signed distance from points / spheres to oriented cuboids and capped cylinders.

Sign convention: negative inside (minus the distance to the nearest face), the Euclidean distance outside.
With local coordinates ``l = Rᵀ (p − c)`` of a point in a primitive's frame:

* cuboid, half sides ``h``: ``q = |l| − h``; ``sdf = ‖max(q, 0)‖ + min(maxₖ qₖ, 0)``;
* cylinder along local z, radius ``r``, height ``H``: ``d = (‖l_xy‖ − r, |l_z| − H/2)``;
  ``sdf = ‖max(d, 0)‖ + min(max(d₁, d₂), 0)``.

Each primitive's value is ``o + i`` with an outside part ``o ≥ 0`` and an inside part ``i ≤ 0`` of which at most
one is non-zero, so the minimum over a scene is ``min(minₚ mₚ, 0) + sqrt(minₚ oₚ²)`` (``mₚ`` the max above):
the scene kernel reduces squared outside distances and takes one square root per point.
Quaternions are (w, x, y, z) and are normalised here; dtype and device follow the points.

Speed (see :func:`benchmark_sdf`): on a CPU shared with other busy processes, torch's default OpenMP workers
spin-wait for a descheduled peer at every op and two threads ran ~50× slower than one here; run such jobs with
``OMP_WAIT_POLICY=PASSIVE`` or ``torch.set_num_threads(1)``.
"""
from __future__ import annotations

import time
from typing import NamedTuple

import torch

from raft_gym.scene.primitives import Primitives, quat_to_matrix
from raft_gym.validate import check_int

__all__ = ["cuboid_sdf", "cylinder_sdf", "scene_sdf", "sphere_sdf", "prepare_scene", "PreparedScene",
           "benchmark_sdf", "DEFAULT_CHUNK_SIZE"]

#: Points per tile in :func:`scene_sdf` by device type: on CPU ~2-8k keeps a tile's temporaries in a core's
#: L2 cache; on a GPU large tiles amortise the kernel launches.
DEFAULT_CHUNK_SIZE = {"cpu": 4096, "cuda": 1 << 18}


# ---------------------------------------------------------------------------------------------- validation
def _check(name: str, x, trailing: tuple[int, ...], like: torch.Tensor | None = None) -> torch.Tensor:
    """``x`` as a float32/float64 tensor (on ``like``'s dtype and device if given) with the given trailing
    shape and finite values; ValueError naming ``name`` otherwise."""
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if like is not None:
        x = x.to(device=like.device, dtype=like.dtype)
    if x.dtype not in (torch.float32, torch.float64):
        raise ValueError(f"{name} must be float32 or float64, got {x.dtype}")
    n = len(trailing)
    if x.ndim < n or tuple(x.shape[x.ndim - n:]) != trailing:
        want = "(..., " + ", ".join(str(t) for t in trailing) + ")" if n else "(...)"
        raise ValueError(f"{name} must have shape {want}, got {tuple(x.shape)}")
    if not torch.isfinite(x).all():
        raise ValueError(f"{name} contains NaN or inf")
    return x


def _check_sizes(name: str, x: torch.Tensor) -> None:
    if (x < 0).any():
        raise ValueError(f"{name} must be >= 0")


def _rotations(quats: torch.Tensor, name: str) -> torch.Tensor:
    """(..., 4) quaternions → (..., 3, 3) rotation matrices, after normalisation."""
    norm = torch.linalg.vector_norm(quats, dim=-1, keepdim=True)
    if (norm < 1e-12).any():
        raise ValueError(f"{name} must be non-zero quaternions (w, x, y, z)")
    return quat_to_matrix(quats / norm)


def _local(points: torch.Tensor, centers: torch.Tensor, quats: torch.Tensor, name: str) -> torch.Tensor:
    """Points (..., P, 3) in the frames of N primitives (..., N, 3)/(..., N, 4) → (..., P, N, 3), one matmul."""
    rt = _rotations(quats, name).transpose(-1, -2)                    # (..., N, 3, 3) = Rᵀ
    n = centers.shape[-2]
    w = rt.reshape(*rt.shape[:-3], 3 * n, 3)                           # rows (N·3) of Rᵀ
    bias = (rt @ centers.unsqueeze(-1)).reshape(*rt.shape[:-3], 1, 3 * n)
    return (points @ w.transpose(-1, -2) - bias).unflatten(-1, (n, 3))


# ---------------------------------------------------------------------------------------------- per primitive
def cuboid_sdf(points: torch.Tensor, centers: torch.Tensor, dims: torch.Tensor, quats: torch.Tensor) -> torch.Tensor:
    """Signed distance (..., P, C) from points (..., P, 3) to C oriented boxes.

    ``centers`` (..., C, 3), full side lengths ``dims`` (..., C, 3), ``quats`` (..., C, 4) (w, x, y, z);
    leading dimensions broadcast. Intermediate memory O(P·C·3).
    """
    points = _check("points", points, (3,))
    centers = _check("centers", centers, (3,), points)
    dims = _check("dims", dims, (3,), points)
    quats = _check("quats", quats, (4,), points)
    _check_sizes("dims", dims)
    if centers.shape[:-1] != dims.shape[:-1] or centers.shape[:-1] != quats.shape[:-1]:
        raise ValueError(f"centers {tuple(centers.shape)}, dims {tuple(dims.shape)} and quats "
                         f"{tuple(quats.shape)} must agree on (..., C)")
    q = _local(points, centers, quats, "quats").abs() - 0.5 * dims.unsqueeze(-3)
    outside = torch.linalg.vector_norm(q.clamp_min(0), dim=-1)
    return outside + q.amax(-1).clamp_max(0)


def cylinder_sdf(points: torch.Tensor, centers: torch.Tensor, radii: torch.Tensor, heights: torch.Tensor,
                 quats: torch.Tensor) -> torch.Tensor:
    """Signed distance (..., P, Y) from points (..., P, 3) to Y capped cylinders (axis = local z).

    ``centers`` (..., Y, 3), ``radii`` (..., Y), full ``heights`` (..., Y), ``quats`` (..., Y, 4);
    leading dimensions broadcast. Intermediate memory O(P·Y·3).
    """
    points = _check("points", points, (3,))
    centers = _check("centers", centers, (3,), points)
    radii = _check("radii", radii, (), points)
    heights = _check("heights", heights, (), points)
    quats = _check("quats", quats, (4,), points)
    _check_sizes("radii", radii)
    _check_sizes("heights", heights)
    if not (centers.shape[:-1] == radii.shape == heights.shape == quats.shape[:-1]):
        raise ValueError(f"centers {tuple(centers.shape)}, radii {tuple(radii.shape)}, heights "
                         f"{tuple(heights.shape)} and quats {tuple(quats.shape)} must agree on (..., Y)")
    loc = _local(points, centers, quats, "quats")
    d = torch.stack([torch.linalg.vector_norm(loc[..., :2], dim=-1) - radii.unsqueeze(-2),
                     loc[..., 2].abs() - 0.5 * heights.unsqueeze(-2)], dim=-1)
    return torch.linalg.vector_norm(d.clamp_min(0), dim=-1) + d.amax(-1).clamp_max(0)


# ---------------------------------------------------------------------------------------------- scene
class PreparedScene(NamedTuple):
    """All K = C + Y primitive frames of a Primitives batch (G = prod(batch shape), 1 for one scene), in the
    layout of the scene kernel; build once with :func:`prepare_scene` to query the same scenes many times.

    ``w`` (G, 3K, 4): row ``3k + i`` = [row i of Rₖᵀ | −(Rₖᵀcₖ)ᵢ], acting on homogeneous points;
    ``offset`` (3K, G, 1): cuboid half sides, (0, 0, H/2) for cylinders, −big for ignored cuboids;
    ``radius`` (Y, G, 1), −big for ignored cylinders; ``valid`` (G,): the scene has a valid primitive.
    """

    w: torch.Tensor
    offset: torch.Tensor
    radius: torch.Tensor
    valid: torch.Tensor
    num_cuboids: int
    num_cylinders: int
    batch_shape: torch.Size

    def to(self, device=None, dtype=None) -> "PreparedScene":
        return self._replace(w=self.w.to(device, dtype), offset=self.offset.to(device, dtype),
                             radius=self.radius.to(device, dtype), valid=self.valid.to(device))


def prepare_scene(prims: Primitives, dtype: torch.dtype | None = None, device=None) -> PreparedScene:
    """Frames of ``prims`` for :func:`scene_sdf` / :func:`sphere_sdf` (dtype, device default to the prims').

    Primitives with mask False or a zero size are ignored. Rotation entries are built as contiguous (G, K)
    planes (per-quaternion strided ops are ~10× slower for many scenes).
    """
    if not isinstance(prims, Primitives):
        raise ValueError(f"prims must be a Primitives, got {type(prims).__name__}")
    dtype = prims.dtype if dtype is None else dtype
    if dtype not in (torch.float32, torch.float64):
        raise ValueError(f"dtype must be float32 or float64, got {dtype}")
    prims = prims.to(device=device, dtype=dtype) if (dtype != prims.dtype or device is not None) else prims
    device = prims.device
    big = 1e18 if dtype == torch.float32 else 1e150   # big² stays finite, so ignored terms never win a min
    G, C, Y = prims.batch_shape.numel(), prims.cuboid_mask.shape[-1], prims.cylinder_mask.shape[-1]
    cub_ok = (prims.cuboid_mask & (prims.cuboid_dims > 0).all(-1)).reshape(G, C)
    cyl_ok = (prims.cylinder_mask & (prims.cylinder_radii > 0) & (prims.cylinder_heights > 0)).reshape(G, Y)
    qw, qx, qy, qz = torch.cat([prims.cuboid_quats, prims.cylinder_quats], -2).reshape(G, C + Y, 4) \
        .permute(2, 0, 1).contiguous()                                              # (G, K) planes
    norm = (qw * qw + qx * qx + qy * qy + qz * qz).sqrt_()
    if (norm < 1e-12).any():
        raise ValueError("Primitives quaternions must be non-zero")
    qw, qx, qy, qz = qw / norm, qx / norm, qy / norm, qz / norm
    cx, cy, cz = torch.cat([prims.cuboid_centers, prims.cylinder_centers], -2).reshape(G, C + Y, 3) \
        .permute(2, 0, 1).contiguous()
    rt = [[1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy + qw * qz), 2 * (qx * qz - qw * qy)],   # rows of Rᵀ
          [2 * (qx * qy - qw * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz + qw * qx)],
          [2 * (qx * qz + qw * qy), 2 * (qy * qz - qw * qx), 1 - 2 * (qx * qx + qy * qy)]]
    planes = [p for a, b, c in rt for p in (a, b, c, -(a * cx + b * cy + c * cz))]
    w = torch.stack(planes).permute(1, 2, 0).reshape(G, 3 * (C + Y), 4)
    half = torch.where(cub_ok.unsqueeze(-1), 0.5 * prims.cuboid_dims.reshape(G, C, 3), -big)
    cyl_off = torch.zeros(G, Y, 3, dtype=dtype, device=device)
    cyl_off[..., 2] = 0.5 * prims.cylinder_heights.reshape(G, Y)
    offset = torch.cat([half, cyl_off], 1).reshape(G, 3 * (C + Y)).T.unsqueeze(-1).contiguous()
    radius = torch.where(cyl_ok, prims.cylinder_radii.reshape(G, Y), -big).T.unsqueeze(-1).contiguous()
    return PreparedScene(w, offset, radius, cub_ok.any(-1) | cyl_ok.any(-1), C, Y, prims.batch_shape)


def _tile_sdf(local: torch.Tensor, offset: torch.Tensor, radius: torch.Tensor, C: int, Y: int) -> torch.Tensor:
    """Scene SDF (G, n) from the local coordinates ``local`` (3K, G, n) of G scenes' n points each.

    Primitives lead and points run along the contiguous last axes, so every reduction (over xyz, over
    primitives) is a vectorised element-wise pass over G·n values.
    """
    taped = torch.is_grad_enabled() and (local.requires_grad or offset.requires_grad)
    q = (local.abs() if taped else local.abs_()).sub_(offset).unflatten(0, (C + Y, 3))  # (K, 3, G, n)
    inside, out2 = [], []
    if C:
        qc = q[:C]
        r = qc.clamp_min(0)
        o2 = r[:, 0] * r[:, 0]
        o2.addcmul_(r[:, 1], r[:, 1]).addcmul_(r[:, 2], r[:, 2])                         # (C, G, n)
        inside.append(torch.maximum(torch.maximum(qc[:, 0], qc[:, 1]), qc[:, 2]).amin(0))
        out2.append(o2.amin(0))
    tiny = torch.finfo(local.dtype).tiny   # sqrt(0) would give NaN gradients (on a cylinder's axis, inside)
    if Y:
        x, y, dz = q[C:].unbind(1)
        dr = torch.addcmul(x * x, y, y).clamp_min_(tiny).sqrt_() - radius                # (Y, G, n)
        inside.append(torch.maximum(dr, dz).amin(0))
        er, ez = dr.clamp_min(0), dz.clamp_min(0)
        out2.append(torch.addcmul(er * er, ez, ez).amin(0))
    if len(inside) == 2:
        inside, out2 = [torch.minimum(*inside)], [torch.minimum(*out2)]
    return inside[0].clamp_max(0) + out2[0].clamp_min(tiny).sqrt()


def scene_sdf(points: torch.Tensor, prims: Primitives | PreparedScene, chunk_size: int | None = None) -> torch.Tensor:
    """Signed distance (..., P) from points (..., P, 3) to the union of each scene's valid primitives.

    ``prims`` (a Primitives or its :func:`prepare_scene`) has batch shape () (one scene for all points) or
    exactly ``points.shape[:-2]`` (one scene per row). Primitives with mask False or zero volume are ignored;
    a scene without any gives +inf. Points are processed in tiles of at most ``chunk_size`` points (flattened
    over rows for one shared scene, whole rows of up to ``chunk_size`` points for per-row scenes; default
    :data:`DEFAULT_CHUNK_SIZE` of the device), each transformed into all K = C + Y primitive frames by one
    matmul. Memory: a homogeneous copy of the points (4 per point) and the output, plus per tile
    ≈ 3·3K·chunk_size temporary elements (≈ 4.4 MB for K = 30, chunk_size = 4096, float32), freed before the
    next tile. Under autograd each tile keeps its saved intermediates for the backward pass, ≈ 3·3K elements
    per point in total.
    """
    points = _check("points", points, (3,))
    if isinstance(prims, Primitives):
        prims = prepare_scene(prims, points.dtype, points.device)
    elif not isinstance(prims, PreparedScene):
        raise ValueError(f"prims must be a Primitives or PreparedScene, got {type(prims).__name__}")
    elif prims.w.dtype != points.dtype or prims.w.device != points.device:
        prims = prims.to(points.device, points.dtype)
    if chunk_size is None:
        chunk_size = DEFAULT_CHUNK_SIZE.get(points.device.type, DEFAULT_CHUNK_SIZE["cpu"])
    check_int("chunk_size", chunk_size, 1)
    if points.ndim < 2:
        raise ValueError(f"points must have shape (..., P, 3), got {tuple(points.shape)}")
    lead, P = points.shape[:-2], points.shape[-2]
    w, offset, radius, valid, C, Y, batch_shape = prims
    shared = len(batch_shape) == 0
    if not shared and tuple(batch_shape) != tuple(lead):
        raise ValueError(f"prims batch shape {tuple(batch_shape)} must be () or match points' leading "
                         f"shape {tuple(lead)}")
    if C + Y == 0 or points.numel() == 0:
        return points.new_full((*lead, P), float("inf"))
    ph = torch.cat([points, points.new_ones(*points.shape[:-1], 1)], -1)
    if shared:   # one scene: tile the flattened points; local coordinates (3K, 1, n) by one matmul
        ph, out = ph.reshape(-1, 4), points.new_empty(1, lead.numel() * P)
        for s in range(0, ph.shape[0], chunk_size):
            local = torch.mm(w[0], ph[s:s + chunk_size].T).unsqueeze(1)
            out[:, s:s + chunk_size] = _tile_sdf(local, offset, radius, C, Y)
    else:        # a scene per row: tiles of whole rows (or of chunk_size points of one row), one bmm each
        ph, out = ph.reshape(-1, P, 4), points.new_empty(lead.numel(), P)
        p_step = min(P, chunk_size)
        r_step = max(1, chunk_size // p_step)
        for r0 in range(0, ph.shape[0], r_step):
            rs = slice(r0, r0 + r_step)
            for p0 in range(0, P, p_step):
                local = torch.bmm(w[rs], ph[rs, p0:p0 + p_step].transpose(1, 2)).transpose(0, 1).contiguous()
                out[rs, p0:p0 + p_step] = _tile_sdf(local, offset[:, rs], radius[:, rs], C, Y)
    return out.masked_fill(~valid.unsqueeze(-1), float("inf")).reshape(*lead, P)


def sphere_sdf(centers: torch.Tensor, radii: torch.Tensor, prims: Primitives | PreparedScene,
               chunk_size: int | None = None) -> torch.Tensor:
    """Signed distance (..., S) of spheres to the scene: ``scene_sdf(centers) − radii``.

    ``centers`` (..., S, 3); ``radii`` (S,) or (..., S), >= 0. Negative = penetration depth.
    """
    centers = _check("centers", centers, (3,))
    radii = _check("radii", radii, (), centers)
    _check_sizes("radii", radii)
    try:
        torch.broadcast_shapes(radii.shape, centers.shape[:-1])
    except RuntimeError:
        raise ValueError(f"radii {tuple(radii.shape)} must broadcast to centers' (..., S) = "
                         f"{tuple(centers.shape[:-1])}") from None
    if radii.ndim > centers.ndim - 1:
        raise ValueError(f"radii {tuple(radii.shape)} has more dimensions than centers' (..., S)")
    return scene_sdf(centers, prims, chunk_size) - radii


# ---------------------------------------------------------------------------------------------- benchmark
def benchmark_sdf(num_configs: int = 4096, num_spheres: int = 60, num_cuboids: int = 25, num_cylinders: int = 5,
                  device="cpu", dtype=torch.float32, repeats: int = 5, per_row_scenes: bool = False,
                  chunk_size: int | None = None, num_threads: int | None = None, seed: int = 0) -> dict:
    """Time :func:`sphere_sdf` on random spheres vs a random scene (median of ``repeats`` after one warm-up).

    ``per_row_scenes``: one (identical-sized, different) scene per configuration instead of one shared scene.
    ``num_threads``: torch intra-op threads during the timing (restored after; None = leave as is); see the
    module notes on shared CPUs.
    Returns {"configs_per_s", "sphere_primitive_pairs_per_s", "seconds_per_call"}.
    """
    if min(num_configs, num_spheres, repeats) < 1 or min(num_cuboids, num_cylinders) < 0:
        raise ValueError("benchmark_sdf needs num_configs, num_spheres, repeats >= 1 and counts >= 0")
    g = torch.Generator().manual_seed(seed)
    nb = (num_configs,) if per_row_scenes else ()
    C, Y = num_cuboids, num_cylinders
    u = lambda *s: torch.rand(*s, generator=g, dtype=torch.float64)  # noqa: E731
    prims = Primitives(
        cuboid_centers=u(*nb, C, 3) * 1.6 - 0.8, cuboid_dims=u(*nb, C, 3) * 0.4 + 0.02,
        cuboid_quats=torch.randn(*nb, C, 4, generator=g, dtype=torch.float64),
        cuboid_mask=torch.ones(*nb, C, dtype=torch.bool),
        cylinder_centers=u(*nb, Y, 3) * 1.6 - 0.8, cylinder_radii=u(*nb, Y) * 0.15 + 0.02,
        cylinder_heights=u(*nb, Y) * 0.4 + 0.05,
        cylinder_quats=torch.randn(*nb, Y, 4, generator=g, dtype=torch.float64),
        cylinder_mask=torch.ones(*nb, Y, dtype=torch.bool)).to(device=device, dtype=dtype)
    centers = (u(num_configs, num_spheres, 3) * 2.0 - 1.0).to(device=device, dtype=dtype)
    radii = (u(num_spheres) * 0.07 + 0.01).to(device=device, dtype=dtype)
    sync = torch.cuda.synchronize if torch.device(device).type == "cuda" else (lambda: None)
    times, threads = [], torch.get_num_threads()
    try:
        if num_threads is not None:
            torch.set_num_threads(num_threads)
        with torch.no_grad():
            for i in range(repeats + 1):
                sync()
                t0 = time.perf_counter()
                sphere_sdf(centers, radii, prims, chunk_size)
                sync()
                if i:
                    times.append(time.perf_counter() - t0)
    finally:
        torch.set_num_threads(threads)
    dt = sorted(times)[len(times) // 2]
    return {"configs_per_s": num_configs / dt,
            "sphere_primitive_pairs_per_s": num_configs * num_spheres * (C + Y) / dt,
            "seconds_per_call": dt}
