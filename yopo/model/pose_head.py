"""YOPO pose-estimation head: four MLP branches on the object queries (paper, Method §3.2-3.3).

Per query embedding ``p_i`` (D) and its predicted 2D box ``b_i`` (cxcywh, normalised by the
unpadded image size) the head predicts

* the 2D centre offset, Eq. (c_raw): ``c_raw = MLP_c(Concat(p_i, b_i))`` (or ``MLP_c(p_i)`` when
  ``center`` is not box-conditioned), Eq. (c_norm): ``c_norm = sigmoid(c_raw) + b_{1:2} - 0.5``,
  Eq. (uv): ``u = clamp(W c_norm_x, 0, W)``, ``v = clamp(H c_norm_y, 0, H)``;
* the depth ``z`` in metres, linear space;
* the rotation as the continuous 6D representation, mapped to SO(3) by Gram-Schmidt
  (:func:`yopo.geometry.rotations.rot6d_to_matrix`);
* the anisotropic metric size ``s`` (3,) in metres, linear space;

and the translation by Eq. (back-projection) ``t = z K^-1 [u, v, 1]^T``
(:func:`yopo.geometry.camera.backproject`).

Box conditioning (BC, Table 5) is chosen per branch: any subset of ``{center, z, rot, size}``;
a conditioned branch's first layer takes D + 4 inputs.  Class-wise (CW, Table 3) rotation and
size: those two branches output ``num_classes`` slices; :func:`select_class_slice` picks one
(the GT class in training, the predicted class at inference).  Centre and depth (hence t) are
class-agnostic, as in the paper.

Design choices (the paper is silent):
* Every branch is an MLP of ``num_layers`` (3) Linear layers with hidden width D, the
  structure of DINO's box MLP.
* The box fed to BC and to Eq. (c_norm) is **detached** by default (``detach_box``): the centre
  and depth losses then cannot move the detection box towards the projected 3D centre, which
  the box losses pull elsewhere (the projected centre is not the box centre).
* Initialisation: the last layer of every branch has zero weights (as DINO's box MLP), so at
  the start every query predicts ``c_norm`` = box centre, ``z`` = ``depth_prior``, R = identity
  (6D bias (1,0,0, 0,1,0)) and ``s`` = ``size_prior``: plausible values instead of degenerate
  ones (zero depth, a singular 6D vector).  Both priors are params keys.
"""

from __future__ import annotations

from typing import Iterable, Sequence

import torch
from torch import Tensor, nn

from ..geometry.camera import backproject
from ..geometry.rotations import rot6d_to_matrix
from .transformer import MLP

__all__ = ["BRANCHES", "PoseHead", "select_class_slice", "centre_from_offset", "centre_to_pixels"]

BRANCHES = ("center", "z", "rot", "size")

_IDENTITY_6D = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0)


def centre_from_offset(c_raw: Tensor, box: Tensor) -> Tensor:
    """Eq. (c_norm): sigmoid(c_raw) + b_{1:2} - 0.5, normalised image coordinates (..., 2)."""
    return torch.sigmoid(c_raw) + box[..., :2] - 0.5


def centre_to_pixels(c_norm: Tensor, image_sizes: Tensor) -> Tensor:
    """Eq. (uv): (u, v) = (clamp(W c_x, 0, W), clamp(H c_y, 0, H)); c_norm (B, N, 2), image_sizes (B, 2) as (H, W)."""
    hw = image_sizes.to(c_norm.dtype)
    wh = torch.stack((hw[:, 1], hw[:, 0]), dim=-1)[:, None, :]  # (B, 1, 2) as (W, H)
    uv = c_norm * wh
    return torch.minimum(uv.clamp(min=0.0), wh)


def select_class_slice(x: Tensor, class_ids: Tensor) -> Tensor:
    """Pick one class slice of a class-wise output.

    ``x`` is (..., S, *rest) with S = num_classes (CW) or 1 (class-agnostic); ``class_ids``
    (...) are 0-based class indices with the same leading shape.  Returns (..., *rest).  With
    S = 1 the single slice is returned whatever the class.
    """
    lead = class_ids.dim()
    if x.shape[:lead] != class_ids.shape:
        raise ValueError(f"select_class_slice: leading shape {tuple(x.shape[:lead])} != class_ids {tuple(class_ids.shape)}")
    if x.shape[lead] == 1:
        return x.select(lead, 0)
    idx = class_ids.long().clamp(0, x.shape[lead] - 1)
    rest = x.shape[lead + 1:]
    idx = idx.reshape(*class_ids.shape, 1, *([1] * len(rest))).expand(*class_ids.shape, 1, *rest)
    return x.gather(lead, idx).squeeze(lead)


class PoseHead(nn.Module):
    """The four pose branches.  One instance serves any number of query sets.

    Args:
        hidden_dim: D, width of the queries and of the MLP hidden layers.
        num_classes: number of object classes (the CW slice count).
        box_conditioning: the branches that also see the 2D box (subset of :data:`BRANCHES`).
        class_wise: CW rotation and size (``num_classes`` slices) or one slice.
        num_layers: Linear layers per branch (3 as DINO's box MLP).
        depth_prior: initial depth (metres) of every query.
        size_prior: initial metric size (3,) (metres) of every query.
        detach_box: detach the box fed to BC and Eq. (c_norm) (see the module docstring).
    """

    def __init__(
        self,
        hidden_dim: int,
        num_classes: int,
        box_conditioning: Iterable[str] = ("center", "z"),
        class_wise: bool = True,
        num_layers: int = 3,
        depth_prior: float = 1.0,
        size_prior: Sequence[float] = (0.15, 0.15, 0.15),
        detach_box: bool = True,
    ) -> None:
        super().__init__()
        bc = set(box_conditioning)
        unknown = bc - set(BRANCHES)
        if unknown:
            raise ValueError(f"box_conditioning: unknown branch(es) {sorted(unknown)}; allowed: {', '.join(BRANCHES)}")
        if len(size_prior) != 3:
            raise ValueError(f"size_prior must have 3 values, got {list(size_prior)}")
        self.box_conditioning = tuple(b for b in BRANCHES if b in bc)
        self.num_classes = int(num_classes)
        self.class_wise = bool(class_wise)
        self.detach_box = bool(detach_box)
        slices = self.num_classes if self.class_wise else 1
        self.num_slices = slices

        def branch(name: str, out: int) -> MLP:
            return MLP(hidden_dim + (4 if name in bc else 0), hidden_dim, out, num_layers)

        self.center = branch("center", 2)
        self.depth = branch("z", 1)
        self.rot = branch("rot", 6 * slices)
        self.size = branch("size", 3 * slices)
        self._init_last_layers(float(depth_prior), [float(s) for s in size_prior])

    def _init_last_layers(self, depth_prior: float, size_prior: list[float]) -> None:
        with torch.no_grad():
            for mlp in (self.center, self.depth, self.rot, self.size):
                nn.init.zeros_(mlp.layers[-1].weight)
                nn.init.zeros_(mlp.layers[-1].bias)
            self.depth.layers[-1].bias.fill_(depth_prior)
            self.rot.layers[-1].bias.copy_(torch.tensor(_IDENTITY_6D).repeat(self.num_slices))
            self.size.layers[-1].bias.copy_(torch.tensor(size_prior).repeat(self.num_slices))

    def _input(self, name: str, hs: Tensor, box: Tensor) -> Tensor:
        return torch.cat((hs, box), dim=-1) if name in self.box_conditioning else hs

    def forward(self, hs: Tensor, boxes: Tensor, intrinsics: Tensor, image_sizes: Tensor) -> dict[str, Tensor]:
        """Pose of every query.

        Args:
            hs: (B, N, D) query embeddings (DINO's normalised decoder states or encoder memory).
            boxes: (B, N, 4) the same queries' predicted boxes, cxcywh in [0, 1].
            intrinsics: (B, 3, 3) K of each (augmented, resized) input image.
            image_sizes: (B, 2) unpadded (H, W) in pixels of each input image.

        Returns a dict of float32 tensors (S = num_classes if CW else 1):
            pred_center (B, N, 2) c_norm; pred_uv (B, N, 2) pixels (Eq. uv);
            pred_depth (B, N) metres; pred_trans (B, N, 3) metres (Eq. back-projection);
            pred_rot (B, N, S, 3, 3); pred_size (B, N, S, 3) metres.
        """
        if hs.dim() != 3 or boxes.shape[:2] != hs.shape[:2] or boxes.shape[-1] != 4:
            raise ValueError(f"PoseHead: expected hs (B, N, D) and boxes (B, N, 4), got {tuple(hs.shape)} and {tuple(boxes.shape)}")
        b, n = hs.shape[:2]
        box = boxes.detach() if self.detach_box else boxes
        x_box = box.to(hs.dtype)
        c_raw = self.center(self._input("center", hs, x_box))  # Eq. (c_raw)
        z = self.depth(self._input("z", hs, x_box)).squeeze(-1)
        d6 = self.rot(self._input("rot", hs, x_box)).view(b, n, self.num_slices, 6)
        size = self.size(self._input("size", hs, x_box)).view(b, n, self.num_slices, 3)
        # the geometry runs in float32 even under bf16/fp16 autocast: Gram-Schmidt and K^-1 in
        # 16 bit would leave R visibly non-orthonormal and t off by millimetres
        with torch.autocast(device_type=hs.device.type, enabled=False):
            c_raw, z, d6, size = c_raw.float(), z.float(), d6.float(), size.float()
            c_norm = centre_from_offset(c_raw, box.float())  # Eq. (c_norm)
            uv = centre_to_pixels(c_norm, image_sizes)  # Eq. (uv)
            K = intrinsics.float()[:, None]  # (B, 1, 3, 3) broadcast over queries
            t = backproject(uv, z, K)  # Eq. (back-projection)
            R = rot6d_to_matrix(d6)
        return {
            "pred_center": c_norm,
            "pred_uv": uv,
            "pred_depth": z,
            "pred_trans": t,
            "pred_rot": R,
            "pred_size": size,
        }
