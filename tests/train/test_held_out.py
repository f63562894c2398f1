"""The held-out evaluation run during training applies the evaluation's post-processing options."""

from __future__ import annotations

import torch

from yopo.postprocess import PostprocessOptions
from yopo.train.held_out import HeldOutEvaluator


def test_held_out_evaluator_post_processes_with_the_evaluation_options():

    class SameBox(torch.nn.Module):  # 4 queries x 3 classes, all on one box: 12 pairs, 1 object
        def forward(self, images, masks, intrinsics, sizes):
            b = images.shape[0]
            logits = torch.linspace(-2.0, 2.0, 12).view(1, 4, 3).repeat(b, 1, 1)
            return {"pred_logits": logits, "pred_boxes": torch.tensor([0.5, 0.5, 0.2, 0.4]).repeat(b, 4, 1),
                    "pred_rot": torch.eye(3).repeat(b, 4, 3, 1, 1), "pred_size": torch.full((b, 4, 3, 3), 0.1),
                    "pred_trans": torch.tensor([0.0, 0.0, 1.0]).repeat(b, 4, 1)}

    target = {"image_id": "img0", "labels": torch.tensor([2]), "R": torch.eye(3)[None], "t": torch.tensor([[0.0, 0.0, 1.0]]),
              "size": torch.full((1, 3), 0.1), "K": torch.eye(3), "size_hw": torch.tensor([48, 64])}

    def collate(items):
        return torch.zeros(len(items), 3, 48, 64), torch.zeros(len(items), 48, 64, dtype=torch.bool), list(items)

    default = HeldOutEvaluator([target], collate, "cpu").predict_records(SameBox())
    assert len(default[0]["pred_scores"]) == 12  # top_n 100 capped at the 12 pairs, no NMS
    opts = PostprocessOptions.from_params({"top_n": 100, "nms_iou": 0.5})
    kept = HeldOutEvaluator([target], collate, "cpu", options=opts).predict_records(SameBox())
    assert len(kept[0]["pred_scores"]) == 1 and kept[0]["pred_class_ids"].tolist() == [3]  # the best pair
    per_class = HeldOutEvaluator([target], collate, "cpu", options=PostprocessOptions(nms_iou=0.5, nms_class_wise=True))
    assert sorted(per_class.predict_records(SameBox())[0]["pred_class_ids"].tolist()) == [1, 2, 3]
