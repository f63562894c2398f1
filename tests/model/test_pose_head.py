"""Pose head (issue 6 item 1/6): rotations, geodesic, back-projection, BC, CW, gradients."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from yopo.geometry.camera import backproject, project
from yopo.geometry.rotations import (
    geodesic_angle,
    matrix_to_rot6d,
    random_rotation,
    rot6d_to_matrix,
    rot_y,
    symmetric_geodesic_angle,
)
from yopo.model.pose_head import PoseHead, centre_from_offset, centre_to_pixels, select_class_slice
from yopo.model.yopo import build_model, image_sizes_from_masks

from model_builders import tiny_yopo_params

torch.manual_seed(0)


def _K(b: int = 1) -> torch.Tensor:
    K = torch.tensor([[591.0125, 0.0, 322.525], [0.0, 590.16775, 244.11084], [0.0, 0.0, 1.0]])
    return K.repeat(b, 1, 1)


# ------------------------------------------------------------------ rotations


def test_rot6d_orthonormal_det_one_and_differentiable():
    d6 = torch.randn(256, 6, dtype=torch.float64)
    R = rot6d_to_matrix(d6)
    eye = torch.eye(3, dtype=torch.float64).expand(256, 3, 3)
    assert torch.allclose(R.transpose(-1, -2) @ R, eye, atol=1e-12)
    assert torch.allclose(torch.linalg.det(R), torch.ones(256, dtype=torch.float64), atol=1e-12)
    # round trip on proper rotations
    R0 = torch.as_tensor(random_rotation(np.random.default_rng(1), 16))
    assert torch.allclose(rot6d_to_matrix(matrix_to_rot6d(R0)), R0, atol=1e-12)
    # differentiable: analytic gradient equals finite differences
    x = torch.randn(4, 6, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda v: rot6d_to_matrix(v), (x,))


def test_geodesic_symmetric_zero_and_y_invariance():
    rng = np.random.default_rng(2)
    R1 = torch.as_tensor(random_rotation(rng, 64))
    R2 = torch.as_tensor(random_rotation(rng, 64))
    d12, d21 = geodesic_angle(R1, R2), geodesic_angle(R2, R1)
    assert torch.allclose(d12, d21, atol=1e-9)
    assert float(geodesic_angle(R1, R1).max()) < 1e-3  # clamp eps keeps acos(1 - 1e-7) ~ 4.5e-4
    # a known angle
    Ry = torch.as_tensor(rot_y(np.full(64, 0.7)))
    assert torch.allclose(geodesic_angle(R1, R1 @ Ry), torch.full((64,), 0.7, dtype=torch.float64), atol=1e-6)
    sym = torch.ones(64, dtype=torch.bool)
    asym = torch.zeros(64, dtype=torch.bool)
    spin = torch.as_tensor(rot_y(rng.uniform(-np.pi, np.pi, 64)))
    base = symmetric_geodesic_angle(R1, R2, sym)
    assert torch.allclose(symmetric_geodesic_angle(R1, R2 @ spin, sym), base, atol=1e-6)
    assert torch.allclose(symmetric_geodesic_angle(R1 @ spin, R2, sym), base, atol=1e-6)
    assert torch.allclose(symmetric_geodesic_angle(R2, R1, sym), base, atol=1e-9)
    assert float(symmetric_geodesic_angle(R1, R1 @ spin, sym).max()) < 1e-3
    # not invariant for asymmetric classes
    assert float((symmetric_geodesic_angle(R1, R1 @ spin, asym)).max()) > 0.5


def test_backprojection_inverts_projection_exactly():
    rng = np.random.default_rng(3)
    pts = np.stack([rng.uniform(-0.4, 0.4, 100), rng.uniform(-0.3, 0.3, 100), rng.uniform(0.3, 2.0, 100)], -1)
    K = _K()[0].double().numpy()
    uv = project(pts, K)
    assert np.allclose(backproject(uv, pts[:, 2], K), pts, atol=1e-12)
    t = backproject(torch.as_tensor(uv), torch.as_tensor(pts[:, 2]), torch.as_tensor(K))
    assert torch.allclose(t, torch.as_tensor(pts), atol=1e-12)


# ------------------------------------------------------------------ the head's equations


def test_head_centre_depth_translation_equations():
    head = PoseHead(32, 6, box_conditioning=["center", "z"])
    for mlp in (head.center, head.depth):  # random last layers so the test sees real outputs
        torch.nn.init.normal_(mlp.layers[-1].weight, std=0.3)
    hs = torch.randn(2, 5, 32)
    boxes = torch.rand(2, 5, 4) * 0.5 + 0.25
    sizes = torch.tensor([[480, 640], [240, 320]])
    K = torch.stack([_K()[0], _K()[0] / torch.tensor([[2.0], [2.0], [1.0]])])
    out = head(hs, boxes, K, sizes)
    c_raw = head.center(torch.cat([hs, boxes], -1))
    assert torch.allclose(out["pred_center"], torch.sigmoid(c_raw) + boxes[..., :2] - 0.5, atol=1e-6)  # Eq. c_norm
    wh = torch.tensor([[640.0, 480.0], [320.0, 240.0]])[:, None]
    uv = torch.minimum((out["pred_center"] * wh).clamp(min=0), wh)  # Eq. uv
    assert torch.allclose(out["pred_uv"], uv)
    z = head.depth(torch.cat([hs, boxes], -1)).squeeze(-1)
    assert torch.allclose(out["pred_depth"], z)
    Kinv = torch.linalg.inv(K)[:, None]
    t = z[..., None] * (Kinv @ torch.cat([uv, torch.ones_like(uv[..., :1])], -1)[..., None]).squeeze(-1)
    assert torch.allclose(out["pred_trans"], t, atol=1e-5)  # Eq. back-projection
    # clamp at the image border
    assert torch.equal(centre_to_pixels(torch.tensor([[[-0.2, 1.3]]]), torch.tensor([[100, 200]])), torch.tensor([[[0.0, 100.0]]]))
    assert torch.allclose(centre_from_offset(torch.zeros(1, 2), torch.tensor([[0.3, 0.6, 0.1, 0.1]])), torch.tensor([[0.3, 0.6]]))


def test_initial_outputs_are_the_priors():
    head = PoseHead(16, 3, depth_prior=0.8, size_prior=[0.1, 0.2, 0.3])
    boxes = torch.rand(1, 4, 4)
    out = head(torch.randn(1, 4, 16), boxes, _K(), torch.tensor([[480, 640]]))
    assert torch.allclose(out["pred_center"], boxes[..., :2])  # sigmoid(0) - 0.5 = 0 offset
    assert torch.allclose(out["pred_depth"], torch.full((1, 4), 0.8))
    assert torch.allclose(out["pred_rot"], torch.eye(3).expand(1, 4, 3, 3, 3))
    assert torch.allclose(out["pred_size"], torch.tensor([0.1, 0.2, 0.3]).expand(1, 4, 3, 3))


@pytest.mark.parametrize("bc", [[], ["center"], ["center", "rot"], ["center", "size"], ["center", "z"],
                                ["center", "rot", "z"], ["center", "size", "z"], ["center", "rot", "size", "z"]])
def test_box_conditioning_per_branch(bc):
    d = 16
    head = PoseHead(d, 4, box_conditioning=bc)
    for name, mlp in (("center", head.center), ("z", head.depth), ("rot", head.rot), ("size", head.size)):
        assert mlp.layers[0].in_features == d + (4 if name in bc else 0)
        torch.nn.init.normal_(mlp.layers[-1].weight, std=0.5)
    hs = torch.randn(1, 3, d)
    b1 = torch.rand(1, 3, 4) * 0.5 + 0.2
    b2 = b1.clone()
    b2[..., 2:] += 0.1  # change only the box size: c_norm moves only through MLP_c when center is in BC
    o1 = head(hs, b1, _K(), torch.tensor([[480, 640]]))
    o2 = head(hs, b2, _K(), torch.tensor([[480, 640]]))
    changed = {
        "center": not torch.allclose(o1["pred_center"], o2["pred_center"]),
        "z": not torch.allclose(o1["pred_depth"], o2["pred_depth"]),
        "rot": not torch.allclose(o1["pred_rot"], o2["pred_rot"]),
        "size": not torch.allclose(o1["pred_size"], o2["pred_size"]),
    }
    assert changed == {k: k in bc for k in changed}


def test_unknown_branch_rejected():
    with pytest.raises(ValueError, match="depth"):
        PoseHead(8, 2, box_conditioning=["center", "depth"])


# ------------------------------------------------------------------ class-wise selection


def test_class_wise_slice_selection():
    x = torch.arange(2 * 3 * 4 * 3, dtype=torch.float32).view(2, 3, 4, 3)  # (B, N, S, 3)
    cls = torch.tensor([[0, 3, 2], [1, 1, 0]])
    got = select_class_slice(x, cls)
    for b in range(2):
        for n in range(3):
            assert torch.equal(got[b, n], x[b, n, cls[b, n]])
    R = torch.randn(5, 6, 3, 3)
    c = torch.tensor([5, 0, 2, 2, 1])
    assert torch.equal(select_class_slice(R, c), R[torch.arange(5), c])
    # class-agnostic outputs have one slice whatever the class
    one = torch.randn(5, 1, 3)
    assert torch.equal(select_class_slice(one, c), one[:, 0])
    head_cw = PoseHead(8, 6, class_wise=True)
    head_ca = PoseHead(8, 6, class_wise=False)
    o_cw = head_cw(torch.randn(1, 2, 8), torch.rand(1, 2, 4), _K(), torch.tensor([[480, 640]]))
    o_ca = head_ca(torch.randn(1, 2, 8), torch.rand(1, 2, 4), _K(), torch.tensor([[480, 640]]))
    assert o_cw["pred_rot"].shape == (1, 2, 6, 3, 3) and o_cw["pred_size"].shape == (1, 2, 6, 3)
    assert o_ca["pred_rot"].shape == (1, 2, 1, 3, 3) and o_ca["pred_size"].shape == (1, 2, 1, 3)


# ------------------------------------------------------------------ assembled model


def _batch(b=2, h=64, w=96):
    images = torch.randn(b, 3, h, w)
    masks = torch.zeros(b, h, w, dtype=torch.bool)
    masks[1, :, 80:] = True  # second image is 64 x 80
    K = _K(b) / torch.tensor([[8.0], [8.0], [1.0]])
    rng = np.random.default_rng(0)
    targets = []
    for i, n in enumerate([2, 3][:b]):
        targets.append({
            "labels": torch.tensor([0, 3, 5][:n]),
            "boxes": torch.rand(n, 4) * 0.3 + 0.3,
            "R": torch.as_tensor(random_rotation(rng, n), dtype=torch.float32),
            "t": torch.rand(n, 3) * 0.2 + torch.tensor([0.0, 0.0, 0.8]),
            "size": torch.rand(n, 3) * 0.2 + 0.05,
            "center2d": torch.rand(n, 2) * 0.4 + 0.3,
            "depth": torch.rand(n) + 0.5,
            "symmetric": torch.tensor([True, False, True][:n]),
        })
    return images, masks, K, targets


def test_model_outputs_pose_at_every_stage_and_grads_reach_every_branch():
    from yopo.train.losses import build_criterion, total_loss

    p = tiny_yopo_params()
    model = build_model(p, num_classes=6)
    model.train()
    # break the zero init of the last layers so gradients reach every layer in one step
    for head in (model.pose_head, model.interm_pose_head):
        for mlp in (head.center, head.depth, head.rot, head.size):
            torch.nn.init.normal_(mlp.layers[-1].weight, std=0.05)
    images, masks, K, targets = _batch()
    sizes = image_sizes_from_masks(masks)
    assert sizes.tolist() == [[64, 96], [64, 80]]
    out = model(images, masks, K, sizes, targets)
    stages = [out, out["interm_outputs"], *out["aux_outputs"], out["dn_meta"]["output_known_lbs_bboxes"],
              *out["dn_meta"]["output_known_lbs_bboxes"]["aux_outputs"]]
    assert len(stages) == 1 + 1 + 1 + 1 + 1
    for s in stages:
        for k in ("pred_center", "pred_depth", "pred_trans", "pred_rot", "pred_size"):
            assert k in s and s[k].shape[:2] == s["pred_logits"].shape[:2]
    crit = build_criterion(p, 6)
    loss = total_loss(crit(out, targets), crit.weight_dict)
    loss.backward()
    for name, prm in list(model.pose_head.named_parameters()) + list(model.interm_pose_head.named_parameters()):
        assert prm.grad is not None and float(prm.grad.abs().sum()) > 0, name


@pytest.mark.parametrize("share_heads", [True, False])
def test_each_layer_gets_its_own_heads_outputs(share_heads):
    """The heads run once on all decoder layers stacked: every layer's outputs must be those of
    the heads applied to that layer alone (and each image's own K and size must be used)."""
    from yopo.model.denoising import split_dn

    p = tiny_yopo_params()
    p["model"]["share_heads"] = share_heads
    model = build_model(p, num_classes=6).train()
    for mlp in (model.pose_head.center, model.pose_head.depth, model.pose_head.rot, model.pose_head.size):
        torch.nn.init.normal_(mlp.layers[-1].weight, std=0.05)
    images, masks, K, targets = _batch()
    sizes = image_sizes_from_masks(masks)
    out = model(images, masks, K, sizes, targets)
    dn_meta = out["dn_meta"]
    n_layers = len(out["hs"])
    for l, h in enumerate(out["hs"]):
        last = l == n_layers - 1
        stage = out if last else out["aux_outputs"][l]
        dn_stage = dn_meta["output_known_lbs_bboxes"] if last else dn_meta["output_known_lbs_bboxes"]["aux_outputs"][l]
        logits = model.class_embed[l](h)
        assert torch.allclose(split_dn(logits, dn_meta)[1], stage["pred_logits"], atol=1e-6)
        assert torch.allclose(split_dn(logits, dn_meta)[0], dn_stage["pred_logits"], atol=1e-6)
        alone = model.pose_head(h, out["layer_boxes"][l], K, sizes)
        for k, v in alone.items():
            dn_part, match_part = split_dn(v, dn_meta)
            assert torch.allclose(match_part, stage[k], atol=1e-6), (l, k)
            assert torch.allclose(dn_part, dn_stage[k], atol=1e-6), (l, k)


def test_pose_head_disabled_is_plain_dino():
    p = tiny_yopo_params(enabled=False)
    model = build_model(p, num_classes=91).eval()
    assert not hasattr(model, "pose_head")
    images, masks, _, _ = _batch()
    out = model(images, masks)
    assert out["pred_logits"].shape == (2, 10, 91) and "pred_rot" not in out
    assert not any(k.startswith("pose_head") or k.startswith("interm_pose_head") for k in model.state_dict())


def test_build_model_needs_num_classes():
    from yopo.io import ConfigError

    with pytest.raises(ConfigError, match="num_classes"):
        build_model(tiny_yopo_params())


def test_forward_requires_intrinsics():
    model = build_model(tiny_yopo_params(), num_classes=6).eval()
    images, masks, _, _ = _batch()
    with pytest.raises(ValueError, match="intrinsics"):
        model(images, masks)


def test_geometry_is_float32_under_bf16_autocast():
    head = PoseHead(32, 6)
    for mlp in (head.rot, head.depth):
        torch.nn.init.normal_(mlp.layers[-1].weight, std=0.5)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = head(torch.randn(2, 7, 32), torch.rand(2, 7, 4), _K(2), torch.tensor([[480, 640]] * 2))
    R = out["pred_rot"].detach()
    assert R.dtype == torch.float32 and out["pred_trans"].dtype == torch.float32
    assert float((R.transpose(-1, -2) @ R - torch.eye(3)).abs().max()) < 1e-5  # evaluation io accepts 1e-3
