"""The whole synthetic chain without Snakemake: generate -> pack -> download (file://) -> extract -> prepare (CLI) -> load."""

from __future__ import annotations

import pytest

from yopo.cli import main
from yopo.data.download import load_sources, pack_synthetic


def test_synthetic_chain_via_cli(tmp_path, capsys):
    synthetic = pytest.importorskip("yopo.data.synthetic")
    src_train, src_test = tmp_path / "src_train", tmp_path / "src_test"
    synthetic.generate_dataset(src_train, "real", "train", 2, seed=1)
    synthetic.generate_dataset(src_test, "real", "test", 2, seed=1)
    manifest = pack_synthetic([src_train, src_test], "real", tmp_path / "remote")
    archives = load_sources(manifest)["synthetic_real"]["archives"]
    assert set(archives) == {"real_train.zip", "real_test.zip", "obj_models.zip", "gts.zip", "deformnet_eval.zip"}
    root = tmp_path / "data"
    for name in ("real_test.zip", "obj_models.zip", "deformnet_eval.zip"):
        raw = tmp_path / "raw" / name
        assert main(["download", "--sources", str(manifest), "--dataset", "synthetic_real", "--archive", name,
                     "--out", str(raw), "--no-progress"]) == 0
        assert main(["download", "--sources", str(manifest), "--dataset", "synthetic_real", "--archive", name,
                     "--extract", str(raw), "--dest", str(root), "--marker", str(root / ".extracted" / f"{name}.json")]) == 0
    assert (root / "Real/test/scene_1/0000_color.png").is_file()
    assert (root / "results/nocs_results/real_test").is_dir()
    out = tmp_path / "index"
    assert main(["prepare", "--dataset", "synthetic_real", "--split", "test", "--root", str(root), "--out", str(out),
                 "--no-progress"]) == 0
    from yopo.data import load_index

    ix = load_index(out)
    assert len(ix) == 2 and ix.num_instances > 0 and ix.report()["images_kept"] == 2
    # bad input through the CLI: exit code 2 and a message naming the folder
    assert main(["prepare", "--dataset", "synthetic_real", "--split", "train", "--root", str(root), "--out",
                 str(tmp_path / "x"), "--no-progress"]) == 2
    assert "Real/train: split folder not found" in capsys.readouterr().err
