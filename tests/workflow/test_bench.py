"""Inference-time breakdown: the hooks time what they claim, on a toy network (on a fake clock) and on
tiny YOPO."""

from __future__ import annotations

import json

import pytest
import torch
from torch import nn

from yopo.bench import benchmark_model, part_timer, time_breakdown
from yopo.cli import main
from yopo.config import load_params


class Tick(nn.Module):
    """Moves the fake clock (tests/conftest.py::bench_clock) forward by ``seconds`` per call."""

    def __init__(self, clock, seconds: float) -> None:
        super().__init__()
        self.clock, self.seconds = clock, seconds

    def forward(self, x):
        self.clock.advance(self.seconds)
        return x


class Toy(nn.Module):
    """backbone 30 ms (in a ModuleList, as DINO keeps it), transformer 50 ms, pose head 2 x 10 ms, 5 ms other."""

    def __init__(self, clock) -> None:
        super().__init__()
        self.clock = clock
        self.backbone = nn.ModuleList([Tick(clock, 0.03)])
        self.transformer = Tick(clock, 0.05)
        self.pose_head = Tick(clock, 0.01)
        self.interm_pose_head = Tick(clock, 0.0)

    def forward(self, x):
        x = self.backbone[0](x)
        self.clock.advance(0.005)
        x = self.transformer(x)
        x = self.pose_head(self.pose_head(x))
        return self.interm_pose_head(x)


def test_breakdown_of_a_network_with_known_part_times(bench_clock):
    model, x = Toy(bench_clock), torch.zeros(1)
    res = time_breakdown(model, lambda: model(x), lambda out: None, iterations=3, warmup=1,
                         device=torch.device("cpu"), batch_size=1)
    for part, ms in (("backbone", 30), ("transformer", 50), ("pose_head", 20), ("other", 5)):
        assert res[part] == pytest.approx(ms), part
    assert res["total"] == pytest.approx(105) and res["calls_per_forward"]["pose_head"] == 3  # 2 + 1 interm
    assert abs(res["fps"] - 1000 / res["total"]) < 1e-9


def test_batch_size_divides_the_times_per_image(bench_clock):
    model, x = Toy(bench_clock), torch.zeros(1)
    res = time_breakdown(model, lambda: model(x), lambda out: None, iterations=2, warmup=0,
                         device=torch.device("cpu"), batch_size=4)
    assert res["backbone"] == pytest.approx(30 / 4)


def test_postprocess_is_the_median_of_the_per_iteration_post_processing_times(bench_clock):
    # forwards of 10, 20, 30 ms; post-processing 15 ms once, then 0: its median is 0, while the
    # difference of the medians (total 25 - forward 20) would say 5 ms
    fw = iter([0.0, 0.010, 0.020, 0.030])
    pp = iter([0.0, 0.015, 0.0, 0.0])
    res = time_breakdown(nn.Module(), lambda: bench_clock.advance(next(fw, 0.0)),
                         lambda _: bench_clock.advance(next(pp, 0.0)), iterations=3, warmup=1,
                         device=torch.device("cpu"))
    assert res["postprocess"] == pytest.approx(0.0, abs=1e-9), res
    assert res["forward"] == pytest.approx(20.0)


def test_part_timer_times_dotted_module_paths_of_any_parts(bench_clock):
    class Inner(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.encoder, self.decoder = Tick(bench_clock, 0.02), Tick(bench_clock, 0.01)

        def forward(self, x):
            return self.decoder(self.encoder(x))

    class Net(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.backbone, self.transformer = nn.ModuleList([Tick(bench_clock, 0.0)]), Inner()

        def forward(self, x):
            return self.transformer(self.backbone[0](x))

    net = Net()
    parts = {"backbone": ("backbone",), "encoder": ("transformer.encoder",), "decoder": ("transformer.decoder",),
             "absent": ("transformer.nothing",)}
    with part_timer(net, torch.device("cpu"), parts) as timer:
        net(torch.zeros(1))
        assert timer.totals["encoder"] == pytest.approx(0.02) and timer.totals["decoder"] == pytest.approx(0.01)
        assert timer.calls == {"backbone": 1, "encoder": 1, "decoder": 1, "absent": 0}
        assert timer.missing == ["absent"]
    net(torch.zeros(1))  # hooks removed on exit
    assert timer.calls["encoder"] == 1


def test_bench_refuses_a_bad_device_or_input_size_with_a_message(capsys):
    base = ["bench", "--variant", "tiny", "--images", "1", "--warmup", "0"]
    assert main(base + ["--device", "gpu"]) == 2
    assert "--device gpu" in capsys.readouterr().err
    assert main(base + ["--device", "cpu", "--input-size", "0", "48"]) == 2
    assert "--input-size 0 48" in capsys.readouterr().err
    # too few encoder tokens for the 50 queries: the model's message, as a clean error naming the option
    assert main(base + ["--device", "cpu", "--input-size", "64", "48"]) == 2
    err = capsys.readouterr().err
    assert "--input-size" in err and "num_queries" in err and "Traceback" not in err


def test_tiny_yopo_breakdown_and_json_for_the_tables(tmp_path, capsys):
    from yopo.evaluation.tables import INFERENCE_KEYS

    params = load_params(variant="tiny")
    # 160x128 at strides 16-128 gives 108 encoder tokens, more than the 50 queries
    res = benchmark_model(params, images=2, warmup=0, input_size=(160, 128), device="cpu")
    assert res["backbone_ms"] > 0 and res["transformer_ms"] > 0 and res["pose_head_ms"] > 0
    # the shared pose head runs once on all decoder layers' queries, the proposals' head once
    assert res["calls_per_forward"]["pose_head"] == 2
    assert "missing_parts" not in res and res["label"] == "tiny"
    ms = res["ms_per_image"]
    assert "fps" not in ms and res["fps"] > 0  # FPS is no time per image: only the flat key
    assert abs(ms["forward_hooked"] - (ms["backbone"] + ms["transformer"] + ms["pose_head"] + ms["other"])) < 0.01
    out = tmp_path / "b.json"
    assert main(["bench", "--variant", "tiny", "--images", "1", "--warmup", "0", "--input-size", "160", "128",
                 "--device", "cpu", "--out", str(out)]) == 0
    data = json.loads(out.read_text())
    assert set(INFERENCE_KEYS) <= set(data) and "device" in data
    # the summary line puts the parts beside the hooked run's forward time, which they add up to
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert f"forward {data['ms_per_image']['forward_hooked']:.1f} ms = backbone" in line, line
    assert data["paper_ms_per_image_a6000"] is None  # no paper figure for the tiny model
