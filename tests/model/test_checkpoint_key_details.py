"""Detrex decoder-norm mapping (LayerNorms are 1/0 at init, so the
round-trip test cannot see a swap) and the proposals' upper validity bound."""

from __future__ import annotations

import torch

from yopo.model import checkpoints as ck
from yopo.model.transformer import encoder_output_proposals


def test_detrex_decoder_norms_map_by_operation_order():
    """detrex's decoder operation_order is (self_attn, norm, cross_attn, norm, ffn, norm); IDEA's
    layer applies norm2 after self-attention, norm1 after cross-attention, norm3 after the FFN."""
    want = {"norms.0": "norm2", "norms.1": "norm1", "norms.2": "norm3"}
    for src, dst in want.items():
        for leaf in ("weight", "bias"):
            assert ck._detrex_key(f"transformer.decoder.layers.4.{src}.{leaf}", 6, 3) == \
                f"transformer.decoder.layers.4.{dst}.{leaf}"
    # and a converted state dict carries distinct values to the right norms
    sd = {f"transformer.decoder.layers.0.{s}.weight": torch.full((4,), float(k)) for k, s in enumerate(want)}
    conv, _ = ck.detrex_to_idea(sd)
    assert [float(conv[f"transformer.decoder.layers.0.{d}.weight"][0]) for d in want.values()] == [0.0, 1.0, 2.0]


def test_proposals_outside_0_01_to_0_99_are_invalid_at_both_ends():
    # one 1 x 100 level: centres x = (i + 0.5) / 100, y = 0.5, wh = 0.05
    memory = torch.ones(1, 100, 2)
    mask = torch.zeros(1, 100, dtype=torch.bool)
    out, props = encoder_output_proposals(memory, mask, [(1, 100)])
    invalid = torch.isinf(props[0]).all(-1)
    assert invalid.tolist() == [i in (0, 99) for i in range(100)]  # 0.005 < 0.01 and 0.995 > 0.99
    assert out[0, 99].abs().sum() == 0 and out[0, 98].abs().sum() == 2
    torch.testing.assert_close(props[0, 98].sigmoid(), torch.tensor([0.985, 0.5, 0.05, 0.05]))
