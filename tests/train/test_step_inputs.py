"""YopoStep hands the model each image's own K and size."""

from __future__ import annotations

import torch

from yopo.train.step import YopoStep


def test_each_image_of_the_batch_reaches_the_model_with_its_own_K_and_size():
    class Criterion(torch.nn.Module):
        weight_dict = {"loss_ce": 1.0}

        def forward(self, outputs, targets):
            return {"loss_ce": outputs["x"]}

    seen = {}

    def model(images, masks, intrinsics, image_sizes, targets):
        seen.update(K=intrinsics, sizes=image_sizes)
        return {"x": torch.tensor(2.0)}

    Ks = [torch.tensor([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]),
          torch.tensor([[300.0, 0, 100], [0, 310, 90], [0, 0, 1]])]
    targets = [{"K": Ks[0], "size_hw": torch.tensor([480, 640])}, {"K": Ks[1], "size_hw": torch.tensor([200, 240])}]
    batch = (torch.zeros(2, 3, 480, 640), torch.zeros(2, 480, 640, dtype=torch.bool), targets)
    total, _ = YopoStep(Criterion(), "cpu")(model, batch)
    assert float(total) == 2.0
    assert torch.equal(seen["K"], torch.stack(Ks)) and seen["K"].dtype == torch.float32
    assert seen["sizes"].tolist() == [[480, 640], [200, 240]]
