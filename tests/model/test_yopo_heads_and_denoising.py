"""YOPO assembly, pose head and CDN details against closed forms and per-image re-computations
(mutation-testing round 4: yopo.py, pose_head.py, denoising.py)."""

from __future__ import annotations

import pytest
import torch

from yopo.model.denoising import num_dn_groups, prepare_cdn
from yopo.model.pose_head import PoseHead, select_class_slice
from yopo.model.yopo import build_model, image_sizes_from_masks

from model_builders import tiny_yopo_params

K0 = torch.tensor([[591.0, 0.0, 322.5], [0.0, 590.0, 244.0], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def tiny_yopo():
    torch.manual_seed(0)
    model = build_model(tiny_yopo_params(), num_classes=6).eval()
    # random last layers (not the zero init) so that every input reaches the outputs
    for head in (model.pose_head, model.interm_pose_head):
        for mlp in (head.center, head.depth, head.rot, head.size):
            torch.nn.init.normal_(mlp.layers[-1].weight, std=0.1)
    return model


def _two_images():
    torch.manual_seed(1)
    images = torch.randn(2, 3, 64, 96)
    masks = torch.zeros(2, 64, 96, dtype=torch.bool)
    masks[1, :, 80:] = True
    masks[1, 48:, :] = True  # second image is 48 x 80
    # each image its own camera
    K = torch.stack([K0 / torch.tensor([[8.0], [8.0], [1.0]]), K0 / torch.tensor([[5.0], [6.0], [1.0]])])
    return images, masks, K


def _per_layer_pose(model, out, K, sizes):
    """The pose of each decoder layer and of the proposals, one head call per stage."""
    layers = [model.pose_head(h, b, K, sizes) for h, b in zip(out["hs"], out["layer_boxes"])]
    return layers, model.interm_pose_head(out["hs_enc"], out["ref_enc"], K, sizes)


def _assert_pose(stage, expect):
    for k, v in expect.items():
        torch.testing.assert_close(stage[k], v, rtol=1e-5, atol=1e-5, msg=k)


# ------------------------------------------------------------------ YOPO.forward


def test_each_image_keeps_its_own_camera_at_every_layer_and_for_the_proposals(tiny_yopo):
    images, masks, K = _two_images()
    sizes = image_sizes_from_masks(masks)
    assert sizes.tolist() == [[64, 96], [48, 80]]
    with torch.no_grad():
        out = tiny_yopo(images, masks, K, sizes)
        layers, interm = _per_layer_pose(tiny_yopo, out, K, sizes)
    _assert_pose(out, layers[-1])
    _assert_pose(out["aux_outputs"][0], layers[0])
    _assert_pose(out["interm_outputs"], interm)


def test_default_image_sizes_come_from_the_masks_or_the_tensor(tiny_yopo):
    """image_sizes default: the unpadded extent of ~masks, else the full (H, W) of the batch."""
    images, masks, K = _two_images()
    with torch.no_grad():
        out = tiny_yopo(images, masks, K)
        layers, _ = _per_layer_pose(tiny_yopo, out, K, torch.tensor([[64, 96], [48, 80]]))
        _assert_pose(out, layers[-1])
        full = tiny_yopo(images, None, K)
        layers, _ = _per_layer_pose(tiny_yopo, full, K, torch.tensor([[64, 96], [64, 96]]))
    _assert_pose(full, layers[-1])
    assert float(full["pred_uv"][..., 0].max()) <= 96 and float(full["pred_uv"][..., 1].max()) <= 64


def test_bad_intrinsics_and_image_sizes_shapes_are_named(tiny_yopo):
    images, masks, K = _two_images()
    with torch.no_grad():
        with pytest.raises(ValueError, match=r"intrinsics must be \(B, 3, 3\)"):
            tiny_yopo(images, masks, K[:1])
        with pytest.raises(ValueError, match=r"intrinsics must be \(B, 3, 3\)"):
            tiny_yopo(images, masks, K[0])
        with pytest.raises(ValueError, match=r"image_sizes must be \(B, 2\)"):
            tiny_yopo(images, masks, K, torch.tensor([64, 96]))
        with pytest.raises(ValueError, match=r"image_sizes must be \(B, 2\)"):
            tiny_yopo(images, masks, K, torch.tensor([[64, 96, 3], [48, 80, 3]]))


def test_build_model_dataset_class_count_wins_and_the_head_is_on_by_default():
    p = tiny_yopo_params()
    p["model"]["num_classes"] = 91
    del p["model"]["pose_head"]["enabled"]
    model = build_model(p, num_classes=6)
    assert model.num_classes == 6 and model.class_embed[0].out_features == 6
    assert model.pose_enabled and model.pose_head.num_slices == 6
    assert build_model(p).num_classes == 91  # without a dataset count the params' value
    p["model"]["dn"] = {"enabled": False}
    assert build_model(p, num_classes=6).dn_number == 0


# ------------------------------------------------------------------ pose head


def test_rotation_prior_is_the_identity_6d_vector_per_class():
    """Module docstring: the rot branch's last layer starts as zero weights and bias (1,0,0, 0,1,0)
    for every class slice."""
    head = PoseHead(8, 3)
    assert head.rot.layers[-1].bias.tolist() == [1.0, 0.0, 0.0, 0.0, 1.0, 0.0] * 3
    assert float(head.rot.layers[-1].weight.detach().abs().sum()) == 0.0


def test_head_input_checks_name_the_problem():
    with pytest.raises(ValueError, match="size_prior"):
        PoseHead(8, 2, size_prior=[0.1, 0.2])
    head = PoseHead(8, 2, box_conditioning=[])
    with pytest.raises(ValueError, match="boxes"):
        head(torch.randn(1, 3, 8), torch.rand(1, 3, 2), torch.eye(3)[None], torch.tensor([[48, 64]]))
    with pytest.raises(ValueError, match="boxes"):
        head(torch.randn(1, 3, 8), torch.rand(1, 2, 4), torch.eye(3)[None], torch.tensor([[48, 64]]))
    with pytest.raises(ValueError, match="leading shape"):
        select_class_slice(torch.randn(2, 3, 4, 3), torch.zeros(3, 2, dtype=torch.long))


# ------------------------------------------------------------------ CDN


def test_group_count_rule_at_its_boundaries():
    """n = 2 * dn_number; n >= 100 -> n // (2G), else n; at least 1."""
    assert num_dn_groups(50, 3) == 100 // 6
    assert num_dn_groups(49, 3) == 98
    assert num_dn_groups(100, 150) == 1  # 200 // 300 = 0 groups would drop DN altogether
    assert num_dn_groups(100, 0) == 1


def _cdn_boxes(targets, box_noise_scale, seed=0, dn_number=200):
    gen = torch.Generator().manual_seed(seed)
    label_enc = torch.nn.Embedding(5, 4)
    _, qbox, _, meta = prepare_cdn(targets, dn_number, 0.0, box_noise_scale, num_queries=5, num_classes=4,
                                   label_enc=label_enc, generator=gen)
    b = qbox[0].view(2 * meta["num_dn_group"], meta["single_pad"], 4).sigmoid().double()
    return torch.cat([b[..., :2] - b[..., 2:] / 2, b[..., :2] + b[..., 2:] / 2], -1), meta


def test_box_noise_per_corner_sign_and_magnitude():
    """A central box (no clamping, no corner crossing at scale 0.4): each xyxy corner moves by
    sign * u * (w/2, h/2, w/2, h/2) * 0.4 with u in [0, 1) for positives, [1, 2) for negatives,
    both signs equally likely."""
    gt = torch.tensor([[0.5, 0.5, 0.1, 0.3]])
    xyxy, _ = _cdn_boxes([{"labels": torch.tensor([1]), "boxes": gt}], 0.4)
    gt_xyxy = torch.tensor([0.45, 0.35, 0.55, 0.65], dtype=torch.float64)
    half = torch.tensor([0.05, 0.15, 0.05, 0.15], dtype=torch.float64) * 0.4
    u = (xyxy[:, 0] - gt_xyxy) / half  # (2 * groups, 4), signed
    pos, neg = u[0::2].abs(), u[1::2].abs()
    tol = 1e-3
    assert (pos < 1 + tol).all() and (neg > 1 - tol).all() and (neg < 2 + tol).all()
    assert 0.35 < float(pos.mean()) < 0.65 and 1.35 < float(neg.mean()) < 1.65
    frac_up = float((u > 0).double().mean())
    assert 0.35 < frac_up < 0.65


def test_noised_corners_are_clamped_into_the_image():
    gt = torch.tensor([[0.9, 0.1, 0.2, 0.2]])  # touches the right and the top border
    xyxy, _ = _cdn_boxes([{"labels": torch.tensor([1]), "boxes": gt}], 1.0)
    assert float(xyxy[..., 2].max()) <= 1.0 + 2e-3 and float(xyxy[..., 1].min()) >= -2e-3


def test_label_noise_draws_every_class_including_zero():
    gen = torch.Generator().manual_seed(0)
    label_enc = torch.nn.Embedding(5, 8)
    targets = [{"labels": torch.tensor([3, 3]), "boxes": torch.tensor([[0.5, 0.5, 0.2, 0.2], [0.3, 0.3, 0.1, 0.1]])}]
    qlab, _, _, _ = prepare_cdn(targets, 200, 1.0, 0.0, num_queries=5, num_classes=4, label_enc=label_enc, generator=gen)
    # which embedding row each DN query holds
    ids = (qlab[0][:, None, :] - label_enc.weight[None]).abs().sum(-1).argmin(-1)
    counts = torch.bincount(ids, minlength=5)
    assert counts[4] == 0  # never beyond num_classes
    assert (counts[:3] > 0).all()  # flipped labels are uniform over [0, num_classes): 0, 1, 2 appear
    assert 0.3 < float((ids != 3).double().mean()) < 0.45  # r / 2 = 50 % flipped, 3/4 of them to another class
