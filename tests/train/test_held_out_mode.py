"""The held-out evaluator runs the model in eval mode without gradients itself and gives it back in
the mode it had."""

from __future__ import annotations

import torch

from yopo.train.held_out import HeldOutEvaluator


class Recorder(torch.nn.Module):
    """One box per image; records the mode and gradient switch each forward pass saw."""

    def __init__(self) -> None:
        super().__init__()
        self.w = torch.nn.Parameter(torch.ones(()))
        self.seen: list[tuple[bool, bool]] = []

    def forward(self, images, masks, intrinsics, sizes):
        self.seen.append((self.training, torch.is_grad_enabled()))
        b = images.shape[0]
        logits = (self.w * torch.linspace(-2.0, 2.0, 3)).view(1, 1, 3).repeat(b, 1, 1)
        return {"pred_logits": logits, "pred_boxes": torch.tensor([0.5, 0.5, 0.2, 0.4]).repeat(b, 1, 1),
                "pred_rot": torch.eye(3).repeat(b, 1, 3, 1, 1), "pred_size": torch.full((b, 1, 3, 3), 0.1),
                "pred_trans": torch.tensor([0.0, 0.0, 1.0]).repeat(b, 1, 1)}


def _evaluator() -> HeldOutEvaluator:
    target = {"image_id": "img0", "labels": torch.tensor([2]), "R": torch.eye(3)[None],
              "t": torch.tensor([[0.0, 0.0, 1.0]]), "size": torch.full((1, 3), 0.1), "K": torch.eye(3),
              "size_hw": torch.tensor([48, 64])}

    def collate(items):
        return torch.zeros(len(items), 3, 48, 64), torch.zeros(len(items), 48, 64, dtype=torch.bool), list(items)

    return HeldOutEvaluator([target], collate, "cpu")


def test_evaluation_is_in_eval_mode_without_gradients_and_restores_the_mode():
    model = Recorder().train()
    metrics = _evaluator()(model, step=3, epoch=0)
    assert metrics["eval_images"] == 1
    assert model.seen == [(False, False)] and model.training and torch.is_grad_enabled()
    records = _evaluator().predict_records(model)
    assert len(records) == 1 and model.seen[-1] == (False, False) and model.training
    model.eval()
    _evaluator()(model, step=3, epoch=0)
    assert not model.training  # a model handed over in eval mode stays so
