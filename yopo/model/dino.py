"""DINO detector (two-stage deformable DETR with contrastive denoising), pure PyTorch.

This module assembles backbone, input projections, positional encoding, the deformable
transformer and the shared prediction heads.  With ``num_classes=91``, ``num_queries=900``
it is the official IDEA-Research/DINO network: the state_dict keys are identical (shared
heads are registered under both names), so an official ``ckpt['model']`` loads strictly.

Contract with the pose head (``yopo.model.pose_head`` / ``yopo.model.yopo``)
-----------------------------------------------------------------------------
``DINO.forward(images, masks, targets=None) -> dict``

Inputs
    images  (B, 3, H, W) float, ImageNet-normalised, zero-padded to a common size.
    masks   (B, H, W) bool, True = padding.
    targets list of B dicts with ``labels`` (n,) int64 and ``boxes`` (n, 4) cxcywh in [0, 1]
            (normalised by the *unpadded* image size); only used in training mode for the
            contrastive denoising (CDN) queries.  In eval mode no DN queries are made.

Outputs (Q = num_queries, P = pad_size of the DN part, 0 in eval; L = dec_layers; D = hidden_dim)
    pred_logits   (B, Q, C)         last decoder layer, matching queries only.
    pred_boxes    (B, Q, 4)         cxcywh in [0, 1], matching queries only.
    aux_outputs   list of L-1 dicts {pred_logits, pred_boxes} for layers 0..L-2 (matching part).
    interm_outputs {pred_logits (B, Q, C), pred_boxes (B, Q, 4)}: encoder top-Q proposals
                  (two-stage query selection), used for the interm loss.
    interm_outputs_for_matching_pre {pred_logits, pred_boxes = init proposals}.
    dn_meta       None in eval; in training a dict with ``pad_size`` (P), ``num_dn_group``,
                  ``single_pad`` (max GT per image), and ``output_known_lbs_bboxes`` =
                  {pred_logits (B, P, C), pred_boxes (B, P, 4), aux_outputs [...]} (the DN part).
    hs            list of L tensors (B, P + Q, D): *normalised* decoder states of every layer
                  (``decoder.norm(out_l)``), DN queries first.  Predictions of layer l are
                  class_embed(hs[l]) and sigmoid(bbox_embed(hs[l]) + inverse_sigmoid(references[l])).
    references    list of L + 1 tensors (B, P + Q, 4), sigmoid boxes: references[l] is the
                  reference box *input* to layer l (references[0] = encoder anchors, detached);
                  references[l + 1] is the refined box output by layer l (not detached =
                  look-forward-twice).
    layer_boxes   list of L tensors (B, P + Q, 4): the predicted boxes of every layer incl. DN
                  (pred_boxes == layer_boxes[-1][:, P:]).
    layer_logits  list of L tensors (B, P + Q, C), likewise.
    hs_enc        (B, Q, D) encoder output memory gathered at the top-Q tokens (not detached);
                  interm_outputs.pred_logits = enc_out_class_embed(hs_enc).
    ref_enc       (B, Q, 4) sigmoid boxes of those tokens (= interm_outputs.pred_boxes).
    memory        dict with the encoder output for consumers that attend to image features:
                  ``memory`` (B, S, D), ``mask_flatten`` (B, S) bool, ``pos`` (B, S, D)
                  (PE + level embedding), ``spatial_shapes`` (nlvl, 2) int64 (H, W),
                  ``level_start_index`` (nlvl,), ``valid_ratios`` (B, nlvl, 2) (w, h),
                  ``topk_index`` (B, Q) the encoder tokens chosen by the query selection.

Precision: fp32 and fp64 (bitwise-comparable with the reference), bf16/fp16 under
``torch.autocast`` (deformable sampling is computed in fp32).

Splitting a per-query tensor (B, P + Q, ...) into DN and matching parts:
``yopo.model.denoising.split_dn(tensor, dn_meta) -> (dn_part or None, matching_part)``.

Construction: ``DINO(backbone='r50', num_classes=91, num_queries=900, hidden_dim=256, ...)``
with plain keyword arguments, or ``DINO.from_params(params['model'])``.

Equivalence with the reference: with the official state dict loaded strictly and the same
float64 input (a padded batch of two images), backbone features, encoder memory, encoder
top-k outputs, decoder states, references, pred_logits and pred_boxes of the eval forward
match IDEA-Research/DINO (faa8520, its pure-PyTorch attention core) to < 1e-12 for R50 and
Swin-L, 4 and 5 scales (procedure in the Model-I report).
"""

from __future__ import annotations

import copy
import math
from typing import Any, Mapping, Sequence

import torch
from torch import Tensor, nn

from .backbones import build_backbone
from .backbones.resnet import interpolate_mask
from .denoising import dn_post_process, prepare_cdn
from .position import PositionEmbeddingSine
from .transformer import MLP, DeformableTransformer, TransformerOutput, inverse_sigmoid

__all__ = ["DINO", "default_interm_indices", "dino_kwargs_from_params"]


def default_interm_indices(num_feature_levels: int) -> list[int]:
    """Backbone stages feeding the transformer: the last (levels - 1) of C2..C5, plus one extra
    stride-2 level (4-scale: C3, C4, C5 = [1, 2, 3]; 5-scale: C2..C5 = [0, 1, 2, 3])."""
    n = min(max(num_feature_levels - 1, 1), 4)
    return list(range(4 - n, 4))


class DINO(nn.Module):
    """DINO detector; see the module docstring for the forward contract.

    State-dict layout = IDEA-Research/DINO: ``backbone.0.*``, ``input_proj.{i}.{0,1}``,
    ``transformer.*`` (incl. ``transformer.decoder.{class,bbox}_embed.*`` aliases of the shared
    heads and separate ``transformer.enc_out_*`` heads), ``label_enc``, ``class_embed.{l}``,
    ``bbox_embed.{l}``.
    """

    def __init__(
        self,
        backbone: str = "r50",
        num_classes: int = 91,
        num_queries: int = 900,
        hidden_dim: int = 256,
        nheads: int = 8,
        enc_layers: int = 6,
        dec_layers: int = 6,
        dim_feedforward: int = 2048,
        dropout: float = 0.0,
        activation: str = "relu",
        num_feature_levels: int = 4,
        enc_n_points: int = 4,
        dec_n_points: int = 4,
        return_interm_indices: Sequence[int] | None = None,
        pe_temperature: float = 20.0,
        pe_offset: float = 0.0,
        dn_number: int = 100,
        dn_label_noise_ratio: float = 0.5,
        dn_box_noise_scale: float = 1.0,
        dn_labelbook_size: int | None = None,
        gn_groups: int = 32,
        attn_impl: str = "gather",
        backbone_options: Mapping[str, Any] | None = None,
        share_heads: bool = True,
    ) -> None:
        super().__init__()
        if num_feature_levels < 2:
            raise ValueError(f"num_feature_levels must be >= 2 for two-stage DINO, got {num_feature_levels}")
        self.num_classes = num_classes
        self.num_queries = num_queries
        self.hidden_dim = hidden_dim
        self.num_feature_levels = num_feature_levels
        self.dn_number = dn_number
        self.dn_label_noise_ratio = dn_label_noise_ratio
        self.dn_box_noise_scale = dn_box_noise_scale
        self.dn_labelbook_size = num_classes if dn_labelbook_size is None else dn_labelbook_size
        indices = list(return_interm_indices) if return_interm_indices is not None else default_interm_indices(num_feature_levels)
        if len(indices) > num_feature_levels:
            raise ValueError(f"{len(indices)} backbone levels for num_feature_levels={num_feature_levels}")

        # modules are registered in the reference's state_dict order (transformer, label_enc,
        # input_proj, backbone, bbox_embed, class_embed)
        bb = build_backbone(backbone, indices, **dict(backbone_options or {}))
        self.transformer = DeformableTransformer(
            hidden_dim, nheads, enc_layers, dec_layers, dim_feedforward, dropout, activation,
            num_feature_levels, enc_n_points, dec_n_points, num_queries, attn_impl,
        )
        self.label_enc = nn.Embedding(self.dn_labelbook_size + 1, hidden_dim)

        projs = []
        for cin in bb.num_channels:
            projs.append(nn.Sequential(nn.Conv2d(cin, hidden_dim, 1), nn.GroupNorm(gn_groups, hidden_dim)))
        cin = bb.num_channels[-1]
        for _ in range(num_feature_levels - len(bb.num_channels)):
            projs.append(nn.Sequential(nn.Conv2d(cin, hidden_dim, 3, stride=2, padding=1), nn.GroupNorm(gn_groups, hidden_dim)))
            cin = hidden_dim
        self.input_proj = nn.ModuleList(projs)
        for proj in self.input_proj:
            nn.init.xavier_uniform_(proj[0].weight, gain=1)
            nn.init.constant_(proj[0].bias, 0)
        self.backbone = nn.ModuleList([bb])
        self.position = PositionEmbeddingSine(hidden_dim // 2, pe_temperature, pe_temperature, offset=pe_offset)

        class_head = nn.Linear(hidden_dim, num_classes)
        box_head = MLP(hidden_dim, hidden_dim, 4, 3)
        self.reset_head(class_head, box_head)
        # IDEA DINO: one head shared by all decoder layers (share_heads=True), registered under
        # both reference names; detrex: one head per layer (share_heads=False)
        if share_heads:
            self.bbox_embed = nn.ModuleList([box_head] * dec_layers)
            self.class_embed = nn.ModuleList([class_head] * dec_layers)
        else:
            self.bbox_embed = nn.ModuleList(copy.deepcopy(box_head) for _ in range(dec_layers))
            self.class_embed = nn.ModuleList(copy.deepcopy(class_head) for _ in range(dec_layers))
        self.share_heads = share_heads
        self.transformer.decoder.bbox_embed = self.bbox_embed
        self.transformer.decoder.class_embed = self.class_embed
        self.transformer.enc_out_bbox_embed = copy.deepcopy(box_head)
        self.transformer.enc_out_class_embed = copy.deepcopy(class_head)

    @staticmethod
    def reset_head(class_head: nn.Linear, box_head: MLP, prior_prob: float = 0.01) -> None:
        """Reference head init: class bias -log((1 - p) / p), zero last box layer."""
        nn.init.constant_(class_head.bias, -math.log((1 - prior_prob) / prior_prob))
        nn.init.constant_(box_head.layers[-1].weight, 0.0)
        nn.init.constant_(box_head.layers[-1].bias, 0.0)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_params(cls, model_params: Mapping[str, Any], num_classes: int | None = None) -> "DINO":
        """Build from the ``model`` section of params.yaml (see ``dino_kwargs_from_params``)."""
        return cls(**dino_kwargs_from_params(model_params, num_classes))

    # ------------------------------------------------------------------ forward
    def multiscale_features(self, images: Tensor, masks: Tensor) -> tuple[list[Tensor], list[Tensor], list[Tensor], list[Tensor]]:
        """Backbone features, projected levels (incl. extra), level masks and positional encodings."""
        feats = self.backbone[0](images, masks)
        backbone_feats = [f for f, _ in feats]
        srcs, lvl_masks, poss = [], [], []
        for lvl, (f, m) in enumerate(feats):
            srcs.append(self.input_proj[lvl](f))
            lvl_masks.append(m)
            poss.append(self.position(m).to(f.dtype))
        for lvl in range(len(feats), self.num_feature_levels):
            src = self.input_proj[lvl](backbone_feats[-1] if lvl == len(feats) else srcs[-1])
            m = interpolate_mask(masks, src.shape[-2:])
            srcs.append(src)
            lvl_masks.append(m)
            poss.append(self.position(m).to(src.dtype))
        return backbone_feats, srcs, lvl_masks, poss

    def forward(self, images: Tensor, masks: Tensor | None = None, targets: Sequence[Mapping[str, Tensor]] | None = None) -> dict[str, Any]:
        if images.dim() != 4 or images.shape[1] != 3:
            raise ValueError(f"images must be (B, 3, H, W), got {tuple(images.shape)}")
        if masks is None:
            masks = torch.zeros(images.shape[0], *images.shape[-2:], dtype=torch.bool, device=images.device)
        if masks.shape != (images.shape[0],) + tuple(images.shape[-2:]) or masks.dtype != torch.bool:
            raise ValueError(f"masks must be bool (B, H, W) = {(images.shape[0],) + tuple(images.shape[-2:])}, got {masks.dtype} {tuple(masks.shape)}")
        _, srcs, lvl_masks, poss = self.multiscale_features(images, masks)

        dn_label = dn_bbox = attn_mask = dn_meta = None
        if self.training and targets is not None and self.dn_number > 0:
            dn_label, dn_bbox, attn_mask, dn_meta = prepare_cdn(
                targets, self.dn_number, self.dn_label_noise_ratio, self.dn_box_noise_scale,
                # noised labels are real classes (as DINO); the label book only sizes label_enc
                self.num_queries, self.num_classes, self.label_enc,
            )
        tr: TransformerOutput = self.transformer(srcs, lvl_masks, poss, dn_bbox, dn_label, attn_mask)
        hs = list(tr.hs)
        hs[0] = hs[0] + self.label_enc.weight[0, 0] * 0.0  # keeps label_enc in the graph without GT
        if self.share_heads:
            # one call of the shared heads on all layers at once: the same numbers as a loop over
            # layers with L times fewer (small) operations, which is what a CPU step is made of
            stacked = torch.stack(hs)
            refs = torch.stack(tr.references[: len(hs)])
            layer_logits = list(self.class_embed[0](stacked).unbind(0))
            layer_boxes = list((self.bbox_embed[0](stacked) + inverse_sigmoid(refs)).sigmoid().unbind(0))
        else:
            layer_logits = [self.class_embed[l](h) for l, h in enumerate(hs)]
            layer_boxes = [
                (self.bbox_embed[l](h) + inverse_sigmoid(tr.references[l])).sigmoid() for l, h in enumerate(hs)
            ]
        logits, boxes = dn_post_process(layer_logits, layer_boxes, dn_meta)
        interm_logits = self.transformer.enc_out_class_embed(tr.hs_enc)
        return {
            "pred_logits": logits[-1],
            "pred_boxes": boxes[-1],
            "aux_outputs": [{"pred_logits": a, "pred_boxes": b} for a, b in zip(logits[:-1], boxes[:-1])],
            "interm_outputs": {"pred_logits": interm_logits, "pred_boxes": tr.ref_enc},
            "interm_outputs_for_matching_pre": {"pred_logits": interm_logits, "pred_boxes": tr.init_box_proposal},
            "dn_meta": dn_meta,
            "hs": hs,
            "references": tr.references,
            "layer_logits": layer_logits,
            "layer_boxes": layer_boxes,
            "hs_enc": tr.hs_enc,
            "ref_enc": tr.ref_enc,
            "memory": {
                "memory": tr.memory, "mask_flatten": tr.mask_flatten, "pos": tr.pos,
                "spatial_shapes": tr.spatial_shapes, "level_start_index": tr.level_start_index,
                "valid_ratios": tr.valid_ratios, "topk_index": tr.topk_index,
            },
        }


# params.yaml ``model`` keys -> DINO keyword arguments
_PARAM_KEYS = {
    "backbone": "backbone", "num_classes": "num_classes", "num_queries": "num_queries", "hidden_dim": "hidden_dim",
    "nheads": "nheads", "enc_layers": "enc_layers", "dec_layers": "dec_layers", "dim_feedforward": "dim_feedforward",
    "dropout": "dropout", "activation": "activation", "num_feature_levels": "num_feature_levels",
    "enc_n_points": "enc_n_points", "dec_n_points": "dec_n_points", "return_interm_indices": "return_interm_indices",
    "pe_temperature": "pe_temperature", "pe_offset": "pe_offset", "gn_groups": "gn_groups", "attn_impl": "attn_impl",
    "backbone_options": "backbone_options", "share_heads": "share_heads",
}
_DN_KEYS = {"number": "dn_number", "label_noise_ratio": "dn_label_noise_ratio", "box_noise_scale": "dn_box_noise_scale",
            "labelbook_size": "dn_labelbook_size"}


def dino_kwargs_from_params(model_params: Mapping[str, Any], num_classes: int | None = None) -> dict[str, Any]:
    """Translate the ``model`` section of params.yaml into :class:`DINO` keyword arguments.

    Recognised keys: backbone, num_classes, num_queries, hidden_dim, nheads, enc_layers, dec_layers,
    dim_feedforward, dropout, activation, num_feature_levels, enc_n_points, dec_n_points,
    return_interm_indices, pe_temperature, pe_offset, gn_groups, attn_impl, backbone_options,
    share_heads, ``resnet_tiny: {layers, widths, stem_width}`` (the from-scratch backbone's size, used
    when ``backbone`` is resnet_tiny), and ``dn: {enabled, number, label_noise_ratio, box_noise_scale, labelbook_size}`` (flat ``dn_*`` keys
    are accepted too).  Other keys (e.g. ``pose_head``, ``init``) are ignored here.
    """
    kw: dict[str, Any] = {}
    for key, arg in _PARAM_KEYS.items():
        if key in model_params and model_params[key] is not None:
            kw[arg] = model_params[key]
    dn = model_params.get("dn") or {}
    if dn.get("enabled") is False:
        kw["dn_number"] = 0
    for key, arg in _DN_KEYS.items():
        if key == "number" and dn.get("enabled") is False:
            continue
        if key in dn and dn[key] is not None:
            kw[arg] = dn[key]
        if arg in model_params and model_params[arg] is not None:
            kw[arg] = model_params[arg]
    tiny = model_params.get("resnet_tiny")
    if kw.get("backbone") in ("resnet_tiny", "tiny") and isinstance(tiny, Mapping):
        # params' size of the from-scratch ResNet (yopo.model.backbones.resnet.RESNET_CONFIGS keys)
        opts = {k: (tuple(v) if isinstance(v, (list, tuple)) else v) for k, v in tiny.items() if v is not None}
        kw["backbone_options"] = {**opts, **dict(kw.get("backbone_options") or {})}
    if isinstance(kw.get("backbone_options"), Mapping):
        kw["backbone_options"] = dict(kw["backbone_options"])
    if num_classes is not None:
        kw["num_classes"] = num_classes
    return kw
