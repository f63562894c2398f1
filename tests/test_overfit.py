"""A tiny YOPO overfits 4 synthetic images (issue 6 item 6).

End to end through the real pieces: the synthetic NOCS-format generator (rendered in memory),
``build_model`` (DINO + pose head), the 6D-aware matcher and the set criterion (all stages,
DN included), ``postprocess`` and the community ``nocs`` evaluator.  Success = total loss
down by more than 90 % and IoU25 mAP >= 90 on the training images.

About a minute of CPU; part of the default suite (the issue asks for it in CI).
"""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from yopo.categories import NOCS
from yopo.config import load_params


WIDTH, HEIGHT = 128, 96
SCENES = (0, 2, 3, 4)  # 15 NOCS instances of all six classes at 128 x 96
MIN_ITERATIONS = 150     # first evaluation (measured: IoU25 94 at 150, 100 at 200 iterations)
MAX_ITERATIONS = 400
CHECK_EVERY = 50
LR = 1e-3


def _target(frame, image_id: str) -> dict:
    """The dataset's target conventions (yopo.data.dataset) from a rendered frame."""
    boxes, R, t, size, labels, handle = [], [], [], [], [], []
    for inst in frame.nocs_instances():
        ys, xs = np.nonzero(frame.mask == inst.inst_id)
        x0, y0, x1, y1 = xs.min(), ys.min(), xs.max() + 1, ys.max() + 1
        boxes.append([(x0 + x1) / 2 / WIDTH, (y0 + y1) / 2 / HEIGHT, (x1 - x0) / WIDTH, (y1 - y0) / HEIGHT])
        R.append(inst.R)
        t.append(inst.t)
        size.append(inst.size)
        labels.append(inst.class_id - 1)
        handle.append(inst.handle_visible)
    t = np.asarray(t, dtype=np.float64)
    uvw = t @ frame.K.T
    uv = uvw[:, :2] / uvw[:, 2:]
    labels = np.asarray(labels, dtype=np.int64)
    handle = np.asarray(handle, dtype=bool)
    f32 = torch.float32
    return {
        "image_id": image_id,
        "labels": torch.as_tensor(labels),
        "boxes": torch.tensor(boxes, dtype=f32),
        "R": torch.tensor(np.asarray(R), dtype=f32),
        "t": torch.tensor(t, dtype=f32),
        "size": torch.tensor(np.asarray(size), dtype=f32),
        "center2d": torch.tensor(uv / [WIDTH, HEIGHT], dtype=f32),
        "depth": torch.tensor(t[:, 2], dtype=f32),
        "symmetric": torch.as_tensor(NOCS.symmetric_mask(labels + 1, handle)),
        "handle_visible": torch.as_tensor(handle),
        "K": torch.tensor(frame.K, dtype=f32),
        "size_hw": torch.tensor([HEIGHT, WIDTH]),
    }


def test_tiny_yopo_overfits_four_synthetic_images():
    synthetic = pytest.importorskip("yopo.data.synthetic")
    dataset = pytest.importorskip("yopo.data.dataset")
    metrics = pytest.importorskip("yopo.evaluation.nocs_metrics")
    from yopo.model.yopo import build_model
    from yopo.postprocess import postprocess, to_prediction_records
    from yopo.train.losses import build_criterion, total_loss

    torch.manual_seed(0)
    frames = [synthetic.render_scene(0, "real", "train", scene=s, frame=0, width=WIDTH, height=HEIGHT) for s in SCENES]
    images = torch.stack([dataset.normalise(f.color) for f in frames])
    targets = [_target(f, f"synthetic/real/train/{s}") for f, s in zip(frames, SCENES)]
    assert sum(len(t["labels"]) for t in targets) >= 10
    K = torch.stack([t["K"] for t in targets])
    sizes = torch.tensor([[HEIGHT, WIDTH]] * len(frames))
    masks = torch.zeros(len(frames), HEIGHT, WIDTH, dtype=torch.bool)

    # the tiny variant with the paper's head/matcher/loss defaults, narrowed further for the CPU
    p = load_params(variant="tiny", validate_variants=False)
    p["model"].update(hidden_dim=64, nheads=4, enc_layers=1, dec_layers=2, dim_feedforward=128, num_queries=20)
    p["model"]["dn"]["number"] = 2  # DINO's rule: 2 x 2 = 4 CDN groups
    model = build_model(p, num_classes=NOCS.num_classes)
    criterion = build_criterion(p, NOCS.num_classes)
    opt = torch.optim.AdamW(model.parameters(), lr=LR, weight_decay=1e-4)

    def evaluate() -> dict:
        model.eval()
        with torch.no_grad():
            out = model(images, masks, K, sizes)
        model.train()
        detections = postprocess(out, sizes, top_n=p["evaluation"]["top_n"], score_threshold=p["evaluation"]["score_threshold"])
        return metrics.evaluate(to_prediction_records(detections, targets), "nocs")["mean"]

    # one thread: on a shared 2-core machine more threads only spin (restored afterwards)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        model.train()
        first = last = None
        mean: dict = {}
        t0 = time.time()
        for it in range(1, MAX_ITERATIONS + 1):
            out = model(images, masks, K, sizes, targets)
            loss = total_loss(criterion(out, targets), criterion.weight_dict)
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 0.1)
            opt.step()
            last = float(loss.detach())
            first = last if first is None else first
            if it % CHECK_EVERY == 0 and it >= MIN_ITERATIONS:
                mean = evaluate()
                print(f"iter {it}: loss {last:.3f} ({last / first:.3f} of the first), IoU25 {mean['IoU25']:.1f}, "
                      f"IoU50 {mean['IoU50']:.1f}, 10deg10cm {mean['10deg10cm']:.1f}, "
                      f"{(time.time() - t0) / it:.2f} s/iter", flush=True)
                if last < 0.1 * first and mean["IoU25"] >= 90.0:
                    break
    finally:
        torch.set_num_threads(threads)
    assert last < 0.1 * first, f"loss went from {first:.3f} to {last:.3f} (< 90 % reduction)"
    assert mean["IoU25"] >= 90.0, mean
