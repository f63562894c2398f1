"""Multi-scale deformable attention vs a naive per-sample loop (bilinear, zeros outside)."""

import math

import pytest
import torch

from yopo.model.deform_attn import (
    MSDeformAttn,
    ms_deform_attn_core,
    ms_deform_attn_core_gather,
    ms_deform_attn_core_grid_sample,
)

SHAPES = [(5, 7), (3, 4), (2, 2)]


def naive_core(value, shapes, loc, aw):
    """Literal definition: pixel (i + 0.5) / W <-> loc; bilinear over the 4 neighbours,
    neighbours outside the map count as 0."""
    n, s, m, d = value.shape
    _, lq, _, nl, p, _ = loc.shape
    out = torch.zeros(n, lq, m, d, dtype=value.dtype)
    starts = [0]
    for h, w in shapes[:-1]:
        starts.append(starts[-1] + h * w)
    for b in range(n):
        for q in range(lq):
            for hd in range(m):
                acc = torch.zeros(d, dtype=value.dtype)
                for lv, (h, w) in enumerate(shapes):
                    fmap = value[b, starts[lv]: starts[lv] + h * w, hd].view(h, w, d)
                    for pt in range(p):
                        x = loc[b, q, hd, lv, pt, 0].item() * w - 0.5
                        y = loc[b, q, hd, lv, pt, 1].item() * h - 0.5
                        x0, y0 = math.floor(x), math.floor(y)
                        sample = torch.zeros(d, dtype=value.dtype)
                        for yy in (y0, y0 + 1):
                            for xx in (x0, x0 + 1):
                                if 0 <= xx < w and 0 <= yy < h:
                                    wgt = (1 - abs(x - xx)) * (1 - abs(y - yy))
                                    sample += wgt * fmap[yy, xx]
                        acc += aw[b, q, hd, lv, pt] * sample
                out[b, q, hd] = acc
    return out.view(n, lq, m * d)


def _inputs(n=2, lq=6, m=2, d=3, p=3, dtype=torch.float64, seed=0, spread=(-0.3, 1.3)):
    g = torch.Generator().manual_seed(seed)
    s = sum(h * w for h, w in SHAPES)
    value = torch.randn(n, s, m, d, generator=g, dtype=dtype)
    lo, hi = spread
    loc = torch.rand(n, lq, m, len(SHAPES), p, 2, generator=g, dtype=dtype) * (hi - lo) + lo
    aw = torch.rand(n, lq, m, len(SHAPES), p, generator=g, dtype=dtype)
    return value, loc, aw


@pytest.mark.parametrize("core", [ms_deform_attn_core_gather, ms_deform_attn_core_grid_sample])
def test_cores_match_naive_loop_including_points_outside(core):
    value, loc, aw = _inputs()
    # force some points far outside, on the border and exactly on pixel centres
    loc[0, 0, 0, 0, 0] = torch.tensor([-5.0, 0.5])
    loc[0, 1, 1, 1, 2] = torch.tensor([1.0, 1.0])
    loc[1, 2, 0, 2, 1] = torch.tensor([0.25, 0.75])  # pixel centre of a 2x2 map
    loc[1, 3, 1, 0, 0] = torch.tensor([1e6, -1e6])
    outside = ((loc < 0) | (loc > 1)).any(-1)
    assert outside.any() and (~outside).any()
    ref = naive_core(value, SHAPES, loc, aw)
    got = core(value, SHAPES, loc, aw)
    torch.testing.assert_close(got, ref, rtol=0, atol=1e-12)


def test_all_points_outside_give_zero():
    value, loc, aw = _inputs()
    loc = loc.clone()
    loc[..., 0] = -0.3  # pixel x < -1 on every level (W >= 2): all corners outside
    for core in (ms_deform_attn_core_gather, ms_deform_attn_core_grid_sample):
        assert core(value, SHAPES, loc, aw).abs().max().item() == 0.0


def test_padded_batch_module_matches_naive_with_zeroed_padding():
    torch.manual_seed(0)
    mod = MSDeformAttn(d_model=8, n_levels=len(SHAPES), n_heads=2, n_points=2).double()
    for p_ in mod.parameters():  # non-trivial weights (the init has zero offsets)
        torch.nn.init.normal_(p_, std=0.3)
    s = sum(h * w for h, w in SHAPES)
    x = torch.randn(2, s, 8, dtype=torch.float64)
    query = torch.randn(2, 5, 8, dtype=torch.float64)
    mask = torch.zeros(2, s, dtype=torch.bool)
    mask[1, ::3] = True  # padded tokens of the second image
    for ref_dim in (2, 4):
        ref = torch.rand(2, 5, len(SHAPES), ref_dim, dtype=torch.float64)
        out = mod(query, ref, x, SHAPES, None, mask)
        # naive: project, zero the padding, sample literally
        value = mod.value_proj(x).masked_fill(mask[..., None], 0.0).view(2, s, 2, 4)
        off = mod.sampling_offsets(query).view(2, 5, 2, len(SHAPES), 2, 2)
        aw = mod.attention_weights(query).view(2, 5, 2, -1).softmax(-1).view(2, 5, 2, len(SHAPES), 2)
        if ref_dim == 2:
            norm = torch.tensor([[w, h] for h, w in SHAPES], dtype=torch.float64)
            loc = ref[:, :, None, :, None, :] + off / norm[None, None, None, :, None, :]
        else:
            loc = ref[:, :, None, :, None, :2] + off / 2 * ref[:, :, None, :, None, 2:] * 0.5
        expected = mod.output_proj(naive_core(value, SHAPES, loc, aw))
        torch.testing.assert_close(out, expected, rtol=0, atol=1e-12)
        # padding really matters: changing padded inputs changes nothing
        x2 = x.clone()
        x2[mask] = 1e3
        torch.testing.assert_close(mod(query, ref, x2, SHAPES, None, mask), out, rtol=0, atol=1e-12)


def test_gradients_match_between_cores():
    value, loc, aw = _inputs(spread=(0.05, 0.95), seed=3)
    grads = []
    for core in (ms_deform_attn_core_gather, ms_deform_attn_core_grid_sample):
        v, l_, a = (t.clone().requires_grad_(True) for t in (value, loc, aw))
        (core(v, SHAPES, l_, a) ** 2).sum().backward()
        grads.append((v.grad, l_.grad, a.grad))
    for g1, g2 in zip(*grads):
        torch.testing.assert_close(g1, g2, rtol=1e-9, atol=1e-10)


def test_gather_core_gradcheck():
    value, loc, aw = _inputs(n=1, lq=2, m=1, d=2, p=2, spread=(0.1, 0.9), seed=5)
    f = lambda v, l_, a: ms_deform_attn_core_gather(v, SHAPES, l_, a)  # noqa: E731
    assert torch.autograd.gradcheck(f, (value.requires_grad_(), loc.requires_grad_(), aw.requires_grad_()))


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_low_precision_close_to_float64(dtype):
    value, loc, aw = _inputs(n=2, lq=20, m=4, d=8, p=4, seed=7)
    ref = ms_deform_attn_core(value, SHAPES, loc, aw)
    for impl in ("gather", "grid_sample"):
        got = ms_deform_attn_core(value.to(dtype), SHAPES, loc.to(dtype), aw.to(dtype), impl=impl)
        assert got.dtype == dtype
        tol = 1e-5 if dtype == torch.float32 else 0.1
        # bf16 error comes from rounding the inputs (computed in fp32 internally)
        torch.testing.assert_close(got.double(), ref, rtol=0, atol=tol * ref.abs().max().item())


def test_bad_arguments_are_named():
    value, loc, aw = _inputs()
    with pytest.raises(ValueError, match="impl"):
        ms_deform_attn_core(value, SHAPES, loc, aw, impl="cuda")
    with pytest.raises(ValueError, match="tokens"):
        ms_deform_attn_core(value, [(5, 7)], loc, aw)
