"""Backbones and positional encodings against closed forms and naive re-computations
(mutation-testing round 4: ResNet/FrozenBN, Swin pieces, build_backbone, sine PEs)."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from yopo.model.backbones import build_backbone
from yopo.model.backbones.resnet import RESNET_CONFIGS, FrozenBatchNorm2d, ResNet, ResNetBackbone, conv_norm, interpolate_mask
from yopo.model.backbones.swin import (
    DropPath,
    PatchMerging,
    SwinBackbone,
    SwinTransformer,
    WindowAttention,
    _from_windows,
    _to_windows,
    relative_position_index,
)
from yopo.model.position import PositionEmbeddingSine, sine_embed_for_boxes

TINY_SWIN = dict(embed_dim=8, depths=(2, 2, 2, 2), num_heads=(1, 2, 2, 2), window_size=2)


def _random_frozen_bn(c: int, seed: int = 0) -> FrozenBatchNorm2d:
    g = torch.Generator().manual_seed(seed)
    bn = FrozenBatchNorm2d(c)
    bn.weight.copy_(torch.randn(c, generator=g))
    bn.bias.copy_(torch.randn(c, generator=g))
    bn.running_mean.copy_(torch.randn(c, generator=g))
    bn.running_var.copy_(torch.rand(c, generator=g) * 1e-4)  # small variances: eps = 1e-5 matters
    return bn


# ------------------------------------------------------------------ ResNet


def test_frozen_bn_is_eval_batchnorm_with_eps_1e5_and_folds_into_the_conv():
    """FrozenBN = BatchNorm2d in eval mode (eps 1e-5), and conv_norm's folded convolution
    (W * scale, bias = shift) gives the same numbers as norm(conv(x))."""
    c = 6
    frozen = _random_frozen_bn(c)
    bn = nn.BatchNorm2d(c, eps=1e-5).eval()
    bn.load_state_dict({k: getattr(frozen, k) for k in ("weight", "bias", "running_mean", "running_var")}, strict=False)
    x = torch.randn(2, c, 5, 7, dtype=torch.float64)
    torch.testing.assert_close(frozen.double()(x), bn.double()(x), rtol=1e-9, atol=1e-9)
    conv = nn.Conv2d(3, c, 3, stride=2, padding=1, bias=False).double()
    img = torch.randn(2, 3, 9, 11, dtype=torch.float64)
    torch.testing.assert_close(conv_norm(conv, frozen, img), frozen(conv(img)), rtol=1e-9, atol=1e-9)


def test_frozen_bn_ignores_num_batches_tracked_of_a_torchvision_state_dict():
    """torchvision BatchNorm state dicts hold num_batches_tracked; a strict load must drop it."""
    model = nn.Sequential(FrozenBatchNorm2d(4))
    sd = {"0.weight": torch.full((4,), 2.0), "0.bias": torch.zeros(4), "0.running_mean": torch.zeros(4),
          "0.running_var": torch.ones(4), "0.num_batches_tracked": torch.tensor(7)}
    model.load_state_dict(sd, strict=True)
    assert torch.equal(model[0].weight, torch.full((4,), 2.0))


def test_resnet_stage_shapes_are_exact_strides_4_to_32():
    """Stem 7x7/2 + 3x3/2 max-pool (padding 1) and stride 1 in layer1: stage i of an image whose
    sides are multiples of 32 is exactly (H, W) / (4 * 2**i)."""
    body = ResNet(**RESNET_CONFIGS["resnet_tiny"])
    outs = body(torch.randn(1, 3, 64, 96), stages=(0, 1, 2, 3))
    assert [tuple(o.shape[-2:]) for o in outs] == [(16, 24), (8, 12), (4, 6), (2, 3)]
    assert [o.shape[1] for o in outs] == [16, 32, 64, 128] == body.stage_channels


def test_basic_block_with_stride_and_equal_widths_gets_a_projection():
    """A strided BasicBlock needs the 1x1/2 shortcut even when the width does not change."""
    body = ResNet(block="basic", layers=(1, 1, 1, 1), widths=(8, 8, 8, 8), stem_width=8, norm="gn")
    assert body.layer1[0].downsample is None and body.layer2[0].downsample is not None
    outs = body(torch.randn(1, 3, 64, 64), stages=(1, 2, 3))
    assert [tuple(o.shape[-2:]) for o in outs] == [(8, 8), (4, 4), (2, 2)]


def test_resnet_convolutions_use_kaiming_fan_out():
    """He init with mode fan_out (std = sqrt(2 / (C_out k^2))), as torchvision: the stem conv
    (C_out 16, 7x7: fan_out 784, fan_in 147) tells the two modes apart."""
    torch.manual_seed(0)
    body = ResNet(**RESNET_CONFIGS["resnet_tiny"])
    std = float(body.conv1.weight.detach().std())
    assert abs(std / math.sqrt(2.0 / (16 * 49)) - 1.0) < 0.15


def test_tiny_resnet_groupnorm_uses_up_to_8_groups():
    norms = [m for m in ResNet(**RESNET_CONFIGS["resnet_tiny"]).modules() if isinstance(m, nn.GroupNorm)]
    assert norms and all(m.num_groups == min(8, m.num_channels) for m in norms)
    assert {m.num_groups for m in norms} == {8}


def test_freezing_stem_and_layer1_only_for_r50():
    """The reference trains r50's layer2-4 only (stem and layer1 frozen); the from-scratch tiny
    ResNet trains everything."""
    with torch.device("meta"):
        r50 = build_backbone("r50")
    frozen = {n for n, p in r50.body.named_parameters() if not p.requires_grad}
    assert frozen and all(n.startswith(("conv1", "bn1", "layer1")) for n in frozen)
    assert all(p.requires_grad for n, p in r50.body.named_parameters() if n.startswith(("layer2", "layer3", "layer4")))
    assert not any(isinstance(m, nn.BatchNorm2d) for m in r50.modules())  # FrozenBN buffers only
    tiny = build_backbone("resnet_tiny")
    assert all(p.requires_grad for p in tiny.parameters())
    forced = ResNetBackbone(freeze_stem_and_layer1=True, **RESNET_CONFIGS["resnet_tiny"])
    assert all(p.requires_grad == n.startswith(("layer2", "layer3", "layer4")) for n, p in forced.body.named_parameters())


def test_mask_resize_is_nearest_neighbour():
    """interpolate_mask = nearest neighbour (output j takes input floor(j * in / out)), as the reference."""
    mask = torch.zeros(1, 8, 8, dtype=torch.bool)
    mask[0, :, 5:] = True  # columns 5-7 padded
    small = interpolate_mask(mask, (4, 4))
    assert small[0, 0].tolist() == [False, False, False, True]  # columns 0, 2, 4, 6
    assert torch.equal(small, mask[:, ::2, ::2])


def test_build_backbone_passes_overrides_to_swin():
    bb = build_backbone("swin_tiny_test", return_interm_indices=(2, 3), drop_path_rate=0.0, embed_dim=12)
    assert isinstance(bb, SwinBackbone) and bb.num_channels == [48, 96] and bb.strides == [16, 32]
    assert all(m.p == 0.0 for m in bb.modules() if isinstance(m, DropPath))


# ------------------------------------------------------------------ Swin pieces


def test_relative_position_index_worked_values():
    """Index (dy + ws - 1) * (2ws - 1) + (dx + ws - 1) with (dy, dx) = row/col of token i minus token j."""
    idx = relative_position_index(2)
    # tokens (0,0), (0,1), (1,0), (1,1); row 0: (dy, dx) = (0,0), (0,-1), (-1,0), (-1,-1)
    assert idx[0].tolist() == [4, 3, 1, 0]
    assert idx[3].tolist() == [8, 7, 5, 4]
    assert idx.diagonal().tolist() == [4] * 4 and int(idx.max()) == 8


def test_window_partition_and_its_inverse():
    x = torch.arange(2 * 4 * 6, dtype=torch.float32).view(2, 4, 6, 1)
    win = _to_windows(x, 2)
    assert win.shape == (2 * 2 * 3, 4, 1)
    assert win[0, :, 0].tolist() == [0, 1, 6, 7] and win[1, :, 0].tolist() == [2, 3, 8, 9]
    assert win[3, :, 0].tolist() == [12, 13, 18, 19]
    assert torch.equal(_from_windows(win, 2, 2, 4, 6), x)


def test_window_attention_equals_a_naive_computation():
    """softmax(q k^T / sqrt(head_dim) + B[index] + mask) v per head, then proj."""
    torch.manual_seed(0)
    dim, heads, ws = 8, 2, 2
    att = WindowAttention(dim, ws, heads).double()
    nn.init.normal_(att.relative_position_bias_table, std=1.0)
    n = ws * ws
    x = torch.randn(6, n, dim, dtype=torch.float64)  # 2 images x 3 windows
    mask = torch.zeros(3, n, n, dtype=torch.float64)
    mask[1, 0, 1:] = -100.0
    mask[2, 2:, :2] = -100.0
    got = att(x, mask)
    qkv = att.qkv(x).view(6, n, 3, heads, dim // heads)
    idx = relative_position_index(ws)
    out = torch.zeros(6, n, dim, dtype=torch.float64)
    for w in range(6):
        for h in range(heads):
            q, k, v = qkv[w, :, 0, h], qkv[w, :, 1, h], qkv[w, :, 2, h]
            bias = att.relative_position_bias_table[:, h][idx]  # (n, n): bias[i, j]
            a = (q @ k.T) / math.sqrt(dim // heads) + bias + mask[w % 3]
            out[w, :, h * (dim // heads):(h + 1) * (dim // heads)] = a.softmax(-1) @ v
    torch.testing.assert_close(got, att.proj(out), rtol=1e-9, atol=1e-9)


def _swin_token_dependence(block, h, w, dim):
    """dep[p, q]: does output token p of a block whose MLP outputs zero change with input token q."""
    nn.init.zeros_(block.mlp.fc2.weight)
    nn.init.zeros_(block.mlp.fc2.bias)
    from yopo.model.backbones.swin import shifted_window_mask

    mask = shifted_window_mask(h, w, block.window_size, block.shift or 1, torch.device("cpu"))
    x = torch.randn(1, h * w, dim, dtype=torch.float64)
    base = block(x, h, w, mask)
    dep = torch.zeros(h * w, h * w, dtype=torch.bool)
    kick = torch.randn(dim, dtype=torch.float64)  # not a constant: LayerNorm would remove that
    for q in range(h * w):
        x2 = x.clone()
        x2[0, q] += kick
        dep[:, q] = (block(x2, h, w, mask) - base)[0].abs().amax(-1) > 1e-9
    return dep


def test_swin_blocks_attend_within_plain_then_shifted_windows():
    """4x4 tokens, window 2: block 0 attends within the windows {0,1} x {0,1} ...; block 1 (shift 1)
    within the shifted windows, rows/cols grouped {0}, {1, 2}, {3} (the wrapped window is split
    by the -100 mask)."""
    torch.manual_seed(0)
    dim, h, w = 4, 4, 4
    stage = SwinTransformer(embed_dim=dim, depths=(2,), num_heads=(1,), window_size=2, drop_path_rate=0.0,
                            out_indices=(0,)).layers[0].double()
    assert [b.shift for b in stage.blocks] == [0, 1]

    def expected(groups):
        g = {r: i for i, grp in enumerate(groups) for r in grp}
        return torch.tensor([[g[p // w] == g[q // w] and g[p % w] == g[q % w] for q in range(h * w)] for p in range(h * w)])

    dep0 = _swin_token_dependence(stage.blocks[0], h, w, dim)
    assert torch.equal(dep0, expected([{0, 1}, {2, 3}]))
    dep1 = _swin_token_dependence(stage.blocks[1], h, w, dim)
    assert torch.equal(dep1, expected([{0}, {1, 2}, {3}]))


def test_swin_block_with_silent_branches_is_the_identity():
    """Residual connections around attention and MLP: with both branch outputs zero the block
    returns its input."""
    torch.manual_seed(0)
    stage = SwinTransformer(embed_dim=4, depths=(2,), num_heads=(1,), window_size=2, out_indices=(0,)).layers[0]
    blk = stage.blocks[1]
    for lin in (blk.attn.proj, blk.mlp.fc2):
        nn.init.zeros_(lin.weight)
        nn.init.zeros_(lin.bias)
    x = torch.randn(2, 16, 4)
    from yopo.model.backbones.swin import shifted_window_mask

    torch.testing.assert_close(blk.eval()(x, 4, 4, shifted_window_mask(4, 4, 2, 1, x.device)), x)


def test_patch_merging_concatenation_order():
    """(row, col) offsets (0,0), (1,0), (0,1), (1,1) of every 2x2 neighbourhood, as the reference."""
    pm = PatchMerging(1)
    seen = []
    pm.norm.register_forward_hook(lambda m, i, o: seen.append(i[0]))
    x = torch.tensor([[0.0, 1.0], [10.0, 11.0]]).view(1, 4, 1)  # value = 10 * row + col
    pm(x, 2, 2)
    assert seen[0].flatten().tolist() == [0.0, 10.0, 1.0, 11.0]


def test_swin_on_sides_that_are_not_window_or_merge_multiples():
    """36 x 56 pixels -> 9 x 14 patches (padded to windows of 2 inside each block, odd sides
    zero-padded before merging): stages 9x14, 5x7, 3x4, 2x2."""
    torch.manual_seed(0)
    bb = SwinBackbone((0, 1, 2, 3), drop_path_rate=0.0, **TINY_SWIN).eval()
    mask = torch.zeros(1, 36, 56, dtype=torch.bool)
    with torch.no_grad():
        outs = bb(torch.randn(1, 3, 36, 56), mask)
    assert [tuple(f.shape) for f, _ in outs] == [(1, 8, 9, 14), (1, 16, 5, 7), (1, 32, 3, 4), (1, 64, 2, 2)]
    assert [tuple(m.shape) for _, m in outs] == [(1, 9, 14), (1, 5, 7), (1, 3, 4), (1, 2, 2)]
    assert all(torch.isfinite(f).all() for f, _ in outs)


def test_drop_path_identity_in_eval_and_rescaled_in_training():
    torch.manual_seed(0)
    x = torch.ones(4000, 3)
    dp = DropPath(0.25)
    assert torch.equal(dp.eval()(x), x)
    y = dp.train()(x)
    assert set(y[:, 0].unique().tolist()) <= {0.0, torch.tensor(1.0 / 0.75).item()}
    assert (y == y[:, :1]).all()  # one draw per sample
    assert abs(float(y.mean()) - 1.0) < 0.05
    # a whole Swin in eval mode is deterministic whatever its drop-path rate
    bb = SwinBackbone((3,), drop_path_rate=0.9, **TINY_SWIN).eval()
    img, m = torch.randn(1, 3, 32, 32), torch.zeros(1, 32, 32, dtype=torch.bool)
    with torch.no_grad():
        assert torch.equal(bb(img, m)[0][0], bb(img, m)[0][0])


def test_drop_path_rate_grows_linearly_over_all_blocks():
    sw = SwinTransformer(drop_path_rate=0.7, **TINY_SWIN)
    rates = [blk.drop_path.p for stage in sw.layers for blk in stage.blocks]
    assert rates == pytest.approx([0.1 * i for i in range(8)])


# ------------------------------------------------------------------ positional encodings


def test_detrex_offset_applies_to_x_and_temperatures_are_per_axis():
    mask = torch.zeros(1, 3, 4, dtype=torch.bool)
    y, x = 1, 2  # cumulative counts 2 (rows) and 3 (columns) of 3 and 4
    pe = PositionEmbeddingSine(4, temperature_h=20.0, temperature_w=100.0, offset=-0.5)(mask)
    yn = (2 - 0.5) / (3 + 1e-6) * 2 * math.pi
    xn = (3 - 0.5) / (4 + 1e-6) * 2 * math.pi
    exp = [math.sin(yn), math.cos(yn), math.sin(yn / 20 ** 0.5), math.cos(yn / 20 ** 0.5),
           math.sin(xn), math.cos(xn), math.sin(xn / 100 ** 0.5), math.cos(xn / 100 ** 0.5)]
    torch.testing.assert_close(pe[0, :, y, x], torch.tensor(exp), rtol=0, atol=1e-5)


def test_query_sine_embedding_of_points_and_its_default_temperature():
    pts = torch.tensor([[0.1, 0.2]])  # (x, y)
    emb = sine_embed_for_boxes(pts, num_pos_feats=4)
    # cat(pos_y, pos_x); channel pair 1 at frequency 10000^(2/4) = 100
    exp = [f(2 * math.pi * v / t) for v in (0.2, 0.1) for t in (1.0, 100.0) for f in (math.sin, math.cos)]
    torch.testing.assert_close(emb[0], torch.tensor(exp), rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="2 or 4"):
        sine_embed_for_boxes(torch.zeros(1, 3))
