"""yopo.bench on a fake clock: the breakdown's figures as closed forms of known part times.

``time.perf_counter`` of :mod:`yopo.bench` is replaced by a clock that only the toy modules
advance, so every median, mean, share and log line is exact (no sleeping, no timed bounds).
``benchmark_model`` runs on a fake network (``yopo.model.build_model`` and
``yopo.postprocess.postprocess`` replaced), which pins what it records, not the tiny YOPO's speed.
"""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

import yopo.bench as B
from yopo.io import ConfigError


@pytest.fixture
def clock(bench_clock):  # tests/conftest.py
    return bench_clock


class Tick(nn.Module):
    """Advances the clock by the next of ``seconds`` (cycling) per call."""

    def __init__(self, clock, *seconds: float) -> None:
        super().__init__()
        self.clock, self.seconds, self.n = clock, seconds, 0

    def forward(self, x):
        self.clock.advance(self.seconds[self.n % len(self.seconds)])
        self.n += 1
        return x


class Toy(nn.Module):
    """backbone 30 ms (in a ModuleList), 5 ms other, transformer 50 ms, pose head 2 x 10 ms, interm head 2 ms."""

    def __init__(self, clock) -> None:
        super().__init__()
        self.clock = clock
        self.backbone = nn.ModuleList([Tick(clock, 0.030)])
        self.transformer = Tick(clock, 0.050)
        self.pose_head = Tick(clock, 0.010)
        self.interm_pose_head = Tick(clock, 0.002)

    def forward(self, x):
        x = self.backbone[0](x)
        self.clock.advance(0.005)
        x = self.transformer(x)
        x = self.pose_head(self.pose_head(x))
        return self.interm_pose_head(x)


def _run(model, clock, post_s=0.004, iterations=3, warmup=1, batch_size=1, log=None):
    x = torch.zeros(1)
    return B.time_breakdown(model, lambda: model(x), lambda out: clock.advance(post_s), iterations, warmup,
                            torch.device("cpu"), batch_size, log)


def test_breakdown_figures_are_the_part_times_exactly(clock):
    res = _run(Toy(clock), clock)
    expected = {"backbone": 30.0, "transformer": 50.0, "pose_head": 22.0, "other": 5.0, "forward_hooked": 107.0,
                "forward": 107.0, "postprocess": 4.0, "total": 111.0, "total_mean": 111.0}
    for key, ms in expected.items():
        assert res[key] == pytest.approx(ms, abs=1e-6), key
    assert res["fps"] == pytest.approx(1000 / 111.0)
    # shares are of the hooked forward (107 ms), not of the end-to-end total (111 ms)
    for part in ("backbone", "transformer", "pose_head"):
        assert res["share"][part] == pytest.approx(100 * expected[part] / 107.0), part
    assert res["calls_per_forward"] == {"backbone": 1, "transformer": 1, "pose_head": 3}
    assert "missing_parts" not in res


def test_total_mean_is_the_mean_and_total_the_median(clock):
    model = Toy(clock)
    model.transformer = Tick(clock, 0.050, 0.050, 0.350)  # one slow iteration in three (warmup=0)
    res = _run(model, clock, warmup=0)
    assert res["total"] == pytest.approx(111.0)
    assert res["total_mean"] == pytest.approx(111.0 + 300.0 / 3)


def test_other_is_never_negative_when_part_medians_outgrow_the_forward_median(clock):
    # per hooked iteration: backbone 10, 10, 0 ms and transformer 0, 10, 10 ms: forwards 10, 20, 10 ms
    # (median 10) but the part medians are 10 + 10 = 20 ms. Calls 0-2 are the end-to-end run, 3 the
    # untimed hooked pass, 4-6 the timed hooked passes (entries 1, 2, 0 of the cycles).
    class Net(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.backbone = Tick(clock, 0.0, 0.010, 0.010)
            self.transformer = Tick(clock, 0.010, 0.0, 0.010)

        def forward(self, x):
            return self.transformer(self.backbone(x))

    res = _run(Net(), clock, post_s=0.0, warmup=0)
    assert res["backbone"] == pytest.approx(10.0) and res["transformer"] == pytest.approx(10.0)
    assert res["forward_hooked"] == pytest.approx(10.0)
    assert res["other"] == 0.0


def test_batch_size_makes_every_figure_per_image(clock):
    res = _run(Toy(clock), clock, batch_size=4)
    assert res["backbone"] == pytest.approx(30.0 / 4) and res["total"] == pytest.approx(111.0 / 4)
    assert res["fps"] == pytest.approx(4000 / 111.0)


def test_progress_is_logged_every_fifth_of_the_iterations(clock):
    lines = []
    _run(Toy(clock), clock, iterations=10, warmup=0, log=lines.append)
    assert lines == [f"bench: end to end {i}/10, 111.0 ms/img" for i in (2, 4, 6, 8, 10)]


def test_zero_iterations_is_a_config_error(clock):
    with pytest.raises(ConfigError, match="got 0 iterations"):
        _run(Toy(clock), clock, iterations=0)


def test_a_part_with_one_of_its_modules_is_not_missing():
    class NoInterm(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.backbone, self.transformer, self.pose_head = nn.Identity(), nn.Identity(), nn.Identity()

        def forward(self, x):
            return self.pose_head(self.transformer(self.backbone(x)))

    with B.part_timer(NoInterm(), torch.device("cpu")) as timer:
        assert timer.missing == []
    with B.part_timer(nn.Sequential(nn.Identity()), torch.device("cpu")) as timer:
        assert timer.missing == ["backbone", "transformer", "pose_head"]


# --------------------------------------------------------------------------- benchmark_model's record


class FakeNet(nn.Module):
    """The network benchmark_model builds, with 123456 parameters; ``fail`` raises on every call."""

    def __init__(self, clock, fail: Exception | None = None) -> None:
        super().__init__()
        self.clock, self.fail = clock, fail
        self.weights = nn.Parameter(torch.zeros(123456))
        self.backbone, self.transformer = Tick(clock, 0.020), Tick(clock, 0.030)
        self.pose_head, self.interm_pose_head = Tick(clock, 0.004), Tick(clock, 0.001)
        self.seen = []

    def forward(self, images, masks, intrinsics=None, image_sizes=None):
        if self.fail is not None:
            raise self.fail
        self.seen.append(tuple(images.shape))
        return self.interm_pose_head(self.pose_head(self.transformer(self.backbone(images))))


@pytest.fixture
def fake_net(monkeypatch, clock):
    import yopo.model
    import yopo.postprocess

    box = {"fail": None}

    def build(params, num_classes=6):
        box["net"] = FakeNet(clock, box["fail"])
        return box["net"]

    monkeypatch.setattr(yopo.model, "build_model", build)
    monkeypatch.setattr(yopo.postprocess, "postprocess", lambda out, sizes, **kw: clock.advance(0.002))
    return box


@pytest.fixture(scope="module")
def r50_params():
    from yopo.config import load_params

    return load_params()  # model.backbone r50: the paper has its figures


def test_benchmark_model_records_what_was_timed(fake_net, r50_params):
    res = B.benchmark_model(r50_params, images=5, warmup=1, input_size=(64, 48), batch_size=2, device="cpu",
                            amp=True, label="mine")
    # 5 images at batch size 2: 2 timed forwards of 2 images (a partial batch is not timed)
    assert res["images"] == 4 and res["batch_size"] == 2
    assert res["label"] == "mine" and res["backbone"] == "r50"
    assert res["paper_ms_per_image_a6000"] == B.PAPER_MS["r50"]  # by backbone, whatever the label
    assert res["amp_bf16"] is False  # bf16 autocast only on CUDA
    assert res["parameters_M"] == 0.123
    assert res["input_size"] == [64, 48] and fake_net["net"].seen[0] == (2, 3, 48, 64)
    assert res["total_ms"] == pytest.approx(57.0 / 2) and res["backbone_ms"] == pytest.approx(10.0)
    assert res["fps"] == pytest.approx(round(2000 / 57.0, 3))
    assert res["ms_per_image"]["postprocess"] == pytest.approx(1.0)


@pytest.mark.parametrize("error", [ValueError("too few encoder tokens"), RuntimeError("shape mismatch")])
def test_an_input_the_network_cannot_take_names_the_input_size(fake_net, r50_params, error):
    fake_net["fail"] = error
    with pytest.raises(ConfigError, match=r"r50 network fails on a 64x48 input \(--input-size\) at batch size 1: "
                                          + str(error)):
        B.benchmark_model(r50_params, images=1, warmup=0, input_size=(64, 48), device="cpu")


def test_paper_figures_by_backbone():
    assert B.PAPER_MS["r50"] == {"backbone": 7.4, "transformer": 33.1, "pose_head": 9.1, "total": 49.7}
    assert B.PAPER_MS["swinl"]["total"] == 124.5 and math.isclose(B.PAPER_MS["swinl"]["backbone"], 49.1)


def test_postprocess_is_the_median_of_the_per_iteration_post_processing_times(clock):
    # forwards of 10, 20, 30 ms; post-processing 15 ms once, then 0: its median is 0, while the
    # difference of the medians (total 25 - forward 20) would say 5 ms
    fw = iter([0.0, 0.010, 0.020, 0.030])
    pp = iter([0.0, 0.015, 0.0, 0.0])
    res = B.time_breakdown(nn.Module(), lambda: clock.advance(next(fw, 0.0)),
                         lambda _: clock.advance(next(pp, 0.0)), iterations=3, warmup=1,
                         device=torch.device("cpu"))
    assert res["postprocess"] == pytest.approx(0.0, abs=1e-9), res
    assert res["forward"] == pytest.approx(20.0)


def test_part_timer_times_dotted_module_paths_of_any_parts(clock):
    class Inner(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.encoder, self.decoder = Tick(clock, 0.02), Tick(clock, 0.01)

        def forward(self, x):
            return self.decoder(self.encoder(x))

    class Net(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.backbone, self.transformer = nn.ModuleList([Tick(clock, 0.0)]), Inner()

        def forward(self, x):
            return self.transformer(self.backbone[0](x))

    net = Net()
    parts = {"backbone": ("backbone",), "encoder": ("transformer.encoder",), "decoder": ("transformer.decoder",),
             "absent": ("transformer.nothing",)}
    with B.part_timer(net, torch.device("cpu"), parts) as timer:
        net(torch.zeros(1))
        assert timer.totals["encoder"] == pytest.approx(0.02) and timer.totals["decoder"] == pytest.approx(0.01)
        assert timer.calls == {"backbone": 1, "encoder": 1, "decoder": 1, "absent": 0}
        assert timer.missing == ["absent"]
    net(torch.zeros(1))  # hooks removed on exit
    assert timer.calls["encoder"] == 1
