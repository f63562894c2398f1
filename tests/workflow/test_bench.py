"""Inference-time breakdown of tiny YOPO through ``yopo bench`` (the breakdown's arithmetic on a toy
network and a fake clock: tests/test_bench_details.py)."""

from __future__ import annotations

import json

from yopo.bench import benchmark_model
from yopo.cli import main
from yopo.config import load_params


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
