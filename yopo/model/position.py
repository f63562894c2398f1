"""Sine positional encodings: image (per feature map, mask-aware) and query (box) embeddings.

Image PE (DETR-style, normalised): y/x are cumulative counts of valid pixels, normalised to
(0, 2*pi]; channel i of each axis uses frequency T^(2*floor(i/2)/F); sin on even, cos on odd
channels (interleaved); output cat(pos_y, pos_x).  IDEA-Research/DINO uses T = 20 and no
offset; detrex uses T = 10000 and subtracts 0.5 from the cumulative count before normalising.

Both are computed in float32 regardless of the feature dtype, like the reference (whose
constants are float32), and cast by the caller where needed.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

__all__ = ["PositionEmbeddingSine", "sine_embed_for_boxes"]


class PositionEmbeddingSine(nn.Module):
    """Normalised sine PE of a padding mask.

    Args:
        num_pos_feats: channels per axis (hidden_dim // 2).
        temperature_h, temperature_w: frequency bases for y and x (IDEA: 20, detrex: 10000).
        offset: added to the cumulative counts before normalisation (IDEA 0.0, detrex -0.5).
        scale: range of the normalised coordinates (2*pi).
        eps: added to the last cumulative count in the denominator (1e-6).
    """

    def __init__(
        self,
        num_pos_feats: int = 128,
        temperature_h: float = 20.0,
        temperature_w: float = 20.0,
        offset: float = 0.0,
        scale: float = 2.0 * math.pi,
        eps: float = 1e-6,
    ) -> None:
        super().__init__()
        self.num_pos_feats = num_pos_feats
        self.temperature_h = temperature_h
        self.temperature_w = temperature_w
        self.offset = offset
        self.scale = scale
        self.eps = eps

    def _freqs(self, temperature: float, device: torch.device) -> Tensor:
        dim_t = torch.arange(self.num_pos_feats, dtype=torch.float32, device=device)
        return temperature ** (2 * torch.div(dim_t, 2, rounding_mode="floor") / self.num_pos_feats)

    def forward(self, mask: Tensor) -> Tensor:
        """mask (B, H, W) bool, True = padding -> (B, 2 * num_pos_feats, H, W) float32."""
        not_mask = ~mask
        y_embed = not_mask.cumsum(1, dtype=torch.float32)
        x_embed = not_mask.cumsum(2, dtype=torch.float32)
        if self.offset != 0.0:
            y_embed = (y_embed + self.offset) / (y_embed[:, -1:, :] + self.eps) * self.scale
            x_embed = (x_embed + self.offset) / (x_embed[:, :, -1:] + self.eps) * self.scale
        else:
            y_embed = y_embed / (y_embed[:, -1:, :] + self.eps) * self.scale
            x_embed = x_embed / (x_embed[:, :, -1:] + self.eps) * self.scale
        pos_x = x_embed[..., None] / self._freqs(self.temperature_w, mask.device)
        pos_y = y_embed[..., None] / self._freqs(self.temperature_h, mask.device)
        pos_x = torch.stack((pos_x[..., 0::2].sin(), pos_x[..., 1::2].cos()), dim=4).flatten(3)
        pos_y = torch.stack((pos_y[..., 0::2].sin(), pos_y[..., 1::2].cos()), dim=4).flatten(3)
        return torch.cat((pos_y, pos_x), dim=3).permute(0, 3, 1, 2)


def sine_embed_for_boxes(boxes: Tensor, num_pos_feats: int = 128, temperature: float = 10000.0) -> Tensor:
    """Query sine embedding of normalised boxes.

    boxes (..., 2) as (x, y) or (..., 4) as (cx, cy, w, h) in [0, 1] ->
    (..., 2 * F) = cat(pos_y, pos_x) or (..., 4 * F) = cat(pos_y, pos_x, pos_w, pos_h);
    each coordinate times 2*pi divided by temperature^(2*floor(i/2)/F), interleaved sin/cos.
    """
    scale = 2.0 * math.pi
    dim_t = torch.arange(num_pos_feats, dtype=torch.float32, device=boxes.device)
    dim_t = temperature ** (2 * torch.div(dim_t, 2, rounding_mode="floor") / num_pos_feats)

    def one(coord: Tensor) -> Tensor:
        pos = (coord * scale)[..., None] / dim_t
        return torch.stack((pos[..., 0::2].sin(), pos[..., 1::2].cos()), dim=-1).flatten(-2)

    if boxes.shape[-1] == 2:
        return torch.cat((one(boxes[..., 1]), one(boxes[..., 0])), dim=-1)
    if boxes.shape[-1] == 4:
        return torch.cat((one(boxes[..., 1]), one(boxes[..., 0]), one(boxes[..., 2]), one(boxes[..., 3])), dim=-1)
    raise ValueError(f"boxes last dim must be 2 or 4, got {boxes.shape[-1]}")
