"""Training-loss tables put on one axis of images seen (yopo.train.logging, compare_train_losses.py)."""

from __future__ import annotations

import io
from pathlib import Path

import pytest

from yopo.io import write_json_atomic
from yopo.train.logging import TrainLogger, means_by_images_seen, read_train_table


@pytest.fixture(scope="module")
def cmp(load_benchmark):
    """benchmarks/compare_train_losses.py as a module."""
    return load_benchmark("compare_train_losses")


def _log_run(run: Path, batch: int, steps: int, loss_of_images, log_every: int = 2) -> None:
    """A run folder whose train.tsv the real logger writes; the loss is a function of images seen."""
    lg = TrainLogger(run, total_steps=steps, log_every=log_every, stream=io.StringIO(), use_tqdm=False)
    for k in range(1, steps + 1):
        lg.step(k, 0, 1, {"loss": 1.0, "loss_depth": loss_of_images(k * batch)}, 1e-4, 1e-5, images=batch)
    lg.close()


def test_windows_count_images_not_steps(tmp_path):
    # rows are the logger's interval means: batch 2, a row every 2 steps = every 4 images
    _log_run(tmp_path / "b2", batch=2, steps=8, loss_of_images=float)
    rows = read_train_table(tmp_path / "b2")
    assert [r["step"] for r in rows] == [2, 4, 6, 8]
    # the row at step 2 is the mean of steps 1-2 (images 2 and 4): 3.0; at step 4: 7.0 ...
    assert [r["loss_depth"] for r in rows] == pytest.approx([3.0, 7.0, 11.0, 15.0])
    windows = means_by_images_seen(rows, images_per_step=2, window=8, columns=["loss_depth", "absent"])
    assert [(w["images_from"], w["images_to"], w["rows"]) for w in windows] == [(0, 8, 2), (8, 16, 2)]
    assert windows[0]["loss_depth"] == pytest.approx(5.0) and windows[1]["loss_depth"] == pytest.approx(13.0)
    assert windows[0]["absent"] is None
    # the boundary belongs to the lower window: a row at exactly 8 images is in (0, 8]
    assert means_by_images_seen([{"step": 4, "x": 1.0}], 2, 8, ["x"])[0]["images_from"] == 0
    with pytest.raises(ValueError, match="images_per_step"):
        means_by_images_seen(rows, images_per_step=0, window=8, columns=["loss_depth"])


def test_two_batch_sizes_with_one_curve_read_level(cmp, tmp_path, capsys):
    """Runs at batch 2 and 4 whose loss depends only on images seen compare as equal per window."""

    def curve(images: int) -> float:
        return 100.0 / images

    _log_run(tmp_path / "b2", batch=2, steps=40, loss_of_images=curve, log_every=1)
    _log_run(tmp_path / "b4", batch=4, steps=20, loss_of_images=curve, log_every=1)
    _log_run(tmp_path / "b4x2", batch=4, steps=20, loss_of_images=lambda n: 2 * curve(n), log_every=1)
    write_json_atomic(tmp_path / "b4" / "train_summary.json", {"batch": {"global": 4}})
    assert cmp.main([str(tmp_path / "b2") + ":2", str(tmp_path / "b4"), f"{tmp_path / 'b4x2'}:4",
                     "--window", "40", "--columns", "loss_depth"]) == 0
    out = capsys.readouterr().out
    table = [line for line in out.splitlines() if line.startswith("| 40-80 ")]
    assert len(table) == 1
    # batch 4 logs at images 44, 48, ..., 80 and batch 2 at 42, 44, ..., 80: the same curve, means
    # within a few percent; the doubled curve reads about +100 %
    cells = table[0].split("|")[2].split(" / ")
    b2, b4, b4x2 = (float(c.split()[0]) for c in cells)
    assert b4 == pytest.approx(b2, rel=0.03) and b4x2 == pytest.approx(2 * b4)
    pct = float(cells[2].split("(")[1].split()[0])
    assert pct == pytest.approx((b4x2 / b2 - 1) * 100, abs=1) and 90 < pct < 110


def test_errors_name_the_run_and_what_is_missing(cmp, tmp_path):
    _log_run(tmp_path / "a", batch=2, steps=4, loss_of_images=float)
    with pytest.raises(SystemExit, match="no train_summary.json"):
        cmp.parse_run(str(tmp_path / "a"))
    with pytest.raises(SystemExit, match="must be an integer"):
        cmp.parse_run(f"{tmp_path / 'a'}:two")
    with pytest.raises(SystemExit, match="no metrics/train.tsv"):
        cmp.parse_run(str(tmp_path / "missing") + ":2")
    with pytest.raises(SystemExit, match="no column 'loss_rot'"):
        cmp.main([f"{tmp_path / 'a'}:2", f"{tmp_path / 'a'}:2", "--columns", "loss_rot"])
