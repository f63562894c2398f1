"""The denoising assignment of an image with several GTs, and ``detach_box``: the pose losses reach
the boxes only when it is off."""

from __future__ import annotations

import torch

from yopo.model.denoising import dn_positive_indices, prepare_cdn
from yopo.model.pose_head import PoseHead


def test_dn_assignment_of_several_gts_points_at_their_own_noised_boxes():
    g = torch.Generator().manual_seed(0)
    targets = [{"labels": torch.tensor([0, 3, 5]), "boxes": torch.tensor([[0.2, 0.2, 0.1, 0.1], [0.5, 0.5, 0.2, 0.2],
                                                                          [0.8, 0.7, 0.1, 0.3]])},
               {"labels": torch.tensor([1]), "boxes": torch.tensor([[0.4, 0.6, 0.2, 0.2]])}]
    _, qbox, _, meta = prepare_cdn(targets, 6, 0.0, 1.0, num_queries=5, num_classes=6,
                                   label_enc=torch.nn.Embedding(7, 8), generator=g)
    groups, G = meta["num_dn_group"], meta["single_pad"]
    q, j = dn_positive_indices([3, 1], meta)[0]
    assert q.tolist() == [k * 2 * G + i for k in range(groups) for i in range(3)]
    assert j.tolist() == [0, 1, 2] * groups
    # every positive query's box lies within half a side of its assigned GT
    b = qbox[0, q].sigmoid()
    gt = targets[0]["boxes"][j]
    assert ((b[:, :2] - gt[:, :2]).abs() <= gt[:, 2:] / 2 + 1e-3).all()


def test_pose_losses_do_not_reach_the_box_when_detached():
    head = PoseHead(16, 3, box_conditioning=["center", "z"])
    for mlp in (head.center, head.depth):
        torch.nn.init.normal_(mlp.layers[-1].weight, std=0.3)
    boxes = torch.rand(1, 4, 4, requires_grad=True)
    out = head(torch.randn(1, 4, 16), boxes, torch.eye(3)[None], torch.tensor([[48, 64]]))
    (out["pred_center"].sum() + out["pred_depth"].sum() + out["pred_trans"].sum()).backward()
    assert boxes.grad is None or float(boxes.grad.abs().sum()) == 0.0
    head2 = PoseHead(16, 3, box_conditioning=["center", "z"], detach_box=False)
    boxes2 = torch.rand(1, 4, 4, requires_grad=True)
    head2(torch.randn(1, 4, 16), boxes2, torch.eye(3)[None], torch.tensor([[48, 64]]))["pred_center"].sum().backward()
    assert float(boxes2.grad.abs().sum()) > 0
