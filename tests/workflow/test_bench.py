"""Inference-time breakdown: the hooks time what they claim, on a toy network and on tiny YOPO."""

from __future__ import annotations

import json
import time

import torch
from torch import nn

from yopo.bench import benchmark_model, time_breakdown
from yopo.cli import main
from yopo.config import load_params


class Sleep(nn.Module):
    def __init__(self, seconds: float) -> None:
        super().__init__()
        self.seconds = seconds

    def forward(self, x):
        time.sleep(self.seconds)
        return x


class Toy(nn.Module):
    """backbone 30 ms (in a ModuleList, as DINO keeps it), transformer 50 ms, pose head 2 x 10 ms, 5 ms other."""

    def __init__(self) -> None:
        super().__init__()
        self.backbone = nn.ModuleList([Sleep(0.03)])
        self.transformer = Sleep(0.05)
        self.pose_head = Sleep(0.01)
        self.interm_pose_head = Sleep(0.0)

    def forward(self, x):
        x = self.backbone[0](x)
        time.sleep(0.005)
        x = self.transformer(x)
        x = self.pose_head(self.pose_head(x))
        return self.interm_pose_head(x)


def test_breakdown_of_a_network_with_known_part_times():
    model, x = Toy(), torch.zeros(1)
    res = time_breakdown(model, lambda: model(x), lambda out: None, iterations=3, warmup=1,
                         device=torch.device("cpu"), batch_size=1)
    for part, ms in (("backbone", 30), ("transformer", 50), ("pose_head", 20), ("other", 5)):
        assert ms * 0.95 <= res[part] <= ms + 40, (part, res[part])
    assert 105 * 0.95 <= res["total"] and res["calls_per_forward"]["pose_head"] == 3  # 2 + 1 interm
    assert abs(res["fps"] - 1000 / res["total"]) < 1e-9


def test_batch_size_divides_the_times_per_image():
    model, x = Toy(), torch.zeros(1)
    res = time_breakdown(model, lambda: model(x), lambda out: None, iterations=2, warmup=0,
                         device=torch.device("cpu"), batch_size=4)
    assert 30 / 4 * 0.95 <= res["backbone"] <= 30 / 4 + 10


def test_tiny_yopo_breakdown_and_json_for_the_tables(tmp_path, capsys):
    from yopo.evaluation.tables import INFERENCE_KEYS

    params = load_params(variant="tiny")
    # 160x128 at strides 16-128 gives 108 encoder tokens, more than the 50 queries
    res = benchmark_model(params, images=2, warmup=0, input_size=(160, 128), device="cpu")
    assert res["backbone_ms"] > 0 and res["transformer_ms"] > 0 and res["pose_head_ms"] > 0
    # the shared pose head runs once on all decoder layers' queries, the proposals' head once
    assert res["calls_per_forward"]["pose_head"] == 2
    assert "missing_parts" not in res and res["label"] == "tiny"
    out = tmp_path / "b.json"
    assert main(["bench", "--variant", "tiny", "--images", "1", "--warmup", "0", "--input-size", "160", "128",
                 "--device", "cpu", "--out", str(out)]) == 0
    data = json.loads(out.read_text())
    assert set(INFERENCE_KEYS) <= set(data) and "device" in data
    assert data["paper_ms_per_image_a6000"] is None  # no paper figure for the tiny model
