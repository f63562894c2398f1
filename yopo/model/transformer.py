"""DINO's deformable transformer: encoder, two-stage query selection, decoder.

* Encoder: post-norm layers of multi-scale deformable self-attention (query = src + pos,
  value = src) and a ReLU FFN; no final norm.
* Two-stage "standard" query selection with *mixed* query selection: every encoder token
  proposes a box (grid centre, wh = 0.05 * 2^level) refined by ``enc_out_bbox_embed``; the
  top-Q tokens by max class logit give the (detached) anchors, the content queries are the
  learned ``tgt_embed``.
* Decoder: post-norm layers SA -> norm2, deformable CA -> norm1, FFN -> norm3; query_pos =
  ref_point_head(sine(ref box)); iterative box refinement with look-forward-twice (the next
  layer gets the detached refined box, the returned reference keeps the graph).

Constant tensors (reference points, proposals, valid ratios) are computed in float32 like the
reference implementation, so a float64 run is bitwise comparable with it.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .deform_attn import MSDeformAttn
from .position import sine_embed_for_boxes

__all__ = [
    "MLP",
    "inverse_sigmoid",
    "valid_ratio",
    "encoder_reference_points",
    "encoder_output_proposals",
    "DeformableEncoderLayer",
    "DeformableEncoder",
    "DeformableDecoderLayer",
    "DeformableDecoder",
    "DeformableTransformer",
    "TransformerOutput",
]


def inverse_sigmoid(x: Tensor, eps: float = 1e-3) -> Tensor:
    """log(x / (1 - x)) with x clamped to [0, 1] and both terms to >= eps (1e-3, as DINO)."""
    x = x.clamp(min=0, max=1)
    return torch.log(x.clamp(min=eps) / (1 - x).clamp(min=eps))


class MLP(nn.Module):
    """``num_layers`` Linear layers with ReLU between (keys ``layers.{i}``)."""

    def __init__(self, input_dim: int, hidden_dim: int, output_dim: int, num_layers: int) -> None:
        super().__init__()
        dims = [input_dim] + [hidden_dim] * (num_layers - 1)
        outs = [hidden_dim] * (num_layers - 1) + [output_dim]
        self.layers = nn.ModuleList(nn.Linear(i, o) for i, o in zip(dims, outs))

    def forward(self, x: Tensor) -> Tensor:
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < last:
                x = F.relu(x)
        return x


def valid_ratio(mask: Tensor) -> Tensor:
    """(B, H, W) padding mask -> (B, 2) float32 (valid_W / W, valid_H / H), measured on the
    first row / column as the reference."""
    _, h, w = mask.shape
    valid_h = (~mask[:, :, 0]).sum(1)
    valid_w = (~mask[:, 0, :]).sum(1)
    return torch.stack([valid_w.float() / w, valid_h.float() / h], -1)


def encoder_reference_points(shapes: Sequence[tuple[int, int]], valid_ratios: Tensor) -> Tensor:
    """Token centres of every level normalised by its valid size, then scaled to every level:
    (B, S, L, 2) as (x, y), float32."""
    refs = []
    dev = valid_ratios.device
    for lvl, (h, w) in enumerate(shapes):
        ys = torch.linspace(0.5, h - 0.5, h, dtype=torch.float32, device=dev)
        xs = torch.linspace(0.5, w - 0.5, w, dtype=torch.float32, device=dev)
        ref_y, ref_x = torch.meshgrid(ys, xs, indexing="ij")
        ref_y = ref_y.reshape(-1)[None] / (valid_ratios[:, None, lvl, 1] * h)
        ref_x = ref_x.reshape(-1)[None] / (valid_ratios[:, None, lvl, 0] * w)
        refs.append(torch.stack((ref_x, ref_y), -1))
    ref = torch.cat(refs, 1)
    return ref[:, :, None] * valid_ratios[:, None]


def encoder_output_proposals(
    memory: Tensor, mask_flatten: Tensor, shapes: Sequence[tuple[int, int]], base_wh: float = 0.05
) -> tuple[Tensor, Tensor]:
    """One box proposal per encoder token: centre ((x + 0.5) / valid_W, (y + 0.5) / valid_H),
    size base_wh * 2^level.  Returns (memory with padded/invalid tokens zeroed, proposals as
    logits with +inf at padded tokens and where any coordinate is outside (0.01, 0.99))."""
    n = memory.shape[0]
    dev = memory.device
    proposals = []
    cur = 0
    for lvl, (h, w) in enumerate(shapes):
        m = mask_flatten[:, cur: cur + h * w].view(n, h, w)
        valid_h = (~m[:, :, 0]).sum(1)
        valid_w = (~m[:, 0, :]).sum(1)
        gy, gx = torch.meshgrid(
            torch.linspace(0, h - 1, h, dtype=torch.float32, device=dev),
            torch.linspace(0, w - 1, w, dtype=torch.float32, device=dev),
            indexing="ij",
        )
        grid = torch.stack([gx, gy], -1)
        scale = torch.stack([valid_w, valid_h], -1).view(n, 1, 1, 2)
        grid = (grid.unsqueeze(0).expand(n, -1, -1, -1) + 0.5) / scale
        wh = torch.ones_like(grid) * base_wh * (2.0**lvl)
        proposals.append(torch.cat((grid, wh), -1).view(n, -1, 4))
        cur += h * w
    props = torch.cat(proposals, 1)
    valid = ((props > 0.01) & (props < 0.99)).all(-1, keepdim=True)
    props = torch.log(props / (1 - props))
    props = props.masked_fill(mask_flatten.unsqueeze(-1), float("inf")).masked_fill(~valid, float("inf"))
    out = memory.masked_fill(mask_flatten.unsqueeze(-1), 0.0).masked_fill(~valid, 0.0)
    return out, props


def _activation(name: str):
    # in place where possible: the FFN hidden tensor is the largest temporary of the encoder
    acts = {"relu": lambda x: F.relu(x, inplace=True), "gelu": F.gelu}
    if name not in acts:
        raise ValueError(f"unknown transformer activation {name!r}")
    return acts[name]


FFN_CHUNK_TOKENS = 1024


def feed_forward(linear1: nn.Linear, linear2: nn.Linear, activation, dropout: nn.Module, x: Tensor) -> Tensor:
    """linear2(dropout(act(linear1(x)))); without autograd, tokens are processed in chunks of
    FFN_CHUNK_TOKENS (row-wise op: same result, smaller temporaries, faster on CPU)."""
    if torch.is_grad_enabled() or x.shape[-2] <= FFN_CHUNK_TOKENS:
        return linear2(dropout(activation(linear1(x))))
    return torch.cat([linear2(dropout(activation(linear1(c)))) for c in x.split(FFN_CHUNK_TOKENS, dim=-2)], dim=-2)


class DeformableEncoderLayer(nn.Module):
    def __init__(self, d_model: int = 256, d_ffn: int = 2048, dropout: float = 0.0, activation: str = "relu",
                 n_levels: int = 4, n_heads: int = 8, n_points: int = 4, attn_impl: str = "gather") -> None:
        super().__init__()
        self.self_attn = MSDeformAttn(d_model, n_levels, n_heads, n_points, impl=attn_impl)
        self.dropout1 = nn.Dropout(dropout)
        self.norm1 = nn.LayerNorm(d_model)
        self.linear1 = nn.Linear(d_model, d_ffn)
        self.activation = _activation(activation)
        self.dropout2 = nn.Dropout(dropout)
        self.linear2 = nn.Linear(d_ffn, d_model)
        self.dropout3 = nn.Dropout(dropout)
        self.norm2 = nn.LayerNorm(d_model)

    def forward(self, src: Tensor, pos: Tensor, reference_points: Tensor, shapes, level_start_index: Tensor,
                padding_mask: Tensor | None) -> Tensor:
        src2 = self.self_attn(src + pos, reference_points, src, shapes, level_start_index, padding_mask)
        src = self.norm1(src + self.dropout1(src2))
        src2 = feed_forward(self.linear1, self.linear2, self.activation, self.dropout2, src)
        return self.norm2(src + self.dropout3(src2))


class DeformableEncoder(nn.Module):
    def __init__(self, layer: DeformableEncoderLayer, num_layers: int) -> None:
        super().__init__()
        self.layers = nn.ModuleList(copy.deepcopy(layer) for _ in range(num_layers))

    def forward(self, src: Tensor, pos: Tensor, shapes, level_start_index: Tensor, valid_ratios: Tensor,
                padding_mask: Tensor) -> Tensor:
        ref = encoder_reference_points(shapes, valid_ratios)
        out = src
        for layer in self.layers:
            out = layer(out, pos, ref, shapes, level_start_index, padding_mask)
        return out


class DeformableDecoderLayer(nn.Module):
    """SA (nn.MultiheadAttention) -> norm2; deformable CA -> norm1; FFN -> norm3 (reference names)."""

    def __init__(self, d_model: int = 256, d_ffn: int = 2048, dropout: float = 0.0, activation: str = "relu",
                 n_levels: int = 4, n_heads: int = 8, n_points: int = 4, attn_impl: str = "gather") -> None:
        super().__init__()
        self.cross_attn = MSDeformAttn(d_model, n_levels, n_heads, n_points, impl=attn_impl)
        self.dropout1 = nn.Dropout(dropout)
        self.norm1 = nn.LayerNorm(d_model)
        self.self_attn = nn.MultiheadAttention(d_model, n_heads, dropout=dropout, batch_first=True)
        self.dropout2 = nn.Dropout(dropout)
        self.norm2 = nn.LayerNorm(d_model)
        self.linear1 = nn.Linear(d_model, d_ffn)
        self.activation = _activation(activation)
        self.dropout3 = nn.Dropout(dropout)
        self.linear2 = nn.Linear(d_ffn, d_model)
        self.dropout4 = nn.Dropout(dropout)
        self.norm3 = nn.LayerNorm(d_model)

    def forward(self, tgt: Tensor, query_pos: Tensor, reference_points: Tensor, memory: Tensor,
                memory_padding_mask: Tensor | None, shapes, level_start_index: Tensor,
                self_attn_mask: Tensor | None = None) -> Tensor:
        q = k = tgt + query_pos
        tgt2 = self.self_attn(q, k, tgt, attn_mask=self_attn_mask, need_weights=False)[0]
        tgt = self.norm2(tgt + self.dropout2(tgt2))
        tgt2 = self.cross_attn(tgt + query_pos, reference_points, memory, shapes, level_start_index, memory_padding_mask)
        tgt = self.norm1(tgt + self.dropout1(tgt2))
        tgt2 = feed_forward(self.linear1, self.linear2, self.activation, self.dropout3, tgt)
        return self.norm3(tgt + self.dropout4(tgt2))


class DeformableDecoder(nn.Module):
    """Decoder with box refinement; ``bbox_embed`` / ``class_embed`` are attached by the detector
    (the shared heads, registered here too so the reference key names exist)."""

    def __init__(self, layer: DeformableDecoderLayer, num_layers: int, d_model: int = 256) -> None:
        super().__init__()
        self.layers = nn.ModuleList(copy.deepcopy(layer) for _ in range(num_layers))
        self.norm = nn.LayerNorm(d_model)
        self.ref_point_head = MLP(2 * d_model, d_model, d_model, 2)
        self.d_model = d_model
        self.bbox_embed: nn.ModuleList | None = None
        self.class_embed: nn.ModuleList | None = None

    def forward(self, tgt: Tensor, memory: Tensor, memory_padding_mask: Tensor, refpoints_unsigmoid: Tensor,
                shapes, level_start_index: Tensor, valid_ratios: Tensor,
                self_attn_mask: Tensor | None = None) -> tuple[list[Tensor], list[Tensor]]:
        """tgt (B, Q, D); refpoints_unsigmoid (B, Q, 4) -> (hs: L x (B, Q, D) normalised states,
        references: L + 1 x (B, Q, 4) sigmoid boxes, references[0] the input anchors)."""
        if self.bbox_embed is None:
            raise RuntimeError("decoder.bbox_embed must be attached before the forward")
        out = tgt
        hs: list[Tensor] = []
        ref = refpoints_unsigmoid.sigmoid()
        refs = [ref]
        vr4 = torch.cat([valid_ratios, valid_ratios], -1)[:, None]  # (B, 1, L, 4)
        for lid, layer in enumerate(self.layers):
            ref_in = ref[:, :, None] * vr4
            query_pos = self.ref_point_head(sine_embed_for_boxes(ref_in[:, :, 0, :], self.d_model // 2))
            out = layer(out, query_pos, ref_in, memory, memory_padding_mask, shapes, level_start_index, self_attn_mask)
            new_ref = (self.bbox_embed[lid](out) + inverse_sigmoid(ref)).sigmoid()
            ref = new_ref.detach()
            refs.append(new_ref)  # look-forward-twice: the returned box keeps its graph
            hs.append(self.norm(out))
        return hs, refs


@dataclass
class TransformerOutput:
    """Everything the detector and the pose head need from one transformer pass."""

    hs: list[Tensor]  # L x (B, P + Q, D), normalised decoder states (DN first)
    references: list[Tensor]  # L + 1 x (B, P + Q, 4) sigmoid boxes
    hs_enc: Tensor  # (B, Q, D) gathered encoder output memory (top-Q tokens)
    ref_enc: Tensor  # (B, Q, 4) sigmoid boxes of the top-Q tokens
    init_box_proposal: Tensor  # (B, Q, 4) sigmoid un-refined proposals of the top-Q tokens
    topk_index: Tensor  # (B, Q) token indices of the selection
    memory: Tensor  # (B, S, D) encoder output
    mask_flatten: Tensor  # (B, S) bool
    pos: Tensor  # (B, S, D) PE + level embedding
    spatial_shapes: Tensor  # (L, 2) int64 (H, W)
    level_start_index: Tensor  # (L,)
    valid_ratios: Tensor  # (B, L, 2)


class DeformableTransformer(nn.Module):
    def __init__(self, d_model: int = 256, nhead: int = 8, num_encoder_layers: int = 6, num_decoder_layers: int = 6,
                 dim_feedforward: int = 2048, dropout: float = 0.0, activation: str = "relu",
                 num_feature_levels: int = 4, enc_n_points: int = 4, dec_n_points: int = 4,
                 num_queries: int = 900, attn_impl: str = "gather", proposal_base_wh: float = 0.05) -> None:
        super().__init__()
        self.d_model, self.num_queries, self.num_feature_levels = d_model, num_queries, num_feature_levels
        self.num_decoder_layers = num_decoder_layers
        self.proposal_base_wh = proposal_base_wh
        self.level_embed = nn.Parameter(torch.empty(num_feature_levels, d_model))
        enc_layer = DeformableEncoderLayer(d_model, dim_feedforward, dropout, activation, num_feature_levels, nhead, enc_n_points, attn_impl)
        self.encoder = DeformableEncoder(enc_layer, num_encoder_layers)
        dec_layer = DeformableDecoderLayer(d_model, dim_feedforward, dropout, activation, num_feature_levels, nhead, dec_n_points, attn_impl)
        self.decoder = DeformableDecoder(dec_layer, num_decoder_layers, d_model)
        self.tgt_embed = nn.Embedding(num_queries, d_model)
        self.enc_output = nn.Linear(d_model, d_model)
        self.enc_output_norm = nn.LayerNorm(d_model)
        # attached by the detector (separate copies of the prediction heads)
        self.enc_out_class_embed: nn.Module | None = None
        self.enc_out_bbox_embed: nn.Module | None = None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Reference init: xavier on every matrix, then MSDeformAttn init, level_embed ~ N(0, 1)."""
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)
        for m in self.modules():
            if isinstance(m, MSDeformAttn):
                m.reset_parameters()
        nn.init.normal_(self.level_embed)

    def forward(self, srcs: Sequence[Tensor], masks: Sequence[Tensor], pos_embeds: Sequence[Tensor],
                dn_query_bbox: Tensor | None = None, dn_query_label: Tensor | None = None,
                attn_mask: Tensor | None = None) -> TransformerOutput:
        """srcs / masks / pos_embeds: per level (B, D, H, W) / (B, H, W) / (B, D, H, W).
        dn_query_bbox (B, P, 4) logits and dn_query_label (B, P, D) are prepended in training."""
        if self.enc_out_class_embed is None or self.enc_out_bbox_embed is None:
            raise RuntimeError("enc_out_class_embed / enc_out_bbox_embed must be attached before the forward")
        src_flat, mask_flat, pos_flat, shapes = [], [], [], []
        for lvl, (src, mask, pos) in enumerate(zip(srcs, masks, pos_embeds)):
            b, c, h, w = src.shape
            shapes.append((h, w))
            src_flat.append(src.flatten(2).transpose(1, 2))
            mask_flat.append(mask.flatten(1))
            pos_flat.append(pos.flatten(2).transpose(1, 2) + self.level_embed[lvl].view(1, 1, -1))
        src_flatten = torch.cat(src_flat, 1)
        mask_flatten = torch.cat(mask_flat, 1)
        pos_flatten = torch.cat(pos_flat, 1)
        dev = src_flatten.device
        spatial_shapes = torch.as_tensor(shapes, dtype=torch.long, device=dev)
        level_start_index = torch.cat((spatial_shapes.new_zeros((1,)), spatial_shapes.prod(1).cumsum(0)[:-1]))
        valid_ratios = torch.stack([valid_ratio(m) for m in masks], 1)

        memory = self.encoder(src_flatten, pos_flatten, shapes, level_start_index, valid_ratios, mask_flatten)

        # two-stage "standard" query selection
        bs = memory.shape[0]
        k = self.num_queries
        if memory.shape[1] < k:
            raise ValueError(f"the image gives {memory.shape[1]} encoder tokens, fewer than num_queries={k}; "
                             "use larger images or fewer queries")
        out_memory, proposals = encoder_output_proposals(memory, mask_flatten, shapes, self.proposal_base_wh)
        out_memory = self.enc_output_norm(self.enc_output(out_memory))
        enc_class = self.enc_out_class_embed(out_memory)
        enc_coord_unsig = self.enc_out_bbox_embed(out_memory) + proposals
        topk = torch.topk(enc_class.max(-1)[0], k, dim=1)[1]
        idx4 = topk.unsqueeze(-1).expand(-1, -1, 4)
        ref_undetach = torch.gather(enc_coord_unsig, 1, idx4)
        init_box_proposal = torch.gather(proposals, 1, idx4).sigmoid()
        hs_enc = torch.gather(out_memory, 1, topk.unsqueeze(-1).expand(-1, -1, self.d_model))
        refpoints = ref_undetach.detach()
        tgt = self.tgt_embed.weight[None].expand(bs, -1, -1).to(memory.dtype)
        if dn_query_bbox is not None:
            refpoints = torch.cat([dn_query_bbox.to(refpoints.dtype), refpoints], 1)
            tgt = torch.cat([dn_query_label.to(tgt.dtype), tgt], 1)

        hs, references = self.decoder(tgt, memory, mask_flatten, refpoints, shapes, level_start_index, valid_ratios, attn_mask)
        return TransformerOutput(
            hs=hs, references=references, hs_enc=hs_enc, ref_enc=ref_undetach.sigmoid(),
            init_box_proposal=init_box_proposal, topk_index=topk, memory=memory, mask_flatten=mask_flatten,
            pos=pos_flatten, spatial_shapes=spatial_shapes, level_start_index=level_start_index, valid_ratios=valid_ratios,
        )
