"""Two set-asides of one run folder within the same second (the stamp's resolution) keep both runs."""

from yopo.train import checkpoint as ckpt_mod


def test_set_aside_with_a_taken_stamp_gets_a_numbered_folder(tmp_path):
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "last.pt").write_bytes(b"1")
    first = ckpt_mod.set_aside(run, "20261224T184936Z")
    (run / "model.pt").write_bytes(b"2")
    second = ckpt_mod.set_aside(run, "20261224T184936Z")
    (run / "model.pt").write_bytes(b"3")
    third = ckpt_mod.set_aside(run, "20261224T184936Z")
    assert [first.name, second.name, third.name] == ["20261224T184936Z", "20261224T184936Z-1", "20261224T184936Z-2"]
    assert (first / "checkpoints" / "last.pt").read_bytes() == b"1"
    assert (second / "model.pt").read_bytes() == b"2" and (third / "model.pt").read_bytes() == b"3"
    assert sorted(p.name for p in run.iterdir()) == ["superseded"]
