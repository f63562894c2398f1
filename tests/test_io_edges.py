"""yopo.io, round-4 mutation tests: behaviour tests/test_io.py and tests/faults/ leave open.

Pinned here: atomic_write's mode check, atomic_directory over a dangling link, which writers
clean_stale_temps counts as alive (another user's process, a zombie), resolve_device's auto/None
and CUDA checks, the key path in a NaN error, over-long expected checksums, the permission rule of
extracted files (tarfile's 'data' filter), archives with a './' member, and that a failed
extraction never deletes files that were already in the destination.
"""

from __future__ import annotations

import os
import pickle
import pickletools
import subprocess
import tarfile
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

from yopo import io as yio
from yopo.io import ConfigError, DataError, UnsafeFileError


def _tar(path: Path, members: list[tuple[str, str, bytes | None, int]]) -> Path:
    """members: (name, kind 'file' or 'dir', payload, mode)."""
    import io

    with tarfile.open(path, "w") as tf:
        for name, kind, payload, mode in members:
            info = tarfile.TarInfo(name)
            info.mode = mode
            if kind == "dir":
                info.type = tarfile.DIRTYPE
                tf.addfile(info)
            else:
                info.size = len(payload)
                tf.addfile(info, io.BytesIO(payload))
    return path


# --------------------------------------------------------------------------- atomic writes


@pytest.mark.parametrize("mode", ["r", "rb", "a", "ab", "w+", "x"])
def test_atomic_write_accepts_only_w_and_wb(tmp_path, mode):
    target = tmp_path / "out.bin"
    with pytest.raises(ValueError, match="mode must be 'w' or 'wb'"):
        with yio.atomic_write(target, mode):
            pass
    assert not target.exists() and list(tmp_path.iterdir()) == []


def test_atomic_directory_replaces_a_dangling_link(tmp_path):
    # an output folder that is a link to a deleted folder (e.g. a moved data disk) is replaced by the new one
    out = tmp_path / "index"
    out.symlink_to(tmp_path / "gone")
    with yio.atomic_directory(out) as tmp:
        (tmp / "meta.json").write_text("new")
    assert not out.is_symlink() and (out / "meta.json").read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["index"]


# --------------------------------------------------------------------------- stale temporaries


def _own_temp(folder: Path, pid: int) -> Path:
    p = folder / f".part.json.{yio._HOST_TAG}{pid}.abcdefgh{yio.TEMP_MARKER}"
    p.write_text("partial")
    return p


def test_a_temp_of_another_users_live_process_is_kept(tmp_path, monkeypatch):
    # os.kill(pid, 0) raises PermissionError for a live process of another user: still a live writer
    temp = _own_temp(tmp_path, 4242)

    def kill(pid, sig):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(yio.os, "kill", kill)
    assert yio.clean_stale_temps(tmp_path) == [] and temp.exists()


@pytest.mark.skipif(not Path("/proc/self/stat").is_file(), reason="needs /proc (Linux)")
def test_a_temp_of_a_killed_but_unreaped_writer_is_stale(tmp_path):
    # a writer killed while its parent has not reaped it yet is a zombie: it will never finish the file
    proc = subprocess.Popen(["true"])
    try:
        deadline = time.monotonic() + 30
        stat = Path(f"/proc/{proc.pid}/stat")
        while stat.read_bytes().rsplit(b")", 1)[-1].split()[0] != b"Z":  # exited, not reaped (no poll/wait)
            assert time.monotonic() < deadline
            time.sleep(0.01)
        temp = _own_temp(tmp_path, proc.pid)
        assert yio.clean_stale_temps(tmp_path) == [temp] and not temp.exists()
    finally:
        proc.wait()


# --------------------------------------------------------------------------- devices


def test_resolve_device_auto_and_none_pick_cuda_only_when_there_is_one(monkeypatch):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert yio.resolve_device(None) == torch.device("cpu") and yio.resolve_device("auto") == torch.device("cpu")
    for spec in ("cuda", "cuda:1"):
        with pytest.raises(ConfigError, match=f"--device {spec}: CUDA is not available"):
            yio.resolve_device(spec)
    with pytest.raises(ConfigError, match="--gpu cuda: CUDA is not available"):
        yio.resolve_device("cuda", option="--gpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert yio.resolve_device(None) == torch.device("cuda") and yio.resolve_device("auto") == torch.device("cuda")
    assert yio.resolve_device("cuda:1") == torch.device("cuda", 1) and yio.resolve_device("cpu") == torch.device("cpu")


# --------------------------------------------------------------------------- JSON and checksums


def test_nan_errors_name_the_key_path_exactly(tmp_path):
    p = tmp_path / "metrics.json"
    for obj, where in [({"mAP": {"iou50": [0.1, float("nan")]}}, "mAP.iou50[1]"), ({"loss": float("inf")}, "loss"),
                       ([1.0, float("nan")], "[1]"), (float("nan"), "<top level>")]:
        with pytest.raises(DataError) as info:
            yio.write_json_atomic(p, obj)
        assert str(info.value).startswith(f"{p}: {where}: NaN/infinity cannot be written as JSON"), str(info.value)
    assert not p.exists()


def test_an_over_long_expected_checksum_is_a_config_error(tmp_path):
    import hashlib

    p = tmp_path / "archive.zip"
    p.write_bytes(b"data")
    good = hashlib.sha256(b"data").hexdigest()
    # a typo (one digit too many) in params.yaml, not a corrupt download to delete
    with pytest.raises(ConfigError, match="has 65 hex digits, a sha256 digest has 64"):
        yio.verify_checksum(p, "sha256:" + good + "0")


# --------------------------------------------------------------------------- result pickles and checkpoints


def _last_state(raw: bytes) -> tuple[int, int]:
    """(start, end) of the state tuple that the pickle's last BUILD applies, BUILD included."""
    marks, closed, build = [], None, None
    for op, _arg, pos in pickletools.genops(raw):
        if op.name == "MARK":
            marks.append(pos)
        elif pickletools.markobject in op.stack_before:
            closed = marks.pop()
        elif op.name == "BUILD":
            build = pos
    return closed, build + 1


def test_a_second_state_for_an_array_that_holds_data_is_refused(tmp_path):
    # numpy's __setstate__ would re-shape an array that already holds data; only a fresh empty array
    # (what _reconstruct makes) may get its state from the file
    raw = pickle.dumps(np.arange(3.0), protocol=2)
    start, end = _last_state(raw)
    p = tmp_path / "twice.pkl"
    p.write_bytes(raw[:end] + raw[start:end] + b".")  # BUILD the same state again on the filled array
    with pytest.raises(DataError, match="setting the state of a numpy array that holds data is not allowed"):
        yio.safe_load_pickle(p)
    p.write_bytes(raw)
    assert np.array_equal(yio.safe_load_pickle(p), np.arange(3.0))


def test_an_array_of_zero_size_items_cannot_claim_a_huge_shape(tmp_path):
    # zero-byte items leave no data to check the shape against: 10**9 elements from a 150-byte file
    raw = pickle.dumps(np.zeros(3, dtype="V0"), protocol=2)
    assert raw.count(b"(K\x01K\x03\x85") == 1  # the state (version, shape (3,), ...)
    p = tmp_path / "zero.pkl"
    p.write_bytes(raw.replace(b"(K\x01K\x03\x85", b"(K\x01J\x00\xca\x9a;\x85"))
    with pytest.raises(DataError, match=r"shape \(1000000000,\) with zero-size items is not allowed"):
        yio.safe_load_pickle(p)


def test_a_refused_builtin_is_named_with_its_module_when_the_opcodes_give_no_name(tmp_path, monkeypatch):
    # the fallback when the pickle's globals cannot be listed: torch's message says "GLOBAL exec"
    import builtins

    import torch

    class Reduce:
        def __reduce__(self):
            return builtins.exec, ("1",)

    p = tmp_path / "evil.pth"
    torch.save({"a": Reduce()}, p)
    monkeypatch.setattr(yio, "_checkpoint_globals", lambda path: [])
    with pytest.raises(UnsafeFileError, match=r"disallowed global builtins\.exec \("):
        yio.safe_torch_load(p)


# --------------------------------------------------------------------------- extraction


@pytest.mark.parametrize("mode", [0o644, 0o654, 0o645, 0o711, 0o400, 0o6777, 0o070], ids=oct)
def test_extracted_file_modes_follow_tarfiles_data_filter(tmp_path, mode):
    archive = _tar(tmp_path / "a.tar", [("f.bin", "file", b"x", mode)])
    dest = tmp_path / "dest"
    yio.safe_extract(archive, dest)
    with tarfile.open(archive) as tf:
        expect = tarfile.data_filter(tf.getmember("f.bin"), str(dest)).mode
    assert oct(os.stat(dest / "f.bin").st_mode & 0o7777) == oct(expect)


def test_an_archive_of_dot_extracts(tmp_path):
    # 'tar -C folder -cf a.tar .' stores the folder itself as '.' and its files as './name'
    archive = _tar(tmp_path / "a.tar", [(".", "dir", None, 0o755), ("./a.txt", "file", b"A", 0o644),
                                        ("./sub", "dir", None, 0o755), ("./sub/b.txt", "file", b"B", 0o644)])
    dest = tmp_path / "dest"
    assert yio.list_archive(archive) == [".", "./a.txt", "./sub", "./sub/b.txt"]
    assert yio.safe_extract(archive, dest) == [dest / "a.txt", dest / "sub" / "b.txt"]
    assert (dest / "sub/b.txt").read_bytes() == b"B"
    assert yio.path_inside(dest, dest) and yio.path_inside(dest, dest / "a")
    assert not yio.path_inside(dest, tmp_path / "dest2") and not yio.path_inside(dest, tmp_path)


def test_a_failed_extraction_keeps_the_files_that_were_already_there(tmp_path):
    archive = tmp_path / "bad.zip"
    with zipfile.ZipFile(archive, "w", zipfile.ZIP_STORED) as zf:
        zf.writestr("a/first.txt", b"first file is fine")
        zf.writestr("a/second.txt", b"SECOND-FILE-PAYLOAD")
    archive.write_bytes(archive.read_bytes().replace(b"SECOND-FILE-PAYLOAD", b"SECOND-FILE-PAYLOAX"))
    dest = tmp_path / "dest"
    (dest / "a").mkdir(parents=True)
    (dest / "a" / "first.txt").write_text("old version")
    (dest / "keep.txt").write_text("unrelated")
    with pytest.raises(DataError, match="corrupt"):
        yio.safe_extract(archive, dest)
    # replaced before the failure: new content (documented); never deleted; the new file is removed again
    assert (dest / "a" / "first.txt").read_bytes() == b"first file is fine"
    assert not (dest / "a" / "second.txt").exists() and (dest / "keep.txt").read_text() == "unrelated"
