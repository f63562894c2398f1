"""YOPO = DINO + the pose head on its queries (paper Fig. 2a), and ``build_model``.

:class:`YOPO` subclasses :class:`yopo.model.dino.DINO`, so its state_dict keys are DINO's
(an official COCO DINO checkpoint loads with only the pose keys missing) plus

* ``pose_head.*``: one pose head **shared by every decoder layer** and by the DN queries, as
  DINO shares its class/box heads across decoder layers (``dec_pred_*_embed_share=True``);
* ``interm_pose_head.*``: a separate head for the proposal stage (the encoder's top-K
  tokens), as DINO's encoder heads (``transformer.enc_out_*``) are separate copies.

Forward contract
----------------
``YOPO.forward(images, masks=None, intrinsics=None, image_sizes=None, targets=None) -> dict``

    images       (B, 3, H, W) ImageNet-normalised, zero-padded; masks (B, H, W) bool, True = pad.
    intrinsics   (B, 3, 3) K of each (augmented / resized) input image; required when the pose
                 head is enabled.
    image_sizes  (B, 2) unpadded (H, W) in pixels; default: the extent of ``~masks``.
    targets      training only (DN queries): per image ``labels``, ``boxes`` (see DINO).

Returns DINO's dict (see :mod:`yopo.model.dino`) where the final output, every
``aux_outputs[l]``, ``interm_outputs`` and, in training, ``dn_meta['output_known_lbs_bboxes']``
and its ``aux_outputs`` additionally hold the pose of their queries:
``pred_center`` (B, N, 2) c_norm, ``pred_uv`` (B, N, 2), ``pred_depth`` (B, N),
``pred_trans`` (B, N, 3), ``pred_rot`` (B, N, S, 3, 3), ``pred_size`` (B, N, S, 3) with
S = num_classes if class-wise else 1 (see :class:`yopo.model.pose_head.PoseHead`).

With ``model.pose_head.enabled: false`` the network and its outputs are plain DINO (with
``num_classes: 91`` and ``num_queries: 900`` the COCO DINO-4scale of IDEA-Research).
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import torch
from torch import Tensor

from ..io import ConfigError
from .denoising import split_dn
from .dino import DINO, dino_kwargs_from_params
from .pose_head import PoseHead

__all__ = ["YOPO", "build_model", "pose_head_kwargs", "image_sizes_from_masks"]

POSE_KEYS = ("pred_center", "pred_uv", "pred_depth", "pred_trans", "pred_rot", "pred_size")


def image_sizes_from_masks(masks: Tensor) -> Tensor:
    """(B, 2) unpadded (H, W) of each image from its padding mask (True = padding, padding bottom/right)."""
    valid = ~masks
    h = valid.any(dim=2).sum(dim=1)
    w = valid.any(dim=1).sum(dim=1)
    return torch.stack((h, w), dim=-1)


class YOPO(DINO):
    """DINO with the YOPO pose head (``pose_head=None``: plain DINO).

    Args:
        pose_head: keyword arguments of :class:`PoseHead` except ``hidden_dim``/``num_classes``
            (``box_conditioning``, ``class_wise``, ``depth_prior``, ``size_prior``, ``detach_box``),
            or None to disable the pose head.
        **dino_kwargs: :class:`DINO` arguments.
    """

    def __init__(self, pose_head: Mapping[str, Any] | None = None, **dino_kwargs: Any) -> None:
        super().__init__(**dino_kwargs)
        self.pose_enabled = pose_head is not None
        if self.pose_enabled:
            cfg = dict(pose_head)
            self.pose_head = PoseHead(self.hidden_dim, self.num_classes, **cfg)
            self.interm_pose_head = PoseHead(self.hidden_dim, self.num_classes, **cfg)

    def forward(
        self,
        images: Tensor,
        masks: Tensor | None = None,
        intrinsics: Tensor | None = None,
        image_sizes: Tensor | None = None,
        targets: Sequence[Mapping[str, Tensor]] | None = None,
    ) -> dict[str, Any]:
        out = super().forward(images, masks, targets)
        if not self.pose_enabled:
            return out
        if intrinsics is None:
            raise ValueError("YOPO.forward: intrinsics (B, 3, 3) are required when the pose head is enabled")
        bsz = images.shape[0]
        intrinsics = torch.as_tensor(intrinsics, device=images.device)
        if intrinsics.shape != (bsz, 3, 3):
            raise ValueError(f"YOPO.forward: intrinsics must be (B, 3, 3) = ({bsz}, 3, 3), got {tuple(intrinsics.shape)}")
        if image_sizes is None:
            if masks is None:
                image_sizes = torch.tensor([list(images.shape[-2:])] * bsz, device=images.device)
            else:
                image_sizes = image_sizes_from_masks(masks)
        image_sizes = torch.as_tensor(image_sizes, device=images.device)
        if image_sizes.shape != (bsz, 2):
            raise ValueError(f"YOPO.forward: image_sizes must be (B, 2) as (H, W), got {tuple(image_sizes.shape)}")

        dn_meta = out["dn_meta"]
        dn_known = dn_meta.get("output_known_lbs_bboxes") if dn_meta else None
        n_layers = len(out["hs"])
        # the shared pose head runs once on the queries of all decoder layers, (L * B, N, D): the
        # same numbers as one call per layer, with L times fewer operations
        hs = torch.stack(out["hs"]).flatten(0, 1)
        boxes = torch.stack(out["layer_boxes"]).flatten(0, 1)
        pose = self.pose_head(hs, boxes, intrinsics.repeat(n_layers, 1, 1), image_sizes.repeat(n_layers, 1))
        for k, v in pose.items():
            dn_part, match_part = split_dn(v.unflatten(0, (n_layers, bsz)), dn_meta, dim=2)
            for l in range(n_layers):
                last = l == n_layers - 1
                (out if last else out["aux_outputs"][l])[k] = match_part[l]
                if dn_known is not None and dn_part is not None:
                    (dn_known if last else dn_known["aux_outputs"][l])[k] = dn_part[l]
        out["interm_outputs"].update(self.interm_pose_head(out["hs_enc"], out["ref_enc"], intrinsics, image_sizes))
        return out


def pose_head_kwargs(head_params: Mapping[str, Any]) -> dict[str, Any]:
    """:class:`PoseHead` keyword arguments from ``params['model']['pose_head']``."""
    return {
        "box_conditioning": list(head_params.get("box_conditioning", ["center", "z"])),
        "class_wise": bool(head_params.get("class_wise", True)),
        "depth_prior": float(head_params.get("depth_prior", 1.0)),
        "size_prior": [float(s) for s in head_params.get("size_prior", [0.15, 0.15, 0.15])],
        "detach_box": bool(head_params.get("detach_box", True)),
    }


def build_model(params: Mapping[str, Any], num_classes: int | None = None) -> YOPO:
    """The network of a (validated) params dict.

    Args:
        params: full params (``params['model']`` is read) or just its ``model`` section.
        num_classes: the dataset's category count (6 NOCS, 10 HouseCat6D); overrides
            ``model.num_classes`` (which, when not null, wins over nothing else; 91 = COCO DINO).
    """
    model = params["model"] if "model" in params else params
    n = num_classes if num_classes is not None else model.get("num_classes")
    if n is None:
        raise ConfigError("model.num_classes is null and no num_classes was given (pass the dataset's category count)")
    kw = dino_kwargs_from_params(model, int(n))
    dn = model.get("dn") or {}
    if not dn.get("enabled", True):
        kw["dn_number"] = 0
    head = model.get("pose_head") or {}
    pose = pose_head_kwargs(head) if head.get("enabled", True) else None
    return YOPO(pose_head=pose, **kw)
