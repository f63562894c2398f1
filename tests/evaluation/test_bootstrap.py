"""Bootstrap intervals of the metrics: resampled APs against explicit multisets, worked cases."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from eval_builders import random_records
from yopo.categories import NOCS
from yopo.evaluation.bootstrap import bootstrap_intervals, format_intervals, scene_groups
from yopo.evaluation.io import validate_records
from yopo.evaluation.nocs_metrics import (
    METRIC_NAMES,
    class_average_precisions,
    class_mean,
    evaluate,
    flatten_records,
    get_protocol,
    match_flat,
)


def _matches(records, protocol="nocs"):
    proto = get_protocol(protocol)
    return match_flat(flatten_records(validate_records(records, proto.categories)), proto)


def _no_ties(records):
    """Scores without exact ties across images, so that AP does not depend on how ties are ordered."""
    rng = np.random.default_rng(7)
    for r in records:
        r["pred_scores"] = rng.uniform(0.01, 1.0, len(r["pred_scores"]))
    return records


@pytest.mark.parametrize("protocol", ["nocs", "strict"])
def test_weighted_aps_equal_the_evaluation_of_the_repeated_images(protocol):
    recs = _no_ties(random_records(3, 24, ties=False))
    counts = np.random.default_rng(0).integers(0, 4, len(recs))
    counts[0] = 0  # an image left out altogether
    multiset = [dict(copy.deepcopy(r), image_id=f"{r['image_id']}#{k}")
                for r, c in zip(recs, counts) for k in range(c)]
    want = evaluate(multiset, protocol)["per_class"]
    got = class_average_precisions(_matches(recs, protocol), get_protocol(protocol).categories, counts)
    for cls in want:
        for m in METRIC_NAMES:
            if want[cls][m] is None:
                assert got[cls][m] is None, (cls, m)
            else:
                assert got[cls][m] == pytest.approx(want[cls][m], abs=1e-9), (cls, m)


def test_unit_counts_give_the_reading():
    recs = random_records(5, 30)
    m = evaluate(recs, "nocs")
    got = class_average_precisions(_matches(recs), NOCS, np.ones(len(recs), dtype=np.int64))
    assert got == m["per_class"]


def test_identical_images_have_no_spread_and_no_bias():
    recs = [dict(copy.deepcopy(random_records(11, 1)[0]), image_id=f"img{i}") for i in range(12)]
    b = bootstrap_intervals(_matches(recs), NOCS, resamples=50)
    reading = evaluate(recs, "nocs")["mean"]
    for k, v in b["mean"].items():
        if reading[k] is None:
            assert v["std"] is None
            continue
        assert v["std"] == pytest.approx(0, abs=1e-9) and v["bias"] == pytest.approx(0, abs=1e-9)
        assert v["low"] == pytest.approx(reading[k]) and v["high"] == pytest.approx(reading[k])


def test_scenes_are_drawn_whole():
    recs = random_records(2, 20)
    one_scene = np.zeros(len(recs), dtype=np.int64)  # every resample is the whole set again
    b = bootstrap_intervals(_matches(recs), NOCS, resamples=20, groups=one_scene)
    assert b["units"] == "scenes" and b["groups"] == 1
    assert all(v["std"] in (None, pytest.approx(0, abs=1e-9)) for v in b["mean"].values())
    labelled = bootstrap_intervals(_matches(recs), NOCS, resamples=20, groups=np.repeat([7, 3], [5, len(recs) - 5]))
    assert labelled["groups"] == 2  # any labels, counted by their distinct values
    by_image = bootstrap_intervals(_matches(recs), NOCS, resamples=20)
    assert by_image["units"] == "images" and by_image["groups"] == len(recs)
    assert by_image["mean"]["IoU25"]["std"] > 0


def test_basic_interval_is_the_quantiles_reflected_about_the_reading():
    recs = random_records(8, 40)
    b = bootstrap_intervals(_matches(recs), NOCS, resamples=200, level=0.8, seed=4)
    reading = evaluate(recs, "nocs")["mean"]["IoU25"]
    draws = _draws(recs, 200, 4, "IoU25")
    q10, q90 = np.quantile(draws, [0.1, 0.9])
    v = b["mean"]["IoU25"]
    assert v["low"] == pytest.approx(max(2 * reading - q90, 0))
    assert v["high"] == pytest.approx(min(2 * reading - q10, 100))
    assert 2 * reading - q10 < 100  # so the case checks the reflection, not the clip
    assert v["bias"] == pytest.approx(np.mean(draws) - reading) and v["std"] == pytest.approx(np.std(draws))


def _draws(recs, resamples, seed, metric):
    """The resampled readings of ``metric`` as bootstrap_intervals draws them (images as the units)."""
    m = _matches(recs)
    rng = np.random.default_rng(seed)
    n = len(recs)
    return [class_mean(class_average_precisions(m, NOCS, np.bincount(rng.integers(0, n, n), minlength=n)))[0][metric]
            for _ in range(resamples)]


def test_the_interval_stays_inside_the_range_of_an_ap():
    recs = random_records(6, 12)  # IoU50 about 92 with a spread of 5: the reflection would pass 100
    b = bootstrap_intervals(_matches(recs), NOCS, resamples=100)
    assert all(0 <= v["low"] <= v["high"] <= 100 for v in b["mean"].values() if v["low"] is not None)
    assert max(v["high"] for v in b["mean"].values() if v["high"] is not None) == 100


def test_seeded_and_carried_by_evaluate():
    recs = random_records(4, 30)
    a = evaluate(recs, "nocs", bootstrap_resamples=30, bootstrap_seed=1)
    b = evaluate(recs, "nocs", bootstrap_resamples=30, bootstrap_seed=1)
    c = evaluate(recs, "nocs", bootstrap_resamples=30, bootstrap_seed=2)
    plain = evaluate(recs, "nocs")
    assert "bootstrap" not in plain and a["mean"] == plain["mean"]
    assert a["bootstrap"] == b["bootstrap"] and a["bootstrap"] != c["bootstrap"]
    assert a["bootstrap"]["resamples"] == 30 and a["bootstrap"]["level"] == 0.9
    line = format_intervals(a)
    assert line.startswith("90 % intervals (30 resamples of the 30 images): IoU25 ")


@pytest.mark.parametrize("kwargs, message", [
    ({"bootstrap_resamples": -2}, "bootstrap resamples: -2 is not a positive integer"),
    ({"bootstrap_resamples": 1.5}, "bootstrap resamples: 1.5 is not a positive integer"),
    ({"bootstrap_resamples": 10, "bootstrap_level": 1.0}, "bootstrap level: 1.0 is not in (0, 1)"),
])
def test_bad_settings_are_refused_by_name(kwargs, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        evaluate(random_records(1, 3), "nocs", **kwargs)


def test_scene_groups_from_image_ids():
    ids = ["Real/test/scene_1/0000", "Real/test/scene_1/0001", "Real/test/scene_2/0000", "loose", None,
           "CAMERA/val/00001/0003", "loose"]
    g = scene_groups(ids)
    assert g.tolist() == [0, 0, 1, 2, 3, 4, 5]
