"""Multi-scale deformable attention (Deformable DETR / DINO) without a compiled extension.

Semantics (identical to the reference CUDA kernel and to ``grid_sample``): a sampling location
``loc`` in [0, 1]^2 is normalised to the (padded) feature map of its level, (0, 0) is the
top-left corner and pixel i has its centre at (i + 0.5) / W.  Bilinear interpolation with
``align_corners=False``; corners outside the map contribute zero (``padding_mode='zeros'``).

Two interchangeable cores:

* ``"grid_sample"``: one ``F.grid_sample`` per level (the reference formulation).
* ``"gather"`` (default): the value maps get a zero border and form one (N*S'*M, D) table; the
  four bilinear corners of every sampling point are row indices into it, combined with the
  products of bilinear and attention weights by one
  ``F.embedding_bag(mode='sum', per_sample_weights=...)``: a fused gather-multiply-sum that
  never materialises the (N*M, D, Lq, P) sample tensor.  Both cores are
  differentiable w.r.t. value, sampling locations and attention weights, on CPU and GPU.

Low-precision inputs (fp16/bf16) are computed in float32 and cast back (like the reference,
which casts fp16 to fp32 around its op): bf16 sampling coordinates would be off by up to half
a pixel on an 80-pixel-wide map.
"""

from __future__ import annotations

import math
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "ms_deform_attn_core",
    "ms_deform_attn_core_grid_sample",
    "ms_deform_attn_core_gather",
    "MSDeformAttn",
    "shapes_as_list",
]

ShapeList = Sequence[tuple[int, int]]


def shapes_as_list(spatial_shapes: Tensor | ShapeList) -> list[tuple[int, int]]:
    """(L, 2) tensor of (H, W) per level, or a sequence of pairs -> list of int pairs."""
    if isinstance(spatial_shapes, Tensor):
        return [(int(h), int(w)) for h, w in spatial_shapes.tolist()]
    return [(int(h), int(w)) for h, w in spatial_shapes]


def ms_deform_attn_core_grid_sample(
    value: Tensor,
    spatial_shapes: Tensor | ShapeList,
    sampling_locations: Tensor,
    attention_weights: Tensor,
) -> Tensor:
    """Reference core with ``F.grid_sample`` (bilinear, zeros, align_corners=False).

    value (N, S, M, D); sampling_locations (N, Lq, M, L, P, 2) as (x, y) in [0, 1];
    attention_weights (N, Lq, M, L, P) -> (N, Lq, M * D).
    """
    shapes = shapes_as_list(spatial_shapes)
    n, s, m, d = value.shape
    _, lq, _, nl, p, _ = sampling_locations.shape
    sizes = [h * w for h, w in shapes]
    if sum(sizes) != s:
        raise ValueError(f"spatial_shapes {shapes} cover {sum(sizes)} tokens, value has {s}")
    per_level = value.split(sizes, dim=1)
    grids = 2.0 * sampling_locations - 1.0
    sampled = []
    for lvl, (h, w) in enumerate(shapes):
        # (N, HW, M, D) -> (N*M, D, H, W)
        v = per_level[lvl].flatten(2).transpose(1, 2).reshape(n * m, d, h, w)
        # (N, Lq, M, P, 2) -> (N*M, Lq, P, 2)
        g = grids[:, :, :, lvl].transpose(1, 2).flatten(0, 1)
        sampled.append(F.grid_sample(v, g, mode="bilinear", padding_mode="zeros", align_corners=False))
    # (N*M, D, Lq, L*P) weighted by (N*M, 1, Lq, L*P)
    stacked = torch.stack(sampled, dim=-2).flatten(-2)
    aw = attention_weights.transpose(1, 2).reshape(n * m, 1, lq, nl * p)
    out = (stacked * aw).sum(-1).view(n, m * d, lq)
    return out.transpose(1, 2).contiguous()


def _padded_value_table(value: Tensor, shapes: list[tuple[int, int]]) -> tuple[Tensor, list[int], list[int]]:
    """Value maps with a zero border (1 row/column before, 2 after) flattened into one
    (N * S' * M, D) table, so that every bilinear corner of a clamped sampling point is a valid
    row and corners outside the map read exact zeros.  Returns (table, level starts in padded
    tokens, padded widths)."""
    n, _, m, d = value.shape
    pieces, starts, widths = [], [], []
    cur = 0
    for lvl, (v, (h, w)) in enumerate(zip(value.split([h * w for h, w in shapes], dim=1), shapes)):
        v = F.pad(v.reshape(n, h, w, m * d), (0, 0, 1, 2, 1, 2))
        pieces.append(v.reshape(n, (h + 3) * (w + 3), m, d))
        starts.append(cur)
        widths.append(w + 3)
        cur += (h + 3) * (w + 3)
    return torch.cat(pieces, 1).reshape(-1, d), starts, widths


def _corner_rows_and_weights(
    shapes: list[tuple[int, int]],
    starts: list[int],
    widths: list[int],
    num_padded_tokens: int,
    sampling_locations: Tensor,
    attention_weights: Tensor,
) -> tuple[Tensor, Tensor]:
    """Rows of the padded table and weights of the 4 bilinear corners, (N*Lq*M, 4*L*P).

    Coordinates are clamped to [-1, size]: beyond that every corner lies in the zero border
    anyway, so no sample changes.  Per-level constants are materialised at (L, P, ...) so that
    elementwise ops broadcast over the leading dimension only, and the corner index is the
    outer dimension of each bag (contiguous writes): both matter for CPU speed."""
    n, lq, m, nl, p, _ = sampling_locations.shape
    dev, dt = sampling_locations.device, sampling_locations.dtype
    b = n * lq * m
    size = torch.tensor([[w, h] for h, w in shapes], dtype=dt, device=dev).view(nl, 1, 2).expand(nl, p, 2).contiguous()
    pix = sampling_locations.reshape(b, nl, p, 2) * size
    pix -= 0.5
    pix.clamp_(min=-1.0)
    pix = torch.minimum(pix, size)
    p0 = pix.floor()
    frac = pix - p0
    fx, fy = frac[..., 0], frac[..., 1]
    aw = attention_weights.reshape(b, nl, p)
    wy1 = fy * aw
    wy0 = aw - wy1  # (1 - fy) * aw
    gx = 1.0 - fx
    weights = torch.stack((wy0 * gx, wy0 * fx, wy1 * gx, wy1 * fx), dim=1)  # (B, 4, L, P)
    itype = torch.int32 if n * num_padded_tokens * m + 4 * max(widths) * m < 2**31 - 1 else torch.long
    # padded token of corner (y0, x0) = start + (y0 + 1) * Wp + (x0 + 1); row = token * M + head
    coef = torch.tensor([[m, w * m] for w in widths], dtype=dt, device=dev).view(nl, 1, 2).expand(nl, p, 2).contiguous()
    off = torch.tensor([(s + w + 1) * m for s, w in zip(starts, widths)], dtype=itype, device=dev).view(nl, 1)
    base = (torch.arange(n, dtype=itype, device=dev).view(n, 1, 1) * (num_padded_tokens * m)
            + torch.arange(m, dtype=itype, device=dev).view(1, 1, m)).expand(n, lq, m).reshape(b, 1, 1)
    # x0 * M + y0 * Wp * M must be an exact integer in floating point: float32 is exact below
    # 2^24, beyond that (huge maps) the index arithmetic is done in float64
    if dt != torch.float64 and (max(h for h, _ in shapes) + 1) * max(widths) * m >= 2**24:
        p0, coef = p0.double(), coef.double()
    token = (p0 * coef).sum(-1).to(itype) + (off + base)
    rows = torch.empty(b, 4, nl, p, dtype=itype, device=dev)
    rows[:, 0] = token
    torch.add(token, m, out=rows[:, 1])
    wp = torch.tensor(widths, dtype=itype, device=dev).view(nl, 1) * m
    torch.add(token, wp, out=rows[:, 2])
    torch.add(rows[:, 2], m, out=rows[:, 3])
    return rows.view(b, 4 * nl * p), weights.view(b, 4 * nl * p)


def ms_deform_attn_core_gather(
    value: Tensor,
    spatial_shapes: Tensor | ShapeList,
    sampling_locations: Tensor,
    attention_weights: Tensor,
) -> Tensor:
    """Fused core: bilinear corners as weighted row gathers (``F.embedding_bag``).

    Same arguments and result as :func:`ms_deform_attn_core_grid_sample`.
    """
    shapes = shapes_as_list(spatial_shapes)
    n, s, m, d = value.shape
    lq = sampling_locations.shape[1]
    if sum(h * w for h, w in shapes) != s:
        raise ValueError(f"spatial_shapes {shapes} do not match value with {s} tokens")
    table, starts, widths = _padded_value_table(value, shapes)
    padded = sum((h + 3) * (w + 3) for h, w in shapes)
    rows, weights = _corner_rows_and_weights(shapes, starts, widths, padded, sampling_locations, attention_weights)
    weights = weights.to(table.dtype)
    if table.device.type == "cpu" and torch.is_grad_enabled() and table.requires_grad:
        out = _WeightedRowSum.apply(rows, table, weights)
    else:
        out = F.embedding_bag(rows, table, per_sample_weights=weights, mode="sum")
    return out.view(n, lq, m * d)


class _WeightedRowSum(torch.autograd.Function):
    """``embedding_bag(rows, table, per_sample_weights=weights, mode='sum')`` with a faster CPU
    backward for the table.

    PyTorch's CPU ``embedding_bag`` dense backward took about 40 % of a training step of the
    tiny model (benchmarks/bench_train.py).  Here the table gradient is the same weighted sum
    read the other way round: the flat rows are sorted once, every table row becomes a bag of
    the (weighted) output gradients that sampled it, and one forward ``embedding_bag`` sums them
    (about 3x faster at the encoder's shapes).  The weights' gradient comes from the stock
    backward with the table detached, which skips the dense table gradient.
    """

    @staticmethod
    def forward(ctx, rows: Tensor, table: Tensor, weights: Tensor) -> Tensor:  # type: ignore[override]
        ctx.save_for_backward(rows, table, weights)
        return F.embedding_bag(rows, table, per_sample_weights=weights, mode="sum")

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out: Tensor) -> tuple[None, Tensor | None, Tensor | None]:  # type: ignore[override]
        rows, table, weights = ctx.saved_tensors
        grad_out = grad_out.contiguous()
        grad_table = grad_weights = None
        if ctx.needs_input_grad[1]:
            flat = rows.reshape(-1)
            sorted_rows, order = flat.sort()
            bag_of_sample = torch.div(order, rows.shape[1], rounding_mode="floor")
            counts = torch.bincount(sorted_rows, minlength=table.shape[0])
            starts = torch.zeros_like(counts)
            torch.cumsum(counts[:-1], 0, out=starts[1:])
            grad_table = F.embedding_bag(bag_of_sample, grad_out, starts, per_sample_weights=weights.reshape(-1)[order], mode="sum")
        if ctx.needs_input_grad[2]:
            with torch.enable_grad():
                w = weights.detach().requires_grad_(True)
                out = F.embedding_bag(rows, table.detach(), per_sample_weights=w, mode="sum")
                (grad_weights,) = torch.autograd.grad(out, w, grad_out)
        return None, grad_table, grad_weights


_CORES = {"gather": ms_deform_attn_core_gather, "grid_sample": ms_deform_attn_core_grid_sample}


def ms_deform_attn_core(
    value: Tensor,
    spatial_shapes: Tensor | ShapeList,
    sampling_locations: Tensor,
    attention_weights: Tensor,
    impl: str = "gather",
) -> Tensor:
    """Dispatch to a core; fp16/bf16 are computed in float32 and cast back."""
    if impl not in _CORES:
        raise ValueError(f"unknown deformable-attention impl {impl!r}; choose one of {sorted(_CORES)}")
    out_dtype = value.dtype
    if out_dtype in (torch.float16, torch.bfloat16):
        value = value.float()
        sampling_locations = sampling_locations.float()
        attention_weights = attention_weights.float()
    elif sampling_locations.dtype != value.dtype:
        sampling_locations = sampling_locations.to(value.dtype)
        attention_weights = attention_weights.to(value.dtype)
    return _CORES[impl](value, spatial_shapes, sampling_locations, attention_weights).to(out_dtype)


class MSDeformAttn(nn.Module):
    """Multi-scale deformable attention module (parameter names as the reference:
    ``sampling_offsets``, ``attention_weights``, ``value_proj``, ``output_proj``).

    Args:
        d_model: channels; n_levels: feature levels L; n_heads: heads M; n_points: points P per
        head and level; impl: ``"gather"`` or ``"grid_sample"`` (numerically equal).
    """

    def __init__(self, d_model: int = 256, n_levels: int = 4, n_heads: int = 8, n_points: int = 4, impl: str = "gather") -> None:
        super().__init__()
        if d_model % n_heads != 0:
            raise ValueError(f"d_model {d_model} must be divisible by n_heads {n_heads}")
        if impl not in _CORES:
            raise ValueError(f"unknown deformable-attention impl {impl!r}")
        self.d_model, self.n_levels, self.n_heads, self.n_points = d_model, n_levels, n_heads, n_points
        self.impl = impl
        self.sampling_offsets = nn.Linear(d_model, n_heads * n_levels * n_points * 2)
        self.attention_weights = nn.Linear(d_model, n_heads * n_levels * n_points)
        self.value_proj = nn.Linear(d_model, d_model)
        self.output_proj = nn.Linear(d_model, d_model)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Reference init: zero offset weights, per-head direction biases scaled by point index."""
        nn.init.constant_(self.sampling_offsets.weight, 0.0)
        theta = torch.arange(self.n_heads, dtype=torch.float32) * (2.0 * math.pi / self.n_heads)
        grid = torch.stack([theta.cos(), theta.sin()], -1)
        grid = grid / grid.abs().max(-1, keepdim=True)[0]
        grid = grid.view(self.n_heads, 1, 1, 2).repeat(1, self.n_levels, self.n_points, 1)
        grid = grid * torch.arange(1, self.n_points + 1, dtype=torch.float32).view(1, 1, -1, 1)
        with torch.no_grad():
            self.sampling_offsets.bias.copy_(grid.reshape(-1))
        nn.init.constant_(self.attention_weights.weight, 0.0)
        nn.init.constant_(self.attention_weights.bias, 0.0)
        nn.init.xavier_uniform_(self.value_proj.weight)
        nn.init.constant_(self.value_proj.bias, 0.0)
        nn.init.xavier_uniform_(self.output_proj.weight)
        nn.init.constant_(self.output_proj.bias, 0.0)

    def forward(
        self,
        query: Tensor,
        reference_points: Tensor,
        input_flatten: Tensor,
        spatial_shapes: Tensor | ShapeList,
        level_start_index: Tensor | None = None,
        input_padding_mask: Tensor | None = None,
    ) -> Tensor:
        """query (N, Lq, C); reference_points (N, Lq, L, 2) as (x, y) or (N, Lq, L, 4) as
        (cx, cy, w, h), normalised to the padded map; input_flatten (N, S, C);
        input_padding_mask (N, S) True = padding.  Returns (N, Lq, C).
        ``level_start_index`` is accepted for signature compatibility (derived from the shapes)."""
        shapes = shapes_as_list(spatial_shapes)
        n, lq, _ = query.shape
        s = input_flatten.shape[1]
        m, nl, p = self.n_heads, self.n_levels, self.n_points
        if len(shapes) != nl:
            raise ValueError(f"got {len(shapes)} feature levels, module built for {nl}")
        value = self.value_proj(input_flatten)
        if input_padding_mask is not None:
            value = value.masked_fill(input_padding_mask[..., None], 0.0)
        value = value.view(n, s, m, self.d_model // m)
        offsets = self.sampling_offsets(query).view(n, lq, m, nl, p, 2)
        weights = self.attention_weights(query).view(n, lq, m, nl * p)
        weights = F.softmax(weights, -1).view(n, lq, m, nl, p)
        if reference_points.shape[-1] == 2:
            normaliser = torch.tensor([[w, h] for h, w in shapes], dtype=query.dtype, device=query.device)
            loc = reference_points[:, :, None, :, None, :] + offsets / normaliser[None, None, None, :, None, :]
        elif reference_points.shape[-1] == 4:
            loc = (
                reference_points[:, :, None, :, None, :2]
                + offsets / p * reference_points[:, :, None, :, None, 2:] * 0.5
            )
        else:
            raise ValueError(f"reference_points last dim must be 2 or 4, got {reference_points.shape[-1]}")
        out = ms_deform_attn_core(value, shapes, loc, weights, impl=self.impl)
        return self.output_proj(out)
