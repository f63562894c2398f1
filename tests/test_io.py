"""yopo.io: atomic writes (also on a full disk and under SIGKILL), JSON, checksums, pickles, checkpoints."""

from __future__ import annotations

import argparse
import errno
import os
import pickle
import signal
import subprocess
import sys
import textwrap
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from yopo import io as yio
from yopo.io import DataError, DiskFullError, UnsafeFileError, YopoError

REPO = Path(__file__).resolve().parents[1]


def _no_temps(folder: Path) -> bool:
    return not any(yio.TEMP_MARKER in p.name for p in folder.rglob("*"))


# --------------------------------------------------------------------------- atomic_write


def test_atomic_write_replaces_with_usual_permissions(tmp_path):
    target = tmp_path / "sub" / "a.txt"
    with yio.atomic_write(target, "w") as fh:
        fh.write("héllo")
        assert not target.exists(), "the final name must not appear before the rename"
    assert target.read_text(encoding="utf-8") == "héllo"
    umask = os.umask(0)
    os.umask(umask)
    assert (target.stat().st_mode & 0o777) == 0o666 & ~umask
    assert _no_temps(tmp_path)


def test_atomic_write_error_in_body_keeps_previous(tmp_path):
    target = tmp_path / "ckpt.pth"
    target.write_bytes(b"previous")
    with pytest.raises(RuntimeError):
        with yio.atomic_write(target) as fh:
            fh.write(b"half of the new")
            raise RuntimeError("boom")
    assert target.read_bytes() == b"previous"
    assert _no_temps(tmp_path)


def test_atomic_write_rejects_other_modes(tmp_path):
    with pytest.raises(ValueError):
        with yio.atomic_write(tmp_path / "x", "a"):
            pass


@pytest.mark.parametrize("where", ["fsync", "write", "replace"])
def test_disk_full_keeps_previous_file(tmp_path, monkeypatch, where):
    """ENOSPC at any step: DiskFullError (an OSError and a YopoError) naming the file, previous intact."""
    target = tmp_path / "checkpoint.pth"
    target.write_bytes(b"previous checkpoint")

    def enospc(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    if where in ("fsync", "replace"):
        monkeypatch.setattr(yio.os, where, enospc)
    with pytest.raises(DiskFullError) as info:
        with yio.atomic_write(target) as fh:
            fh.write(b"x" * 1000)
            if where == "write":
                enospc()
    monkeypatch.undo()
    err = info.value
    assert isinstance(err, OSError) and isinstance(err, YopoError) and err.errno == errno.ENOSPC
    assert str(target) in str(err) and "disk full" in str(err)
    assert target.read_bytes() == b"previous checkpoint"
    assert _no_temps(tmp_path)


def test_real_write_failure_keeps_previous_checkpoint(tmp_path):
    """A kernel-level write failure (file-size limit: EFBIG, like a full disk) while torch.save writes."""
    target = tmp_path / "checkpoint.pth"
    script = textwrap.dedent(
        f"""
        import resource, signal, sys, torch
        from yopo.io import atomic_write, YopoError
        with atomic_write({str(target)!r}) as fh:
            torch.save({{"w": torch.zeros(10)}}, fh)
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, resource.RLIM_INFINITY))
        try:
            with atomic_write({str(target)!r}) as fh:
                torch.save({{"w": torch.zeros(1_000_000)}}, fh)
        except YopoError as exc:
            print(exc)
            sys.exit(2)
        """
    )
    res = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=120,
                         env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert res.returncode == 2, res.stderr
    assert str(target) in res.stdout and "disk full" in res.stdout
    assert yio.safe_torch_load(target)["w"].shape == (10,)
    assert _no_temps(tmp_path)


_SLOW_WRITER = """
import sys, time
from yopo.io import atomic_write
with atomic_write(sys.argv[1]) as fh:
    for i in range(10_000):
        fh.write(b"y" * 1000); fh.flush()
        if i == 5:
            print("writing", flush=True)
        time.sleep(0.01)
"""


def test_sigkill_mid_write_leaves_previous_and_a_cleanable_temp(tmp_path):
    target = tmp_path / "out.bin"
    target.write_bytes(b"old")
    proc = subprocess.Popen([sys.executable, "-c", _SLOW_WRITER, str(target)], cwd=REPO, stdout=subprocess.PIPE)
    assert proc.stdout.readline().strip() == b"writing"
    # A live writer's temporary is not stale.
    assert yio.clean_stale_temps(tmp_path) == []
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert target.read_bytes() == b"old"
    temps = [p for p in tmp_path.iterdir() if yio.is_temp_name(p.name)]
    assert len(temps) == 1 and temps[0].stat().st_size > 0
    assert yio.clean_stale_temps(tmp_path) == temps
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.bin"]


def test_clean_stale_temps_keeps_own_and_recent_foreign(tmp_path):
    own = tmp_path / f".a.{yio._HOST_TAG}{os.getpid()}.abcdefgh{yio.TEMP_MARKER}"
    foreign_host = "ffffff" if yio._HOST_TAG != "ffffff" else "eeeeee"
    recent = tmp_path / "d" / f".b.{foreign_host}1.abcdefgh{yio.TEMP_MARKER}"
    old = tmp_path / "d" / f".c.png.{foreign_host}1.abcdefgh{yio.TEMP_MARKER}.png"
    normal = tmp_path / "d" / ".hidden"
    for p in (own, recent, old, normal):
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(b"x")
    os.utime(old, (time.time() - 10 * 24 * 3600,) * 2)
    assert yio.clean_stale_temps(tmp_path) == [old]
    assert own.exists() and recent.exists() and normal.exists()
    assert yio.clean_stale_temps(tmp_path / "missing") == []


def test_long_names_fit_the_file_system_limit(tmp_path):
    target = tmp_path / ("n" * 250)
    yio.write_bytes_atomic(target, b"ok")
    assert target.read_bytes() == b"ok"


def test_long_non_ascii_names_fit_the_byte_limit(tmp_path):
    # 80 CJK characters are 240 bytes: a legal name, but the temporary used to cut by characters
    target = tmp_path / ("\u4e2d" * 80 + ".json")
    yio.write_json_atomic(target, {"a": 1})
    assert yio.read_json(target) == {"a": 1} and _no_temps(tmp_path)
    with yio.atomic_path(tmp_path / ("\u00e9" * 120 + ".png")) as tmp:
        assert len(os.fsencode(tmp.name)) <= 255
        tmp.write_bytes(b"x")


def test_atomic_path_for_writers_taking_a_name(tmp_path):
    cv2 = pytest.importorskip("cv2")
    target = tmp_path / "img.png"
    img = (np.arange(64 * 48 * 3) % 251).astype(np.uint8).reshape(48, 64, 3)
    with yio.atomic_path(target) as tmp:
        assert tmp.suffix == ".png" and not tmp.exists()
        assert cv2.imwrite(str(tmp), img)
    assert np.array_equal(cv2.imread(str(target)), img)
    # A writer that fails without raising (cv2 returns False) leaves nothing.
    bad = tmp_path / "bad.png"
    with pytest.raises(DataError, match="bad.png"):
        with yio.atomic_path(bad) as tmp:
            pass
    assert not bad.exists() and _no_temps(tmp_path)


def test_atomic_directory_all_or_nothing(tmp_path):
    out = tmp_path / "prepared"
    with yio.atomic_directory(out) as tmp:
        (tmp / "a.txt").write_text("1")
        assert not out.exists()
    assert (out / "a.txt").read_text() == "1"
    with pytest.raises(KeyError):
        with yio.atomic_directory(out) as tmp:
            (tmp / "b.txt").write_text("2")
            raise KeyError("killed")
    assert sorted(p.name for p in out.iterdir()) == ["a.txt"]
    with yio.atomic_directory(out) as tmp:
        (tmp / "c.txt").write_text("3")
    assert sorted(p.name for p in out.iterdir()) == ["c.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["prepared"]


def test_atomic_directory_puts_the_old_output_back_when_the_new_one_cannot_be_placed(tmp_path, monkeypatch):
    # the old folder is moved aside before the new one is renamed in: if that rename fails (another
    # writer re-created the folder, a signal), the old output must not stay under a temporary name
    out = tmp_path / "index"
    out.mkdir()
    (out / "meta.json").write_text("old, complete")
    real_replace, calls = os.replace, []

    def flaky(src, dst):
        calls.append(dst)
        if len(calls) == 2:  # tmp -> out
            raise OSError(errno.ENOTEMPTY, "Directory not empty")
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", flaky)
    with pytest.raises(OSError, match="not empty"):
        with yio.atomic_directory(out) as tmp:
            (tmp / "meta.json").write_text("new")
    monkeypatch.undo()
    assert (out / "meta.json").read_text() == "old, complete"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["index"]


def test_atomic_directory_leaves_the_process_umask_alone(tmp_path, monkeypatch):
    # reading the umask means setting it: another thread's file made meanwhile gets the wrong mode
    calls = []
    real_umask = os.umask
    monkeypatch.setattr(os, "umask", lambda m: calls.append(m) or real_umask(m))
    with yio.atomic_directory(tmp_path / "out") as tmp:
        (tmp / "a").write_text("1")
    assert calls == []
    assert (tmp_path / "out").stat().st_mode & 0o777 == 0o777 & ~yio._UMASK


def test_copy_file_atomic(tmp_path):
    src = tmp_path / "s.bin"
    src.write_bytes(os.urandom(3 * (1 << 20) + 7))
    yio.copy_file_atomic(src, tmp_path / "d" / "t.bin")
    assert (tmp_path / "d" / "t.bin").read_bytes() == src.read_bytes()
    with pytest.raises(DataError, match="nope"):
        yio.copy_file_atomic(tmp_path / "nope", tmp_path / "t2")


# --------------------------------------------------------------------------- JSON


def test_json_round_trip_with_numpy(tmp_path):
    p = tmp_path / "m.json"
    yio.write_json_atomic(p, {"a": np.float32(0.5), "b": np.arange(3), "c": Path("x")})
    assert yio.read_json(p) == {"a": 0.5, "b": [0, 1, 2], "c": "x"}


def test_json_nan_names_key_and_writes_nothing(tmp_path):
    p = tmp_path / "metrics.json"
    with pytest.raises(DataError) as info:
        yio.write_json_atomic(p, {"mAP": {"iou50": [0.1, float("nan")]}})
    assert "metrics.json" in str(info.value) and "mAP.iou50[1]" in str(info.value)
    with pytest.raises(DataError, match=r"arr\[2\]"):
        yio.write_json_atomic(p, {"arr": np.array([1.0, 2.0, np.inf])})
    with pytest.raises(DataError, match="not JSON serialisable"):
        yio.write_json_atomic(p, {"x": object()})
    assert not p.exists() and _no_temps(tmp_path)


@pytest.mark.parametrize(
    "content, expect",
    [(None, "file not found"), (b"{bad", "not valid JSON"), (b"\xff\xfe\x00", "not UTF-8"), ("dir", "is a folder")],
)
def test_read_json_errors_name_the_file(tmp_path, content, expect):
    p = tmp_path / "x.json"
    if content == "dir":
        p.mkdir()
    elif content is not None:
        p.write_bytes(content)
    with pytest.raises(DataError, match=expect) as info:
        yio.read_json(p)
    assert str(p) in str(info.value)


@pytest.mark.parametrize("text, expect", [
    ('{"score": NaN}', "NaN is not valid JSON"), ('{"t": [1, Infinity]}', "Infinity is not valid JSON"),
    ('{"t": -Infinity}', "-Infinity is not valid JSON"),
    ('{"num_images": 10, "meta": {"num_images": 3}, "num_images": 3}', "duplicate key 'num_images'"),
])
def test_read_json_is_as_strict_as_the_writer(tmp_path, text, expect):
    # write_json_atomic refuses NaN, so reading one back means the file was not ours; a repeated
    # key keeps the last value silently
    p = tmp_path / "metrics.json"
    p.write_text(text)
    with pytest.raises(DataError, match=expect) as info:
        yio.read_json(p)
    assert str(info.value).startswith(f"{p}: ")
    nested = tmp_path / "n.json"
    nested.write_text('{"a": {"b": 1, "c": [{"d": 1}]}, "b": 1}')  # the same key in different objects is fine
    assert yio.read_json(nested) == {"a": {"b": 1, "c": [{"d": 1}]}, "b": 1}


def test_read_json_through_a_file_is_a_data_error(tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("x")
    with pytest.raises(DataError, match="afile/meta.json: cannot read the JSON file"):
        yio.read_json(afile / "meta.json")


# --------------------------------------------------------------------------- checksums


def test_checksum_streams_and_names_mismatch(tmp_path):
    import hashlib

    p = tmp_path / "archive.zip"
    data = os.urandom(2_500_000)
    p.write_bytes(data)
    sha = hashlib.sha256(data).hexdigest()
    md5 = hashlib.md5(data).hexdigest()
    assert yio.file_digest(p, chunk_size=4096) == sha
    assert yio.verify_checksum(p, sha) == sha
    assert yio.verify_checksum(p, "MD5:" + md5.upper()) == md5
    with pytest.raises(DataError) as info:
        yio.verify_checksum(p, "0" * 64)
    msg = str(info.value)
    assert str(p) in msg and "checksum mismatch" in msg and sha in msg
    with pytest.raises(YopoError, match="not a md5"):
        yio.verify_checksum(p, "xyz")
    with pytest.raises(DataError, match="file not found"):
        yio.file_digest(tmp_path / "missing")


def test_checksum_bad_expectations_are_config_errors_not_corrupt_files(tmp_path):
    import hashlib

    p = tmp_path / "archive.zip"
    p.write_bytes(b"data")
    good = hashlib.sha256(b"data").hexdigest()
    # one digit missing in the expected value: a typo to fix, not "delete the file and download again"
    with pytest.raises(yio.ConfigError, match="has 63 hex digits, a sha256 digest has 64"):
        yio.verify_checksum(p, "sha256:" + good[:-1])
    for expected in ("sha3:" + "0" * 64, "blake2:abcd"):
        with pytest.raises(yio.ConfigError, match="unsupported hash algorithm"):
            yio.verify_checksum(p, expected)
    with pytest.raises(DataError, match="is a folder"):
        yio.file_digest(tmp_path)
    assert yio.verify_checksum(p, "sha256:" + good) == good


def test_checksum_memory_does_not_grow_with_file_size(tmp_path):
    p = tmp_path / "big.bin"
    with open(p, "wb") as fh:  # 256 MiB sparse file: instant to make, real to read
        fh.truncate(256 << 20)
    tracemalloc.start()
    yio.file_digest(p)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 8 << 20, f"peak {peak / 2**20:.1f} MiB while hashing 256 MiB"


# --------------------------------------------------------------------------- result pickles


def _nocs_result() -> dict:
    rng = np.random.default_rng(0)
    return {
        "image_path": "data/real/test/scene_1/0000",
        "gt_class_ids": np.array([1, 5], dtype=np.int32),
        "gt_RTs": rng.normal(size=(2, 4, 4)),
        "gt_scales": rng.random((2, 3)).astype(np.float32),
        "gt_handle_visibility": np.array([1, 0], dtype=np.uint8),
        "pred_scores": np.array([0.9, 0.3], dtype=np.float32),
        "pred_bboxes": np.array([[1, 2, 3, 4]], dtype=np.int64),
        "flags": {True, False},
        "names": ("a", "b"),
        "misc": [np.float64(1.5), np.bool_(True), None, 3 + 4j, b"raw", bytearray(b"ba")],
        "rec": np.array([(1, 2.0)], dtype=[("a", "<i4"), ("b", "<f8")]),
        "obj": np.array([np.zeros(2), "s"], dtype=object),
    }


def _equal(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b))
    if isinstance(a, np.ndarray):
        if a.dtype == object:
            return a.shape == b.shape and all(_equal(x, y) for x, y in zip(a.ravel(), b.ravel()))
        return a.dtype == b.dtype and np.array_equal(a, b)
    return a == b and type(a) is type(b)


@pytest.mark.parametrize("protocol", [0, 2, 4, 5])
def test_result_pickles_round_trip(tmp_path, protocol):
    obj = _nocs_result()
    p = tmp_path / "results.pkl"
    p.write_bytes(pickle.dumps(obj, protocol=protocol))
    assert _equal(yio.safe_load_pickle(p), obj)


def test_numpy1_style_pickle_loads(tmp_path):
    """Pickles written by numpy 1.x name numpy.core.multiarray (Python 2 / protocol 2 style)."""
    arr = np.arange(6, dtype=np.float64).reshape(2, 3)
    raw = pickle.dumps({"a": arr, "s": np.float32(2)}, protocol=2).replace(b"numpy._core", b"numpy.core")
    assert b"numpy.core.multiarray" in raw
    p = tmp_path / "old.pkl"
    p.write_bytes(raw)
    out = yio.safe_load_pickle(p)
    assert np.array_equal(out["a"], arr) and out["s"] == np.float32(2)


def test_pickle_refusals_name_file_and_global(tmp_path):
    cases = {
        # bytearray(<huge int>) would allocate memory without bound
        "bytearray_int": b"\x80\x02c__builtin__\nbytearray\nJ\x00\xca\x9a;\x85R.".replace(b"__builtin__", b"builtins"),
        # _codecs.encode with a codec other than latin-1
        "codec": b"\x80\x02c_codecs\nencode\nX\x01\x00\x00\x00aX\x04\x00\x00\x00zlib\x86R.",
    }
    for name, raw in cases.items():
        p = tmp_path / f"{name}.pkl"
        p.write_bytes(raw)
        with pytest.raises(DataError) as info:
            yio.safe_load_pickle(p)
        assert str(p) in str(info.value)
    p = tmp_path / "persistent.pkl"
    p.write_bytes(b"\x80\x02X\x03\x00\x00\x00pidQ.")
    with pytest.raises(UnsafeFileError, match="persistent reference"):
        yio.safe_load_pickle(p)


@pytest.mark.parametrize("protocol", [0, 2])
def test_empty_arrays_of_old_protocols_load(tmp_path, protocol):
    # protocols 0-2 write an empty array's data as bytes(): an image without predictions
    obj = {"pred_scores": np.zeros(0, np.float32), "pred_RTs": np.zeros((0, 4, 4))}
    p = tmp_path / "r.pkl"
    p.write_bytes(pickle.dumps(obj, protocol=protocol))
    assert b"bytes" in p.read_bytes()
    assert _equal(yio.safe_load_pickle(p), obj)
    p.write_bytes(b"\x80\x02c__builtin__\nbytes\nJ\x00\xca\x9a;\x85R.")  # bytes(10**9)
    with pytest.raises(DataError, match=r"bytes\(<int>\) is not allowed"):
        yio.safe_load_pickle(p)


@pytest.mark.parametrize("content, expect", [(None, "file not found"), (b"", "not a readable pickle"),
                                             (b"\x80\x04\x95garbage", "not a readable pickle")])
def test_pickle_missing_or_truncated(tmp_path, content, expect):
    p = tmp_path / "r.pkl"
    if content is not None:
        p.write_bytes(content)
    with pytest.raises(DataError, match=expect) as info:
        yio.safe_load_pickle(p)
    assert str(p) in str(info.value)


def test_truncated_result_pickle(tmp_path):
    raw = pickle.dumps(_nocs_result(), protocol=4)
    p = tmp_path / "r.pkl"
    p.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(DataError, match="not a readable pickle"):
        yio.safe_load_pickle(p)


# --------------------------------------------------------------------------- checkpoints


def test_checkpoint_with_namespace_loads(tmp_path):
    import torch

    p = tmp_path / "checkpoint0011_4scale.pth"
    ckpt = {"model": {"w": torch.arange(4.0)}, "epoch": 11, "args": argparse.Namespace(lr=1e-4, backbone="resnet50")}
    torch.save(ckpt, p)
    out = yio.safe_torch_load(p)
    assert torch.equal(out["model"]["w"], ckpt["model"]["w"]) and out["args"].backbone == "resnet50"


@pytest.mark.parametrize("content, expect", [(None, "checkpoint not found"), (b"not a checkpoint", "not a readable checkpoint"),
                                             ("half", "not a readable checkpoint")])
def test_checkpoint_missing_or_corrupt(tmp_path, content, expect):
    import torch

    p = tmp_path / "c.pth"
    if content == "half":
        torch.save({"w": torch.zeros(100)}, p)
        p.write_bytes(p.read_bytes()[:300])
    elif content is not None:
        p.write_bytes(content)
    with pytest.raises(DataError, match=expect) as info:
        yio.safe_torch_load(p)
    assert str(p) in str(info.value) and "\n" not in str(info.value)


def test_make_temp_dir_is_cleaned_when_its_owner_died(tmp_path):
    d = yio.make_temp_dir(tmp_path, "extract.camera_train.zip")
    assert d.is_dir() and yio.is_temp_name(d.name)
    (d / "x").write_text("partial")
    assert yio.clean_stale_temps(tmp_path) == []  # its owner (this process) is alive
    dead = subprocess.run([sys.executable, "-c", "import sys; from yopo.io import make_temp_dir; "
                           "print(make_temp_dir(sys.argv[1], 'stage'))", str(tmp_path / "sub")],
                          cwd=REPO, capture_output=True, text=True, check=True).stdout.strip()
    (Path(dead) / "f").write_text("x")
    assert yio.clean_stale_temps(tmp_path, recursive=False) == []  # it is one level down
    assert yio.clean_stale_temps(tmp_path) == [Path(dead)] and not Path(dead).exists()


def test_atomic_write_without_fsync_is_still_atomic(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(yio.os, "fsync", lambda fd: calls.append(fd))
    target = tmp_path / "member.png"
    target.write_bytes(b"old")
    with pytest.raises(OSError):
        with yio.atomic_write(target, fsync=False) as fh:
            fh.write(b"half")
            raise OSError(errno.EIO, "read error in the archive")
    assert target.read_bytes() == b"old"
    with yio.atomic_write(target, fsync=False) as fh:
        fh.write(b"new")
    assert target.read_bytes() == b"new" and calls == [] and _no_temps(tmp_path)
    yio.sync_filesystem(tmp_path)


def test_iter_files_skips_temporaries(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "x.json").write_text("{}")
    (tmp_path / "a" / f".x.json.{yio._HOST_TAG}1.abcdefgh{yio.TEMP_MARKER}").write_text("{")
    assert list(yio.iter_files(tmp_path)) == [tmp_path / "a" / "x.json"]


def test_expand_paths_keeps_files_filters_folders_and_names_bad_paths(tmp_path):
    from yopo.io import expand_paths

    (tmp_path / "sub").mkdir()
    for name in ("b.npz", "a.npz", "skip.txt", "sub/c.npz", f".d.npz.{yio._HOST_TAG}1.abcdefgh{yio.TEMP_MARKER}.npz"):
        (tmp_path / name).write_bytes(b"")
    keep = lambda q: q.suffix == ".npz"  # noqa: E731
    flat = expand_paths([tmp_path], keep, recursive=False, empty="none", missing="gone")
    assert [q.name for q in flat] == ["a.npz", "b.npz"]
    deep = expand_paths([tmp_path, tmp_path / "skip.txt"], keep, recursive=True, empty="none", missing="gone")
    assert [q.relative_to(tmp_path).as_posix() for q in deep] == ["a.npz", "b.npz", "sub/c.npz", "skip.txt"]
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match=r"empty: holds nothing"):
        expand_paths([tmp_path / "empty"], keep, recursive=True, empty="holds nothing", missing="gone")
    with pytest.raises(DataError, match=r"nope: gone"):
        expand_paths([tmp_path / "nope"], keep, recursive=False, empty="none", missing="gone")
