"""Archive extraction is safe (issue 9, item 2) and streams (item 5).

Crafted zip and tar archives with absolute paths, ``..``, links leading outside
(directly or through chains of links), hard links, device files and FIFOs must be
refused with :class:`UnsafeFileError` naming the archive and the member, *before
anything is written* (the destination is not even created), and nothing may
appear outside the destination. Corrupt archives fail with :class:`DataError`
and leave nothing behind.
"""

from __future__ import annotations

import io
import os
import shutil
import stat
import tarfile
import tracemalloc
import zipfile
from pathlib import Path

import pytest

from yopo import io as yio
from yopo.io import DataError, DiskFullError, UnsafeFileError, list_archive, safe_extract

# --------------------------------------------------------------------------- builders


def _tar(path: Path, members: list[tuple], mode: str = "w") -> Path:
    """members: (name, kind, payload) with kind in file/dir/sym/hard/chr/blk/fifo."""
    with tarfile.open(path, mode) as tf:
        for name, kind, payload in members:
            info = tarfile.TarInfo(name)
            data = None
            if kind == "file":
                data = payload if isinstance(payload, bytes) else b"data"
                info.size = len(data)
                info.mode = 0o644
            elif kind == "exec":
                data = b"#!/bin/sh\n"
                info.size = len(data)
                info.mode = 0o6777  # setuid, setgid, world-writable: must be stripped
            elif kind == "dir":
                info.type = tarfile.DIRTYPE
                info.mode = 0o777
            elif kind == "sym":
                info.type, info.linkname = tarfile.SYMTYPE, payload
            elif kind == "hard":
                info.type, info.linkname = tarfile.LNKTYPE, payload
            elif kind in ("chr", "blk"):
                info.type = tarfile.CHRTYPE if kind == "chr" else tarfile.BLKTYPE
                info.devmajor, info.devminor = 1, 3
            elif kind == "fifo":
                info.type = tarfile.FIFOTYPE
            tf.addfile(info, io.BytesIO(data) if data is not None else None)
    return path


def _zip(path: Path, members: list[tuple]) -> Path:
    """members: (name, kind, payload) with kind in file/dir/sym/chr/fifo (Unix mode bits)."""
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, kind, payload in members:
            info = zipfile.ZipInfo(name)
            info.create_system = 3
            data = b""
            if kind == "file":
                info.external_attr = (stat.S_IFREG | 0o644) << 16
                data = payload if isinstance(payload, bytes) else b"data"
            elif kind == "dir":
                info.external_attr = (stat.S_IFDIR | 0o755) << 16 | 0x10
            elif kind == "sym":
                info.external_attr = (stat.S_IFLNK | 0o777) << 16
                data = payload.encode()
            elif kind == "chr":
                info.external_attr = (stat.S_IFCHR | 0o644) << 16
            elif kind == "fifo":
                info.external_attr = (stat.S_IFIFO | 0o644) << 16
            zf.writestr(info, data)
    return path


# name of case -> (format, members, the member the error must name)
UNSAFE = {
    "tar_absolute": ("tar", [("ok.txt", "file", None), ("/tmp/yopo_evil_abs", "file", None)], "/tmp/yopo_evil_abs"),
    "tar_dotdot": ("tar", [("ok.txt", "file", None), ("a/../../evil", "file", None)], "a/../../evil"),
    "tar_symlink_absolute": ("tar", [("link", "sym", "/etc")], "link"),
    "tar_symlink_outside": ("tar", [("d/link", "sym", "../../outside")], "d/link"),
    "tar_symlink_then_write_through": ("tar", [("d/link", "sym", "sub"), ("d/link/f.txt", "file", None)], "d/link/f.txt"),
    "tar_symlink_chain": ("tar", [("d/l1", "sym", ".."), ("d/l2", "sym", "l1/.."), ("d/l2/evil", "file", None)], "d/l2"),
    "tar_symlink_chain_only": ("tar", [("d/l1", "sym", ".."), ("d/l2", "sym", "l1/..")], "d/l2"),
    "tar_hardlink_outside": ("tar", [("h", "hard", "../outside.txt")], "h"),
    "tar_hardlink_absolute": ("tar", [("h", "hard", "/etc/passwd")], "h"),
    "tar_hardlink_not_in_archive": ("tar", [("h", "hard", "secret.txt")], "h"),
    "tar_char_device": ("tar", [("ok.txt", "file", None), ("dev/null", "chr", None)], "dev/null"),
    "tar_block_device": ("tar", [("sda", "blk", None)], "sda"),
    "tar_fifo": ("tar", [("pipe", "fifo", None)], "pipe"),
    "tar_replace_dest": ("tar", [(".", "file", None)], "."),
    "zip_absolute": ("zip", [("ok.txt", "file", None), ("/tmp/yopo_evil_abs", "file", None)], "/tmp/yopo_evil_abs"),
    "zip_dotdot": ("zip", [("ok.txt", "file", None), ("../evil", "file", None)], "../evil"),
    "zip_backslash_dotdot": ("zip", [("..\\..\\evil", "file", None)], "evil"),
    "zip_windows_drive": ("zip", [("C:/evil", "file", None)], "C:/evil"),
    "zip_symlink_outside": ("zip", [("link", "sym", "../../etc")], "link"),
    "zip_symlink_absolute": ("zip", [("link", "sym", "/etc/passwd")], "link"),
    "zip_symlink_then_write_through": ("zip", [("link", "sym", "sub"), ("link/x", "file", None)], "link/x"),
    "zip_char_device": ("zip", [("dev", "chr", None)], "dev"),
    "zip_fifo": ("zip", [("pipe", "fifo", None)], "pipe"),
}


def _build(tmp: Path, name: str, fmt: str, members: list[tuple]) -> Path:
    return _tar(tmp / f"{name}.tar", members) if fmt == "tar" else _zip(tmp / f"{name}.zip", members)


@pytest.mark.parametrize("case", sorted(UNSAFE))
def test_unsafe_members_refused_before_anything_is_written(tmp_path, case):
    fmt, members, named = UNSAFE[case]
    archive = _build(tmp_path, case, fmt, members)
    dest = tmp_path / "out" / "dataset"
    before = set(tmp_path.rglob("*"))
    with pytest.raises(UnsafeFileError) as info:
        safe_extract(archive, dest)
    msg = str(info.value)
    assert str(archive) in msg and named in msg, msg
    assert not dest.exists() and not (tmp_path / "out").exists(), "nothing may be written, not even the folder"
    assert set(tmp_path.rglob("*")) == before
    assert not Path("/tmp/yopo_evil_abs").exists()
    with pytest.raises(UnsafeFileError):
        list_archive(archive)


def test_existing_link_in_destination_is_not_followed_outside(tmp_path):
    outside = tmp_path / "outside"
    outside.mkdir()
    dest = tmp_path / "dest"
    dest.mkdir()
    (dest / "data").symlink_to(outside)
    archive = _tar(tmp_path / "a.tar", [("data/x.txt", "file", None)])
    with pytest.raises(UnsafeFileError, match="data/x.txt"):
        safe_extract(archive, dest)
    assert list(outside.iterdir()) == []


def test_safe_archive_extracts_links_and_modes(tmp_path):
    archive = _tar(tmp_path / "ok.tar.gz", [
        ("top/", "dir", None),
        ("top/a.txt", "file", b"A" * 10),
        ("top/sub/b.bin", "file", b"\x00\x01"),
        ("top/run.sh", "exec", None),
        ("top/link_to_a", "sym", "a.txt"),
        ("top/sub/up", "sym", "../a.txt"),
        ("top/hard_b", "hard", "top/sub/b.bin"),
    ], mode="w:gz")
    dest = tmp_path / "dest"
    written = safe_extract(archive, dest)
    assert [p.relative_to(dest).as_posix() for p in written] == [
        "top/a.txt", "top/sub/b.bin", "top/run.sh", "top/link_to_a", "top/sub/up", "top/hard_b"]
    assert (dest / "top/link_to_a").is_symlink() and (dest / "top/link_to_a").read_bytes() == b"A" * 10
    assert os.readlink(dest / "top/sub/up") == "../a.txt"
    assert (dest / "top/hard_b").read_bytes() == b"\x00\x01"
    mode = stat.S_IMODE((dest / "top/run.sh").stat().st_mode)
    assert mode == 0o755, oct(mode)  # no setuid/setgid, no group/other write (filter='data')
    assert yio.TEMP_MARKER not in "".join(p.name for p in dest.rglob("*"))
    # Extracting again over the previous extraction works and gives the same tree.
    assert safe_extract(archive, dest) == written


def test_zip_symlink_inside_is_created(tmp_path):
    archive = _zip(tmp_path / "ok.zip", [("d/", "dir", None), ("d/a.txt", "file", b"hi"), ("d/l", "sym", "a.txt")])
    safe_extract(archive, tmp_path / "dest")
    assert (tmp_path / "dest/d/l").is_symlink() and (tmp_path / "dest/d/l").read_text() == "hi"


# --------------------------------------------------------------------------- corrupt archives


def test_crc_mismatch_midway_leaves_nothing(tmp_path):
    archive = tmp_path / "bad.zip"
    with zipfile.ZipFile(archive, "w", zipfile.ZIP_STORED) as zf:
        zf.writestr("a/first.txt", b"first file is fine")
        zf.writestr("a/second.txt", b"SECOND-FILE-PAYLOAD")
    raw = archive.read_bytes()
    archive.write_bytes(raw.replace(b"SECOND-FILE-PAYLOAD", b"SECOND-FILE-PAYLOAX"))
    dest = tmp_path / "dest"
    with pytest.raises(DataError) as info:
        safe_extract(archive, dest)
    assert str(archive) in str(info.value) and "corrupt" in str(info.value)
    assert not dest.exists(), "files extracted before the corrupt member must be removed again"


@pytest.mark.parametrize("fmt", ["tar.gz", "zip"])
def test_truncated_archive(tmp_path, fmt):
    members = [(f"f{i}.bin", "file", os.urandom(50_000)) for i in range(4)]
    src = _tar(tmp_path / "a.tar.gz", members, mode="w:gz") if fmt == "tar.gz" else _zip(tmp_path / "a.zip", members)
    cut = tmp_path / f"cut.{fmt}"
    cut.write_bytes(src.read_bytes()[: src.stat().st_size * 2 // 3])
    dest = tmp_path / "dest"
    with pytest.raises(DataError) as info:
        safe_extract(cut, dest)
    assert str(cut) in str(info.value)
    assert not dest.exists()


@pytest.mark.parametrize("content, expect", [(None, "not found"), (b"just some text", "not a zip or tar"), (b"", "not a zip or tar")])
def test_not_an_archive(tmp_path, content, expect):
    p = tmp_path / "x.zip"
    if content is not None:
        p.write_bytes(content)
    with pytest.raises(DataError, match=expect) as info:
        safe_extract(p, tmp_path / "dest")
    assert str(p) in str(info.value) and not (tmp_path / "dest").exists()


def test_archive_larger_than_free_space_refused_up_front(tmp_path, monkeypatch):
    archive = _zip(tmp_path / "a.zip", [("big.bin", "file", b"\x00" * 100_000)])
    monkeypatch.setattr(yio.shutil, "disk_usage", lambda p: shutil._ntuple_diskusage(10**6, 10**6 - 1000, 1000))
    with pytest.raises(DiskFullError, match="only 0.00 GB are free"):
        safe_extract(archive, tmp_path / "dest")
    assert not (tmp_path / "dest").exists()


def test_disk_full_during_extraction_leaves_nothing(tmp_path):
    """A real write failure midway (file-size limit: EFBIG, as a full disk): nothing is left behind."""
    import subprocess
    import sys

    archive = _zip(tmp_path / "a.zip", [("d/a.bin", "file", b"1" * 10_000), ("d/b.bin", "file", os.urandom(300_000))])
    dest = tmp_path / "dest"
    code = (
        "import resource, signal, sys\n"
        "from yopo.io import safe_extract, DiskFullError\n"
        "signal.signal(signal.SIGXFSZ, signal.SIG_IGN)\n"
        "resource.setrlimit(resource.RLIMIT_FSIZE, (100_000, resource.RLIM_INFINITY))\n"
        "try:\n    safe_extract(sys.argv[1], sys.argv[2])\n"
        "except DiskFullError as e:\n    print(e); sys.exit(2)\n"
    )
    res = subprocess.run([sys.executable, "-c", code, str(archive), str(dest)], capture_output=True, text=True,
                         timeout=120, cwd=Path(__file__).resolve().parents[2])
    assert res.returncode == 2, res.stderr
    assert "disk full" in res.stdout
    assert not dest.exists()


# --------------------------------------------------------------------------- streaming


@pytest.mark.parametrize("fmt", ["zip", "tar.gz"])
def test_extraction_streams_in_constant_memory(tmp_path, fmt):
    """A 96 MiB member is extracted with a few MiB of Python memory: nothing is loaded whole."""
    big = tmp_path / "zeros.bin"
    with open(big, "wb") as fh:
        fh.truncate(96 << 20)
    archive = tmp_path / f"big.{fmt}"
    if fmt == "zip":
        with zipfile.ZipFile(archive, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
            zf.write(big, "data/zeros.bin")
    else:
        with tarfile.open(archive, "w:gz", compresslevel=1) as tf:
            tf.add(big, "data/zeros.bin")
    big.unlink()
    tracemalloc.start()
    safe_extract(archive, tmp_path / "dest")
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert (tmp_path / "dest/data/zeros.bin").stat().st_size == 96 << 20
    assert peak < 16 << 20, f"peak {peak / 2**20:.1f} MiB while extracting 96 MiB"


@pytest.mark.parametrize("fmt", ["tar", "zip"])
def test_member_over_an_existing_link_leading_outside_is_refused(tmp_path, fmt):
    outside = tmp_path / "outside.txt"
    outside.write_text("keep me")
    dest = tmp_path / "dest"
    dest.mkdir()
    (dest / "a.txt").symlink_to(outside)
    with pytest.raises(UnsafeFileError, match="a.txt"):
        safe_extract(_build(tmp_path, "a", fmt, [("a.txt", "file", b"new")]), dest)
    assert outside.read_text() == "keep me" and (dest / "a.txt").is_symlink()
    # A link that stays inside is simply replaced by the member.
    (dest / "a.txt").unlink()
    (dest / "b.txt").write_text("b")
    (dest / "a.txt").symlink_to("b.txt")
    safe_extract(_build(tmp_path, "a2", fmt, [("a.txt", "file", b"new")]), dest)
    assert not (dest / "a.txt").is_symlink() and (dest / "a.txt").read_bytes() == b"new"
    assert (dest / "b.txt").read_text() == "b"


def test_many_members_metadata_check_is_fast(tmp_path):
    """20k members: the safety checks resolve each folder once, not each member."""
    import time

    archive = tmp_path / "many.zip"
    with zipfile.ZipFile(archive, "w", zipfile.ZIP_STORED) as zf:
        for i in range(20_000):
            zf.writestr(f"d{i % 20}/{i:05d}.txt", b"")
    t0 = time.perf_counter()
    names = list_archive(archive)
    assert len(names) == 20_000
    assert time.perf_counter() - t0 < 20  # generous: shared CPUs
