"""BEVFormer-class view transform: multi-scale camera features (+ the previous BEV) -> BEV features b_t.

DriveWorld's 4D pre-training and fine-tuning run "in alignment with BEVFormer/UniAD" (paper Sec. 4.1); this is
BEVFormer's encoder (Li et al. 2022, Sec. 3.3-3.4). Learned BEV queries Q (Y * X, C) with a learned positional
embedding go through ``num_layers`` layers in BEVFormer's operation order

    temporal self-attention -> norm -> spatial cross-attention -> norm -> FFN -> norm

* Temporal self-attention (Sec. 3.4, ``TemporalSelfAttention``): deformable attention over the two-entry BEV
  queue (previous BEV aligned to the current ego frame, current queries), one BEV "level", offsets and weights
  predicted from the concatenation (previous, query). BEVFormer aligns the previous BEV by rotating it and
  shifting the reference points; here the previous BEV is resampled once onto the current grid with the ego
  motion (``heads.common.warp_bev``), which is the same alignment in one step, so both queue entries share
  the reference points. Without a previous BEV (a first frame) the queue is the layer's query twice, as
  BEVFormer's ``TemporalSelfAttention`` does when it gets no value.
* Spatial cross-attention (Sec. 3.3, ``SpatialCrossAttention`` around ``MSDeformableAttention3D``): each
  pillar has ``num_heights`` reference points, projected into every camera; every head samples ``num_points``
  points per level around them (split evenly over the heights) on each FPN level, and the result is averaged
  over the cameras that see the pillar (BEVFormer samples all heights of a pillar in every camera that sees
  any of them). Camera maps are sampled ``chunk`` at a time where memory matters, each chunk recomputed in
  backward (``SpatialCrossAttention.forward``).

Parameter names are BEVFormer's (``bev_embedding``, ``positional_encoding.{row,col}_embed``, ``level_embeds``,
``cams_embeds``, ``encoder.layers.{i}.attentions.{0,1}``, ``ffns.0``, ``norms.{0,1,2}``) and so are the shapes
of every linear layer, so ``export-encoder --format mmdet`` writes them under ``pts_bbox_head`` by a prefix
(``MMDET_PREFIXES``). No dropout (BEVFormer's 0.1): outputs are deterministic, so chunking can be checked.

Shapes: features, a list of L levels (B, N, C, h_l, w_l), each at half the previous one's resolution;
intrinsics (B, N, 3, 3) at the first level's scale; cam2ego (B, N, 4, 4); prev_bev (B, C, Y, X); cur2prev
(B, 4, 4) current ego -> previous ego. Output (B, C, Y, X), cells as ``view_transform.BEVGrid``.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.utils.checkpoint import checkpoint

from driveworld.models import view_transform as vt
from driveworld.models.heads.common import warp_bev
from driveworld.models.view_transform import BEVGrid, project_references, scale_intrinsics

# our name prefix -> BEVFormer's (mmdet3d checkpoint of a BEVFormer detector)
MMDET_PREFIXES = {"bev_embedding.": "pts_bbox_head.bev_embedding.",
                  "positional_encoding.": "pts_bbox_head.positional_encoding.",
                  "level_embeds": "pts_bbox_head.transformer.level_embeds",
                  "cams_embeds": "pts_bbox_head.transformer.cams_embeds",
                  "encoder.": "pts_bbox_head.transformer.encoder."}


def _ring_bias(heads: int, groups: int, points: int) -> torch.Tensor:
    """Deformable-DETR's offset init: head h points along angle 2 pi h / heads (scaled to the unit square's
    edge), point i at distance i + 1, for every one of ``groups`` (levels x queue entries) -> (heads * groups *
    points * 2,)."""
    theta = torch.arange(heads) * (2 * math.pi / heads)
    ring = torch.stack([theta.cos(), theta.sin()], dim=-1)
    ring = ring / ring.abs().max(dim=-1, keepdim=True).values
    scale = torch.arange(1, points + 1, dtype=torch.float32)[None, None, :, None]
    return (ring[:, None, None] * scale).expand(heads, groups, points, 2).reshape(-1)


def _init_deformable(offsets: nn.Linear, weights: nn.Linear, heads: int, groups: int, points: int) -> None:
    nn.init.zeros_(offsets.weight)
    with torch.no_grad():
        offsets.bias.copy_(_ring_bias(heads, groups, points))
    nn.init.zeros_(weights.weight)
    nn.init.zeros_(weights.bias)


def _xavier(*layers: nn.Linear) -> None:
    for layer in layers:
        nn.init.xavier_uniform_(layer.weight)
        nn.init.zeros_(layer.bias)


def _per_head(x: torch.Tensor, heads: int) -> torch.Tensor:
    """(M, HW, C) values -> (M * heads, C / heads, HW), each head's channels a map of its own."""
    m, hw, c = x.shape
    return x.view(m, hw, heads, c // heads).permute(0, 2, 3, 1).reshape(m * heads, c // heads, hw)


class TemporalSelfAttention(nn.Module):
    """BEVFormer's TSA (Sec. 3.4): queries (B, Q, C) attend to the queue (previous, current) of (B, Q, C) BEVs.

    ``sampling_offsets`` / ``attention_weights`` read (previous, query + pos) concatenated (2C); each queue entry
    has its own offsets and softmax; the two entries' results are averaged, projected, and added to the query.
    """

    queue = 2  # BEVFormer's num_bev_queue

    def __init__(self, channels: int, grid: BEVGrid, num_heads: int = 8, num_points: int = 4) -> None:
        super().__init__()
        self.grid, self.num_heads, self.num_points = grid, num_heads, num_points
        self.sampling_offsets = nn.Linear(2 * channels, self.queue * num_heads * num_points * 2)
        self.attention_weights = nn.Linear(2 * channels, self.queue * num_heads * num_points)
        self.value_proj = nn.Linear(channels, channels)
        self.output_proj = nn.Linear(channels, channels)
        _xavier(self.value_proj, self.output_proj)
        _init_deformable(self.sampling_offsets, self.attention_weights, num_heads, self.queue, num_points)
        iy, ix = torch.meshgrid(torch.arange(grid.ny), torch.arange(grid.nx), indexing="ij")
        self.register_buffer("references", torch.stack([ix, iy], -1).reshape(-1, 1, 2).float(), persistent=False)

    def forward(self, query: torch.Tensor, pos: torch.Tensor, prev: torch.Tensor | None,
                current: torch.Tensor | None, checkpointing: bool = False) -> torch.Tensor:
        """query (B, Q, C), pos (Q, C); prev / current (B, Q, C): the queue, None for (query, query)."""
        if prev is None:
            prev = current = query
        b, q, c = query.shape
        h, p, k = self.num_heads, self.num_points, self.queue
        mix = torch.cat([prev, query + pos], dim=-1)
        offsets = self.sampling_offsets(mix).view(b, q, h, k, 1, p, 2).permute(0, 3, 2, 1, 4, 5, 6)
        attn = self.attention_weights(mix).view(b, q, h, k, p).softmax(-1).permute(0, 3, 2, 1, 4)
        m = b * k * h
        args = (prev, current, offsets.reshape(m, q, 1, p, 2), attn.reshape(m, q, p))
        if checkpointing and torch.is_grad_enabled():
            sampled = checkpoint(self._project_and_sample, *args, use_reentrant=False)
        else:
            sampled = self._project_and_sample(*args)  # (B * 2 * H, C / H, Q)
        fused = sampled.reshape(b, k, c, q).mean(dim=1).transpose(1, 2)
        return query + self.output_proj(fused)


    def _project_and_sample(self, prev: torch.Tensor, current: torch.Tensor, offsets: torch.Tensor,
                            attn: torch.Tensor) -> torch.Tensor:
        """The queue's values projected per head and sampled -> (B * 2 * H, C / H, Q). Inside the checkpoint, so
        a checkpointed layer keeps only prev / current, which every layer shares, not a per-layer (B * 2, Q, C)
        stack of them and its per-head copy; without a history the query's projection serves both entries."""
        b, q, c = prev.shape
        h = self.num_heads
        proj = self.value_proj(prev)
        value = torch.stack([proj, proj if current is prev else self.value_proj(current)], dim=1).flatten(0, 1)
        maps = _per_head(value, h).view(b * self.queue * h, c // h, self.grid.ny, self.grid.nx)
        m = maps.shape[0]
        return vt._sample_and_weigh(maps, self.references.to(maps.dtype).expand(m, q, 1, 2), offsets, attn,
                                    prev.new_ones(m, q, 1, dtype=torch.bool))


class MSDeformableAttention3D(nn.Module):
    """BEVFormer's deformable attention of SCA: per head and level, ``num_points`` offsets around the
    ``num_heights`` projected reference points (points / heights each), one softmax over levels x points."""

    def __init__(self, channels: int, num_heads: int = 8, num_levels: int = 4, num_points: int = 8) -> None:
        super().__init__()
        self.num_heads, self.num_levels, self.num_points = num_heads, num_levels, num_points
        self.sampling_offsets = nn.Linear(channels, num_heads * num_levels * num_points * 2)
        self.attention_weights = nn.Linear(channels, num_heads * num_levels * num_points)
        self.value_proj = nn.Linear(channels, channels)
        _xavier(self.value_proj)
        _init_deformable(self.sampling_offsets, self.attention_weights, num_heads, num_levels, num_points)


def _sample_levels(value_proj: nn.Linear, feats: list[torch.Tensor], refs: list[torch.Tensor], offsets: torch.Tensor,
                   attn: torch.Tensor, rows: torch.Tensor, visible: torch.Tensor) -> torch.Tensor:
    """Multi-level, multi-head deformable sampling of M camera maps -> (M, C, Q).

    feats: per level (M, C, h_l, w_l), projected by ``value_proj`` here, so a checkpointed chunk keeps only the
    features (which every layer shares), not a per-layer projection of every camera's levels; refs: per level
    (M, Q, Z, 2) pixels of that level; offsets (B, Q, H, L, P / Z, Z, 2) pixels (BEVFormer's point layout:
    point-major, height-minor) and attn (B, Q, H, L, P / Z, Z),
    softmaxed over levels x points, of every batch row, picked per map by ``rows`` (M,) here, so a checkpointed
    chunk keeps no copy of them for backward; visible (M, Q) whether the camera sees the pillar at all.
    """
    offsets, attn = offsets.index_select(0, rows), attn.index_select(0, rows)
    m, q, h, _, pz, z, _ = offsets.shape
    total = None
    for lvl, (f, ref) in enumerate(zip(feats, refs, strict=True)):
        c, hl, wl = f.shape[1:]
        maps = value_proj(f.flatten(2).transpose(1, 2)).transpose(1, 2).reshape(m, c, hl, wl)
        per_head = maps.reshape(m * h, c // h, hl, wl)
        off = offsets[:, :, :, lvl].permute(0, 2, 1, 4, 3, 5).reshape(m * h, q, z, pz, 2)
        weight = attn[:, :, :, lvl].permute(0, 2, 1, 4, 3).reshape(m * h, q, z * pz)
        ref_h = ref[:, None].expand(m, h, q, z, 2).reshape(m * h, q, z, 2)
        seen = visible[:, None, :, None].expand(m, h, q, z).reshape(m * h, q, z)
        part = vt._sample_and_weigh(per_head, ref_h, off, weight, seen).reshape(m, c, q)
        total = part if total is None else total + part
    return total


class SpatialCrossAttention(nn.Module):
    """BEVFormer's SCA (Sec. 3.3): BEV queries (B, Q, C) read the camera maps -> (B, Q, C), residual added."""

    def __init__(self, channels: int, num_heads: int = 8, num_levels: int = 4, num_points: int = 8) -> None:
        super().__init__()
        self.deformable_attention = MSDeformableAttention3D(channels, num_heads, num_levels, num_points)
        self.output_proj = nn.Linear(channels, channels)
        _xavier(self.output_proj)

    def forward(self, query: torch.Tensor, pos: torch.Tensor, feats: list[torch.Tensor], refs: list[torch.Tensor],
                visible: torch.Tensor, chunk: int = 0) -> torch.Tensor:
        """feats: per level (B, N, C, h_l, w_l) with the camera and level embeddings added; refs: per level
        (B, N, Q, Z, 2); visible (B, N, Q). ``chunk`` = 0 samples all B * N maps at once; k > 0 samples k maps
        at a time, each chunk under activation checkpointing while gradients are recorded (only one chunk's
        (k * H, C / H, Q, Z * P / Z) samples per level exist), summing the cameras as it goes. Same result."""
        att = self.deformable_attention
        b, q, c = query.shape
        n, z = visible.shape[1], refs[0].shape[3]
        h, lv, p = att.num_heads, att.num_levels, att.num_points
        if len(feats) != lv:
            raise ValueError(f"spatial cross-attention has {lv} levels, got {len(feats)} feature maps")
        x = query + pos
        offsets = att.sampling_offsets(x).view(b, q, h, lv, p // z, z, 2)
        attn = att.attention_weights(x).view(b, q, h, lv * p).softmax(-1).view(b, q, h, lv, p // z, z)
        feats = [f.flatten(0, 1) for f in feats]  # (B * N, C, h_l, w_l)
        refs = [r.flatten(0, 1).to(query.dtype) for r in refs]
        seen = visible.flatten(0, 1)
        frame = torch.arange(b * n, device=query.device) // n  # (B * N,) batch row of every map
        step = chunk if chunk > 0 else b * n
        total = None
        for i in range(0, b * n, step):
            rows = frame[i:i + step]
            args = (att.value_proj, [f[i:i + step] for f in feats], [r[i:i + step] for r in refs], offsets, attn,
                    rows, seen[i:i + step])
            part = (checkpoint(_sample_levels, *args, use_reentrant=False) if chunk > 0 and torch.is_grad_enabled()
                    else _sample_levels(*args))
            total = (part.new_zeros(b, c, q) if total is None else total).index_add(0, rows, part)
        cameras = visible.sum(dim=1).clamp(min=1).to(total.dtype)  # (B, Q)
        return query + self.output_proj((total / cameras[:, None]).transpose(1, 2))


class FFN(nn.Module):
    """mmcv's FFN without dropout: x + Linear(ReLU(Linear(x))), under its parameter names (``layers.0.0``,
    ``layers.1``)."""

    def __init__(self, channels: int, hidden: int) -> None:
        super().__init__()
        self.layers = nn.Sequential(nn.Sequential(nn.Linear(channels, hidden), nn.ReLU(inplace=True)),
                                    nn.Linear(hidden, channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.layers(x)


class BEVFormerLayer(nn.Module):
    """One encoder layer: TSA -> norm -> SCA -> norm -> FFN -> norm (BEVFormer's ``operation_order``)."""

    def __init__(self, channels: int, grid: BEVGrid, num_heads: int, num_levels: int, num_points: int,
                 temporal_points: int, ffn_channels: int) -> None:
        super().__init__()
        self.attentions = nn.ModuleList([TemporalSelfAttention(channels, grid, num_heads, temporal_points),
                                         SpatialCrossAttention(channels, num_heads, num_levels, num_points)])
        self.ffns = nn.ModuleList([FFN(channels, ffn_channels)])
        self.norms = nn.ModuleList(nn.LayerNorm(channels) for _ in range(3))


class LearnedPositionalEncoding(nn.Module):
    """mmdet's learned positional encoding: (Y * X, 2F) = [col_embed(ix), row_embed(iy)] per cell."""

    def __init__(self, num_feats: int, rows: int, cols: int) -> None:
        super().__init__()
        self.row_embed = nn.Embedding(rows, num_feats)
        self.col_embed = nn.Embedding(cols, num_feats)
        nn.init.uniform_(self.row_embed.weight)
        nn.init.uniform_(self.col_embed.weight)

    def forward(self) -> torch.Tensor:
        rows, cols = self.row_embed.num_embeddings, self.col_embed.num_embeddings
        x = self.col_embed.weight[None].expand(rows, cols, -1)
        y = self.row_embed.weight[:, None].expand(rows, cols, -1)
        return torch.cat([x, y], dim=-1).reshape(rows * cols, -1)


class BEVFormerEncoder(nn.Module):
    """The view transform (module docstring): features, intrinsics, cam2ego[, prev_bev, cur2prev] -> BEV.

    Args:
        channels: C of features, queries and output (BEVFormer: 256, with 8 heads).
        grid: BEV extent and cells; each pillar has ``num_heights`` reference points evenly spread over z_range.
        num_cams: cameras (``cams_embeds``; BEVFormer: 6).
        num_layers, num_heads, num_levels, num_points: BEVFormer base: 6, 8, 4, 8 (SCA points per head and
            level, a multiple of ``num_heights``); ``temporal_points``: TSA's, 4; ``ffn_channels``: 2C.
        chunk_cameras: 0 samples all camera maps at once in training; k > 0 k at a time, each chunk recomputed
            in backward. Under ``checkpointing`` 1 unless set; in eval / no_grad ``chunk_cameras`` else
            ``view_transform.EVAL_CHUNK_CAMERAS`` (nothing is kept for backward, so chunking costs nothing
            there, and the all-camera samples are the largest tensor of the forward pass at the paper size).
    """

    temporal = True

    def __init__(self, channels: int, grid: BEVGrid, num_cams: int = 6, num_layers: int = 6, num_heads: int = 8,
                 num_levels: int = 4, num_heights: int = 4, num_points: int = 8, temporal_points: int = 4,
                 ffn_channels: int | None = None, chunk_cameras: int = 0) -> None:
        super().__init__()
        if chunk_cameras < 0:
            raise ValueError(f"chunk_cameras must be >= 0, got {chunk_cameras}")
        if channels % num_heads or channels % 2 or num_points % num_heights:
            raise ValueError(f"channels ({channels}) must divide by num_heads ({num_heads}) and 2, num_points "
                             f"({num_points}) by num_heights ({num_heights})")
        self.grid, self.chunk_cameras, self.num_cams = grid, chunk_cameras, num_cams
        self.bev_embedding = nn.Embedding(grid.ny * grid.nx, channels)
        self.positional_encoding = LearnedPositionalEncoding(channels // 2, grid.ny, grid.nx)
        self.level_embeds = nn.Parameter(torch.randn(num_levels, channels))
        self.cams_embeds = nn.Parameter(torch.randn(num_cams, channels))
        self.encoder = nn.ModuleDict({"layers": nn.ModuleList(
            BEVFormerLayer(channels, grid, num_heads, num_levels, num_points, temporal_points,
                           ffn_channels or 2 * channels) for _ in range(num_layers))})
        z0, z1 = grid.z_range
        heights = z0 + (torch.arange(num_heights) + 0.5) * (z1 - z0) / num_heights
        xy = grid.cell_centres().reshape(-1, 1, 2).expand(-1, num_heights, 2)
        refs = torch.cat([xy, heights[None, :, None].expand(xy.shape[0], -1, 1)], dim=-1)
        self.register_buffer("references", refs, persistent=False)  # (Y * X, Z, 3)
        self._cache = vt._GeometryCache()

    def _geometry(self, k: torch.Tensor, cam2ego: torch.Tensor,
                  shapes: tuple[tuple[int, int], ...]) -> tuple[list[torch.Tensor], torch.Tensor]:
        """Reference pixels per level (B, N, Q, Z, 2) and whether each camera sees each pillar (B, N, Q)."""
        refs = [project_references(self.references.float(), scale_intrinsics(k, 2 ** lvl), cam2ego, hw)
                for lvl, hw in enumerate(shapes)]
        return [uv for uv, _ in refs], refs[0][1].any(dim=-1)

    def align_prev_bev(self, prev_bev: torch.Tensor, cur2prev: torch.Tensor) -> torch.Tensor:
        """The previous BEV (B, C, Y, X) resampled onto the current grid by the ego motion cur2prev (B, 4, 4):
        BEVFormer's rotate-and-shift alignment in one step (0 where the current cells were not seen)."""
        return warp_bev(prev_bev, cur2prev, self.grid)

    def forward(self, feats: list[torch.Tensor], intrinsics: torch.Tensor, cam2ego: torch.Tensor,
                prev_bev: torch.Tensor | None = None, cur2prev: torch.Tensor | None = None,
                checkpointing: bool = False) -> torch.Tensor:
        b, n, c = feats[0].shape[:3]
        if n != self.num_cams:
            raise ValueError(f"BEVFormer encoder built for {self.num_cams} cameras (cams_embeds), got {n}")
        if (prev_bev is None) != (cur2prev is None):
            raise ValueError("prev_bev and cur2prev go together: the previous BEV needs the ego motion to align it")
        shapes = tuple(tuple(f.shape[-2:]) for f in feats)
        refs, visible = self._cache.get(intrinsics, cam2ego, shapes, self._geometry)
        training = self.training and torch.is_grad_enabled()
        chunk = (self.chunk_cameras or (1 if checkpointing else 0)) if training else (
            self.chunk_cameras or vt.EVAL_CHUNK_CAMERAS)
        feats = [f + self.cams_embeds[None, :, :, None, None].to(f.dtype)
                 + self.level_embeds[lvl][None, None, :, None, None].to(f.dtype) for lvl, f in enumerate(feats)]
        query = self.bev_embedding.weight[None].expand(b, -1, -1)
        pos = self.positional_encoding()
        prev = current = None
        if prev_bev is not None:
            # BEVFormer's queue with history: (aligned previous BEV, the initial queries) in every layer
            prev = self.align_prev_bev(prev_bev, cur2prev).flatten(2).transpose(1, 2)
            current = query
        for layer in self.encoder["layers"]:
            tsa, sca = layer.attentions
            query = layer.norms[0](tsa(query, pos, prev, current, checkpointing=checkpointing and training))
            query = layer.norms[1](sca(query, pos, feats, refs, visible, chunk=chunk))
            query = layer.norms[2](layer.ffns[0](query))
        return query.transpose(1, 2).reshape(b, c, self.grid.ny, self.grid.nx)
