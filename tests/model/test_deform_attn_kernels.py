"""MSDeformAttn: argument checks, precision handling and the reference initialisation.

* both cores and the module name a wrong argument (token count, level count, heads, impl)
  instead of failing deep inside a reshape or computing on misaligned levels;
* fp16 inputs are computed in float32 and cast back, exactly like bf16;
* the init is Deformable DETR's (reference/dino.md 2.5): zero offset weights, offset biases
  pointing head h in direction 2*pi*h/M scaled to the unit square and multiplied by the point
  index 1..P, zero attention weights (uniform softmax), zero projection biases.
"""

import math

import pytest
import torch

from yopo.model.deform_attn import MSDeformAttn, ms_deform_attn_core, ms_deform_attn_core_grid_sample

SHAPES = [(5, 7), (3, 4), (2, 2)]


def _inputs(n=2, lq=6, m=2, d=3, p=3, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    s = sum(h * w for h, w in SHAPES)
    value = torch.randn(n, s, m, d, generator=g, dtype=dtype)
    loc = torch.rand(n, lq, m, len(SHAPES), p, 2, generator=g, dtype=dtype) * 1.2 - 0.1
    aw = torch.rand(n, lq, m, len(SHAPES), p, generator=g, dtype=dtype)
    return value, loc, aw


def test_grid_sample_core_names_a_token_count_mismatch():
    value, loc, aw = _inputs()
    with pytest.raises(ValueError, match="tokens"):
        ms_deform_attn_core_grid_sample(value, [(5, 7), (3, 4)], loc[:, :, :, :2], aw[:, :, :, :2])
    with pytest.raises(ValueError, match="tokens"):
        ms_deform_attn_core(value, [(5, 7), (3, 4)], loc[:, :, :, :2], aw[:, :, :, :2], impl="grid_sample")


@pytest.mark.parametrize("impl", ["gather", "grid_sample"])
def test_fp16_is_computed_in_float32_and_cast_back(impl):
    value, loc, aw = (t.half() for t in _inputs(lq=20, m=2, d=8, p=4, seed=4))
    got = ms_deform_attn_core(value, SHAPES, loc, aw, impl=impl)
    assert got.dtype == torch.float16
    expect = ms_deform_attn_core(value.float(), SHAPES, loc.float(), aw.float(), impl=impl).half()
    torch.testing.assert_close(got, expect, rtol=0, atol=0)


def test_module_names_bad_construction_arguments():
    with pytest.raises(ValueError, match="divisible"):
        MSDeformAttn(d_model=10, n_levels=1, n_heads=3, n_points=1)
    with pytest.raises(ValueError, match="impl"):
        MSDeformAttn(d_model=8, n_levels=1, n_heads=2, n_points=1, impl="cuda")


def test_module_names_a_wrong_number_of_levels():
    mod = MSDeformAttn(d_model=8, n_levels=3, n_heads=2, n_points=2).double()
    s = sum(h * w for h, w in SHAPES[:2])
    x = torch.randn(1, s, 8, dtype=torch.float64)
    with pytest.raises(ValueError, match="2 feature levels, module built for 3"):
        mod(torch.randn(1, 4, 8, dtype=torch.float64), torch.rand(1, 4, 3, 2, dtype=torch.float64), x, SHAPES[:2])


def test_sampling_offset_bias_init_closed_form():
    m, nl, p = 8, 2, 3
    mod = MSDeformAttn(d_model=16, n_levels=nl, n_heads=m, n_points=p)
    assert mod.sampling_offsets.weight.abs().max() == 0
    bias = mod.sampling_offsets.bias.detach().view(m, nl, p, 2)
    # head h: direction (cos, sin)(2 pi h / 8) divided by its largest |component| -> a point on
    # the unit square's border: (1,0) (1,1) (0,1) (-1,1) (-1,0) (-1,-1) (0,-1) (1,-1)
    dirs = torch.tensor([[1, 0], [1, 1], [0, 1], [-1, 1], [-1, 0], [-1, -1], [0, -1], [1, -1]], dtype=torch.float32)
    for lv in range(nl):
        for pt in range(p):
            torch.testing.assert_close(bias[:, lv, pt], dirs * (pt + 1), rtol=0, atol=1e-5)
    # 3 heads: 0, 120, 240 degrees; the 120-degree direction is (cos, sin) / sin
    mod3 = MSDeformAttn(d_model=6, n_levels=1, n_heads=3, n_points=1)
    c, s = math.cos(2 * math.pi / 3), math.sin(2 * math.pi / 3)
    torch.testing.assert_close(mod3.sampling_offsets.bias.detach().view(3, 2)[1], torch.tensor([c / s, 1.0]),
                               rtol=0, atol=1e-6)


def test_init_gives_uniform_attention_and_zero_projection_biases():
    torch.manual_seed(0)
    mod = MSDeformAttn(d_model=8, n_levels=len(SHAPES), n_heads=2, n_points=2).double()
    for lin in (mod.attention_weights, mod.value_proj, mod.output_proj):
        assert lin.bias.abs().max() == 0
    assert mod.attention_weights.weight.abs().max() == 0
    # behaviour: with a constant value map, every sample inside the maps reads the constant,
    # uniform attention averages it, and zero biases keep it linear in the input
    s = sum(h * w for h, w in SHAPES)
    x = torch.ones(1, s, 8, dtype=torch.float64)
    query = torch.randn(1, 3, 8, dtype=torch.float64) * 5
    ref = torch.full((1, 3, len(SHAPES), 4), 0.5, dtype=torch.float64)
    ref[..., 2:] = 0.01  # tiny boxes: every sampling point stays inside every map
    out = mod(query, ref, x, SHAPES)
    expect = mod.output_proj.weight @ (mod.value_proj.weight @ torch.ones(8, dtype=torch.float64))
    torch.testing.assert_close(out[0], expect.expand(3, 8), rtol=0, atol=1e-12)
    torch.testing.assert_close(mod(query, ref, 2 * x, SHAPES), 2 * out, rtol=0, atol=1e-12)
