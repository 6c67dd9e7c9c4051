"""2D -> 3D view transforms: multi-camera features -> BEV features b_t (paper Sec. 3, "View Transform").

Two options, as the paper allows either "Transformers [DETR3D/BEVFormer] or LSS techniques":

* ``LiftSplatShoot`` (default, Philion & Fidler 2020): a categorical depth distribution over D bins times
  context features per pixel, lifted to a frustum, moved to the ego frame with the intrinsics and cam2ego,
  and sum-pooled into BEV pillars. Pooling follows BEVPoolv2 (Huang & Huang 2022): the frustum -> pillar
  assignment depends on the cameras only, so it is precomputed as flat point, pixel and pillar indices sorted
  by pillar and reused while the rig repeats; the feature work is then a gather and a segment sum
  (``index_add`` over the sorted pillar indices), with an explicit backward of the same form (``_BEVPool``).
* the BEVFormer encoder (Li et al. 2022), in ``models.bevformer``: learned BEV queries with temporal self-attention
  and spatial cross-attention over multi-scale features; it uses ``project_references`` and
  ``_sample_and_weigh`` below (deformable sampling of camera maps around projected reference points).

Conventions: ego frame x forward, y left, z up; cameras in OpenCV axes. Both take camera features
(B, N, C, h, w) with intrinsics already scaled to that feature map (``scale_intrinsics``) and return BEV
(B, C, Y, X), where cell (iy, ix) has its centre at x = x0 + (ix + 0.5) dx, y = y0 + (iy + 0.5) dy.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn
from torch.autograd.function import once_differentiable
from torch.utils.checkpoint import checkpoint

from driveworld.core import GRIDS


@dataclass(frozen=True)
class BEVGrid:
    """Metric extent of the BEV grid; the default is Occ3D-nuScenes' [-40, 40]^2 x [-1, 5.4] m (``BEV_GRIDS`` below
    also holds OpenScene's). ``z_range`` is the height the view transform lifts into and the occupancy spans."""

    x_range: tuple[float, float] = (-40.0, 40.0)
    y_range: tuple[float, float] = (-40.0, 40.0)
    z_range: tuple[float, float] = (-1.0, 5.4)
    nx: int = 200
    ny: int = 200

    @property
    def dx(self) -> float:
        return (self.x_range[1] - self.x_range[0]) / self.nx

    @property
    def dy(self) -> float:
        return (self.y_range[1] - self.y_range[0]) / self.ny

    def cell_centres(self, device: torch.device | None = None) -> torch.Tensor:
        """(ny, nx, 2) metric (x, y) of every cell centre."""
        x = self.x_range[0] + (torch.arange(self.nx, device=device) + 0.5) * self.dx
        y = self.y_range[0] + (torch.arange(self.ny, device=device) + 0.5) * self.dy
        return torch.stack(torch.meshgrid(x, y, indexing="xy"), dim=-1)

    @property
    def extent(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """(lower corner, upper corner) in metres, (x, y, z): the box the BEV cells and the occupancy cover."""
        lo = (self.x_range[0], self.y_range[0], self.z_range[0])
        return lo, (self.x_range[1], self.y_range[1], self.z_range[1])

    def with_extent(self, lo: tuple[float, float, float], hi: tuple[float, float, float]) -> BEVGrid:
        """The same cells (nx, ny) over the box ``lo``..``hi`` (m, x y z)."""
        return BEVGrid((float(lo[0]), float(hi[0])), (float(lo[1]), float(hi[1])), (float(lo[2]), float(hi[2])),
                       self.nx, self.ny)


# The label grids' extents the BEV grid follows (``core.GRIDS``, the labels' own): Occ3D-nuScenes, the default, and
# OpenScene, the paper's pre-training on OpenScene (the double-dagger rows of Tabs. 3-8). Cells are each preset's own
# (``dataclasses.replace(grid, nx=..., ny=...)``).
BEV_GRIDS: dict[str, BEVGrid] = {name: BEVGrid().with_extent(g.lo, g.hi) for name, g in GRIDS.items()}


def same_extent(a: BEVGrid, b: BEVGrid) -> bool:
    """Whether two grids cover the same box (to a micrometre: extents come from YAML and JSON floats)."""
    return all(abs(u - v) <= 1e-6 for side_a, side_b in zip(a.extent, b.extent, strict=True)
               for u, v in zip(side_a, side_b, strict=True))


def describe_grid(grid: BEVGrid, occ_size: Sequence[int]) -> str:
    """A model grid as errors name it: its box in metres, BEV cells and occupancy voxels at ``occ_size``."""
    lo, hi = grid.extent
    voxel = [(h - low) / n for low, h, n in zip(lo, hi, occ_size, strict=True)]
    return (f"{' x '.join(f'[{low:g}, {h:g}]' for low, h in zip(lo, hi, strict=True))} m (BEV {grid.nx} x "
            f"{grid.ny} cells of {grid.dx:g} m, occupancy {' x '.join(map(str, occ_size))} voxels of "
            f"{' x '.join(f'{v:g}' for v in voxel)} m)")


def grid_name(grid: BEVGrid) -> str | None:
    """The ``data.grid`` name whose extent ``grid`` covers, None if none does."""
    return next((n for n, named in BEV_GRIDS.items() if same_extent(grid, named)), None)


def scale_intrinsics(intrinsics: torch.Tensor, stride: int) -> torch.Tensor:
    """Intrinsics (..., 3, 3) for a feature map at ``stride``, pixel centres at integer coordinates.

    Feature pixel i summarises image pixels [i * stride, (i + 1) * stride), whose centre is at image
    coordinate i * stride + (stride - 1) / 2.
    """
    k = intrinsics.clone()
    k[..., :2, :2] = k[..., :2, :2] / stride
    k[..., :2, 2] = (k[..., :2, 2] - (stride - 1) / 2) / stride
    return k


class _GeometryCache:
    """Single-entry cache keyed on the exact camera tensors: a fixed rig skips the geometry, augmented
    batches (new intrinsics every step) recompute it. Geometry is always computed in float32, no autocast."""

    def __init__(self) -> None:
        self._key: tuple | None = None
        self._value: object = None

    def get(self, intrinsics: torch.Tensor, cam2ego: torch.Tensor, hw: tuple[int, int],
            compute: Callable[[torch.Tensor, torch.Tensor, tuple[int, int]], object]) -> object:
        meta = (hw, intrinsics.device, intrinsics.shape, cam2ego.shape)
        if (self._key is not None and self._key[0] == meta and torch.equal(self._key[1], intrinsics)
                and torch.equal(self._key[2], cam2ego)):
            return self._value
        with torch.no_grad(), torch.autocast(intrinsics.device.type, enabled=False):
            self._value = compute(intrinsics.float(), cam2ego.float(), hw)
        self._key = (meta, intrinsics.detach().clone(), cam2ego.detach().clone())
        return self._value


def frustum_points(
    intrinsics: torch.Tensor, cam2ego: torch.Tensor, hw: tuple[int, int], depths: torch.Tensor
) -> torch.Tensor:
    """Ego-frame points of the camera frustum.

    intrinsics (B, N, 3, 3) at feature scale, cam2ego (B, N, 4, 4), depths (D,) metres along the optical
    axis -> (B, N, D, h, w, 3) with point (d, v, u) at pixel (u, v) and depth depths[d].
    """
    h, w = hw
    v, u = torch.meshgrid(torch.arange(h, device=depths.device, dtype=depths.dtype),
                          torch.arange(w, device=depths.device, dtype=depths.dtype), indexing="ij")
    pix = torch.stack([u, v, torch.ones_like(u)], dim=-1)  # (h, w, 3)
    rays = torch.einsum("bnij,hwj->bnhwi", torch.linalg.inv(intrinsics), pix)
    cam = rays[:, :, None] * depths[:, None, None, None]  # (B, N, D, h, w, 3)
    ego = torch.einsum("bnij,bndhwj->bndhwi", cam2ego[..., :3, :3], cam)
    return ego + cam2ego[..., :3, 3][:, :, None, None, None]


@dataclass
class PoolGeometry:
    """Frustum -> pillar assignment for ``bev_pool``: the P in-range points, sorted by pillar (stable).

    ranks: (P,) flat pillar index b * Y * X + iy * X + ix, non-decreasing; point_index: (P,) flat index into
    (B, N, D, h, w); pixel_index: (P,) flat index into (B, N, h, w), the pixel whose context the point carries.
    Pillars no point falls in stay zero; frustum points outside the grid are not listed.
    """

    ranks: torch.Tensor
    point_index: torch.Tensor
    pixel_index: torch.Tensor


def pool_geometry(points: torch.Tensor, grid: BEVGrid) -> PoolGeometry:
    """(B, N, D, h, w, 3) ego points -> the pillars they fall in (points outside the grid are dropped)."""
    b, _, d, h, w, _ = points.shape
    flat = points.reshape(b, -1, 3)
    ix = torch.floor((flat[..., 0] - grid.x_range[0]) / grid.dx).long()
    iy = torch.floor((flat[..., 1] - grid.y_range[0]) / grid.dy).long()
    z = flat[..., 2]
    valid = ((ix >= 0) & (ix < grid.nx) & (iy >= 0) & (iy < grid.ny)
             & (z >= grid.z_range[0]) & (z < grid.z_range[1]))
    batch = torch.arange(b, device=points.device)[:, None].expand_as(ix)
    ranks = (batch * grid.ny + iy) * grid.nx + ix
    point_index = torch.arange(valid.numel(), device=points.device)[valid.reshape(-1)]
    ranks, order = ranks[valid].sort(stable=True)
    point_index = point_index[order]
    # (b, n, d, v, u) -> (b, n, v, u): drop the depth digit of the flat index
    pixel_index = torch.div(point_index, d * h * w, rounding_mode="floor") * (h * w) + point_index % (h * w)
    return PoolGeometry(ranks=ranks, point_index=point_index, pixel_index=pixel_index)


class _BEVPool(torch.autograd.Function):
    """pillar[r] = sum over the points p with ranks[p] = r of depth[point[p]] * feat[pixel[p]].

    Accumulates in float32 (float64 for float64 inputs). Forward: two gathers and a segment sum over the sorted
    ranks (``index_add_``; on CPU it adds in point order, so the result is deterministic, on CUDA it uses
    atomics). Backward, explicit instead of autograd's serial ``index_put_(accumulate=True)`` for the gathers:
    grad_depth[point[p]] = <grad[ranks[p]], feat[pixel[p]]> (each frustum point is listed once) and grad_feat =
    a scatter-sum over pixels of depth[point[p]] * grad[ranks[p]]. This is BEVPoolv2's (Huang & Huang 2022)
    formulation without its CUDA kernel. Shapes: depth (B * N * D * h * w,), feat (B * N * h * w, C), indices
    (P,) -> (num_pillars, C) in the accumulation dtype.
    """

    @staticmethod
    def forward(ctx, depth: torch.Tensor, feat: torch.Tensor, point: torch.Tensor, pixel: torch.Tensor,
                ranks: torch.Tensor, num_pillars: int) -> torch.Tensor:
        acc = torch.promote_types(feat.dtype, torch.float32)  # float32, or float64 for float64 inputs
        d = depth.index_select(0, point).to(acc)
        ctx.save_for_backward(d, feat, point, pixel, ranks)
        ctx.depth_meta = (depth.shape, depth.dtype)
        src = feat.index_select(0, pixel).to(acc) * d[:, None]
        return src.new_zeros(num_pillars, feat.shape[1]).index_add_(0, ranks, src)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        d, feat, point, pixel, ranks = ctx.saved_tensors
        depth_shape, depth_dtype = ctx.depth_meta
        grad = grad.to(d.dtype)
        per_point = grad.index_select(0, ranks)  # (P, C)
        grad_depth = grad_feat = None
        if ctx.needs_input_grad[0]:
            # a backward called inside autocast (e.g. under FlopCounterMode) must not run this bmm in bf16
            with torch.autocast(grad.device.type, enabled=False):
                dot = torch.bmm(per_point[:, None], feat.index_select(0, pixel).to(d.dtype)[:, :, None]).view(-1)
            grad_depth = grad.new_zeros(depth_shape).index_add_(0, point, dot).to(depth_dtype)
        if ctx.needs_input_grad[1]:
            grad_feat = grad.new_zeros(feat.shape).index_add_(0, pixel, per_point * d[:, None]).to(feat.dtype)
        return grad_depth, grad_feat, None, None, None, None


def bev_pool(depth: torch.Tensor, context: torch.Tensor, geometry: PoolGeometry,
             grid: BEVGrid) -> torch.Tensor:
    """Sum-pool depth x context into pillars (LSS "splat", BEVPoolv2's precomputed-index form).

    depth (B, N, D, h, w) probabilities, context (B, N, C, h, w) -> (B, C, Y, X) in context's dtype,
    accumulated in float32 (float64 inputs: float64). Empty pillars are zero.
    """
    b, c = depth.shape[0], context.shape[2]
    feat = context.permute(0, 1, 3, 4, 2).reshape(-1, c)  # (B * N * h * w, C)
    bev = _BEVPool.apply(depth.reshape(-1), feat, geometry.point_index, geometry.pixel_index, geometry.ranks,
                         b * grid.ny * grid.nx)
    return bev.view(b, grid.ny, grid.nx, c).permute(0, 3, 1, 2).contiguous().to(context.dtype)


class LiftSplatShoot(nn.Module):
    """LSS view transform (Philion & Fidler 2020): (B, N, C_in, h, w) features -> (B, C_out, Y, X) BEV.

    Args:
        in_channels, out_channels: feature and BEV channels.
        grid: BEV extent; points outside ``grid.z_range`` are dropped, pillars collapse z.
        depth_bins: (start, stop, step) metres; bin centres start + (k + 0.5) step.

    forward(feats, intrinsics (B, N, 3, 3) at feature scale, cam2ego (B, N, 4, 4), checkpointing=False):
    with ``checkpointing`` (activation checkpointing, while training) the depth net, softmax and pooling are
    recomputed in backward; only ``feats`` is kept. BatchNorm then sees each batch twice (as mmcv's
    ``with_cp``), which changes its running statistics' momentum, not the outputs.
    """

    def __init__(self, in_channels: int, out_channels: int, grid: BEVGrid,
                 depth_bins: tuple[float, float, float] = (1.0, 45.0, 1.0)) -> None:
        super().__init__()
        start, stop, step = depth_bins
        num_bins = int(round((stop - start) / step))
        self.grid = grid
        self.register_buffer("depths", start + (torch.arange(num_bins) + 0.5) * step, persistent=False)
        self.depth_net = nn.Sequential(
            nn.Conv2d(in_channels, in_channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(in_channels),
            nn.ReLU(inplace=True),
            nn.Conv2d(in_channels, num_bins + out_channels, 1),
        )
        self._cache = _GeometryCache()

    @property
    def num_bins(self) -> int:
        return self.depths.numel()

    def geometry(self, intrinsics: torch.Tensor, cam2ego: torch.Tensor, hw: tuple[int, int]) -> PoolGeometry:
        return self._cache.get(intrinsics, cam2ego, hw, lambda k, e, s: pool_geometry(
            frustum_points(k, e, s, self.depths.float()), self.grid))

    def _lift_splat(self, feats: torch.Tensor, geometry: PoolGeometry) -> torch.Tensor:
        b, n, _, h, w = feats.shape
        x = self.depth_net(feats.flatten(0, 1))
        depth = x[:, : self.num_bins].softmax(dim=1).view(b, n, self.num_bins, h, w)
        context = x[:, self.num_bins:].reshape(b, n, -1, h, w)
        return bev_pool(depth, context, geometry, self.grid)

    def forward(self, feats: torch.Tensor, intrinsics: torch.Tensor, cam2ego: torch.Tensor,
                checkpointing: bool = False) -> torch.Tensor:
        geometry = self.geometry(intrinsics, cam2ego, tuple(feats.shape[3:]))
        if checkpointing and self.training and torch.is_grad_enabled():
            return checkpoint(self._lift_splat, feats, geometry, use_reentrant=False)
        return self._lift_splat(feats, geometry)


def project_references(
    references: torch.Tensor, intrinsics: torch.Tensor, cam2ego: torch.Tensor, hw: tuple[int, int],
    min_depth: float = 0.1,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Project ego points (Q, Z, 3) into every camera.

    Returns pixel coordinates (B, N, Q, Z, 2) at feature scale and visibility (B, N, Q, Z): in front of the
    camera by ``min_depth`` and inside the feature map.
    """
    ego2cam = torch.linalg.inv(cam2ego)
    cam = torch.einsum("bnij,qzj->bnqzi", ego2cam[..., :3, :3], references) + ego2cam[:, :, None, None, :3, 3]
    pix = torch.einsum("bnij,bnqzj->bnqzi", intrinsics, cam)
    depth = pix[..., 2]
    uv = pix[..., :2] / depth.clamp(min=min_depth)[..., None]
    h, w = hw
    visible = ((depth > min_depth) & (uv[..., 0] >= -0.5) & (uv[..., 0] <= w - 0.5)
               & (uv[..., 1] >= -0.5) & (uv[..., 1] <= h - 0.5))
    return uv, visible


def _sample_and_weigh(maps: torch.Tensor, ref: torch.Tensor, offsets: torch.Tensor, attn: torch.Tensor,
                      visible: torch.Tensor) -> torch.Tensor:
    """Deformable sampling of M camera feature maps (BEVFormer's SCA, Deformable-DETR's sampling).

    maps (M, C, h, w), reference pixels ref (M, Q, Z, 2), offsets (M, Q, Z, P, 2) in feature pixels, attention
    attn (M, Q, Z * P), visibility (M, Q, Z) -> (M, C, Q): per map and query, the attention-weighted sum of the
    bilinear samples at ref + offset, points of references the camera does not see weighted 0.
    """
    m, q, z, p, _ = offsets.shape
    h, w = maps.shape[2:]
    loc = (ref[..., None, :] + offsets).reshape(m, q, z * p, 2)
    grid = (loc + 0.5) / loc.new_tensor([w, h]) * 2 - 1
    sampled = F.grid_sample(maps, grid, align_corners=False)  # (M, C, Q, Z * P)
    weight = attn * visible[..., None].expand(m, q, z, p).reshape(m, q, z * p).to(attn.dtype)
    return torch.einsum("mcqk,mqk->mcq", sampled, weight)


# Camera feature maps the BEVFormer encoder samples at a time where no backward is recorded (eval, no_grad): at
# the paper size one map's samples on one level are 256 channels x 200 x 200 queries x 8 points = 0.33 GB in fp32,
# and a clip's T = 4 frames of 6 cameras are 24 maps.
EVAL_CHUNK_CAMERAS = 1
