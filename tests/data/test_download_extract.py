"""Extraction of dataset archives: links, subdir, errors, stale files of an earlier version; the CLI's extract."""

from __future__ import annotations

import argparse
import io
import json
import os
import tarfile
import zipfile

import pytest

from yopo.commands import download as download_cmd
from yopo.data.download import extract
from yopo.io import DataError, UnsafeFileError


def _tar(path, members):
    """A tar of (name, kind, data): kind file (data bytes), dir, or symlink (data = link target)."""
    with tarfile.open(path, "w") as tf:
        for name, kind, data in members:
            ti = tarfile.TarInfo(name)
            if kind == "file":
                ti.size = len(data)
                tf.addfile(ti, io.BytesIO(data))
            elif kind == "dir":
                ti.type, ti.mode = tarfile.DIRTYPE, 0o755
                tf.addfile(ti)
            else:
                ti.type, ti.linkname = tarfile.SYMTYPE, data
                tf.addfile(ti)
    return path


def _zip(path, members: dict[str, bytes]):
    with zipfile.ZipFile(path, "w") as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return path


def test_an_archive_with_a_folder_link_extracts_twice(tmp_path):
    # re-extraction (a new archive version, a rerun) used to call rmtree on the existing link
    a = _tar(tmp_path / "a.tar", [("train/", "dir", None), ("train/00000/", "dir", None),
                                  ("train/00000/0000_meta.txt", "file", b"1 1 x\n"), ("train/latest", "symlink", "00000")])
    for _ in range(2):
        extract(a, tmp_path / "d", "CAMERA/train", strip=True)
    link = tmp_path / "d/CAMERA/train/latest"
    assert link.is_symlink() and os.readlink(link) == "00000" and (link / "0000_meta.txt").is_file()


@pytest.mark.parametrize("subdir", ["", "CAMERA/train"])
def test_a_link_leaving_the_stripped_top_folder_is_refused(tmp_path, subdir):
    # top/up -> .. stays inside the staging folder, but after the strip it points above the target
    b = _tar(tmp_path / "b.tar", [("top/", "dir", None), ("top/f.txt", "file", b"x"), ("top/up", "symlink", "..")])
    dest = tmp_path / "root" / "data_group"
    with pytest.raises(UnsafeFileError, match=r"b.tar: link 'top/up' -> '..' points outside the top folder 'top'"):
        extract(b, dest, subdir, strip=True, marker=tmp_path / "m.json")
    assert not (tmp_path / "m.json").exists()
    assert list(dest.rglob("*")) == []  # refused before anything is moved into place
    # kept as it is (no strip), the same link stays inside the target
    extract(b, dest, subdir, strip=False)
    assert (dest / subdir / "top/up").resolve() == (dest / subdir).resolve()


def test_an_existing_link_in_the_destination_is_replaced_not_written_through(tmp_path):
    # a link to outside the target, e.g. planted by an older extraction; an archive with a folder
    # of that name must not write through it
    dest = tmp_path / "root" / "data_group"
    dest.mkdir(parents=True)
    os.symlink("..", dest / "up")
    c = _zip(tmp_path / "two.zip", {"top/up/PWNED.txt": b"outside?"})
    extract(c, dest, "", strip=True)
    assert not (tmp_path / "root" / "PWNED.txt").exists()
    assert not (dest / "up").is_symlink() and (dest / "up" / "PWNED.txt").read_bytes() == b"outside?"
    # a file replacing a link to a folder: the link goes, the folder it pointed to stays
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "elsewhere" / "keep.txt").write_text("k")
    os.symlink(tmp_path / "elsewhere", dest / "f")
    extract(_zip(tmp_path / "three.zip", {"top/f": b"file"}), dest, "", strip=True)
    assert (dest / "f").read_bytes() == b"file" and (tmp_path / "elsewhere" / "keep.txt").is_file()


@pytest.mark.parametrize("subdir", ["/abs/path", "../sibling", "CAMERA/../../x"])
def test_a_subdir_outside_the_destination_is_refused(tmp_path, subdir):
    z = _zip(tmp_path / "a.zip", {"top/a.txt": b"x"})
    with pytest.raises(DataError, match=rf"a.zip: subdir {subdir!r} must be a relative folder inside"):
        extract(z, tmp_path / "d", subdir)
    assert not (tmp_path / "d").exists() and not (tmp_path / "x").exists() and not (tmp_path / "sibling").exists()


def test_an_os_error_while_moving_into_place_names_the_archive(tmp_path):
    dest = tmp_path / "d"
    dest.mkdir()
    (dest / "CAMERA").write_text("a file where a folder must go")
    z = _zip(tmp_path / "camera_train.zip", {"train/00000/0000_meta.txt": b"x"})
    with pytest.raises(DataError, match=r"camera_train.zip: extraction into .*CAMERA/train failed"):
        extract(z, dest, "CAMERA/train", marker=tmp_path / "m.json")
    assert not (tmp_path / "m.json").exists()


def test_re_extraction_removes_the_files_of_the_previous_version_only(tmp_path):
    dest = tmp_path / "nocs"
    marker = dest / ".extracted" / "real_test.zip.json"
    v1 = _zip(tmp_path / "v1.zip", {"test/scene_1/0000_color.png": b"a", "test/scene_1/0001_color.png": b"b",
                                    "test/scene_2/0000_color.png": b"c"})
    extract(v1, dest, "Real/test", marker=marker)
    listing = json.loads((dest / ".extracted" / "real_test.zip.files.json").read_text())
    assert sorted(listing["files"]) == ["Real/test/scene_1/0000_color.png", "Real/test/scene_1/0001_color.png",
                                        "Real/test/scene_2/0000_color.png"]
    assert json.loads(marker.read_text())["file_list"].endswith("real_test.zip.files.json")
    # files of another archive sharing the folder, one of them also listed by its own listing
    other = _zip(tmp_path / "other.zip", {"test/scene_1/extra.txt": b"e", "test/scene_2/0000_color.png": b"c"})
    extract(other, dest, "Real/test", marker=dest / ".extracted" / "other.zip.json")
    (dest / "Real/test/scene_1/by_hand.txt").write_text("placed by hand")
    marker.unlink()  # Snakemake deletes a job's output (the marker) before re-running it
    v2 = _zip(tmp_path / "v2.zip", {"test/scene_1/0000_color.png": b"a2"})
    info = extract(v2, dest, "Real/test", marker=marker)
    on_disk = sorted(p.relative_to(dest / "Real/test").as_posix() for p in (dest / "Real/test").rglob("*") if p.is_file())
    assert on_disk == ["scene_1/0000_color.png", "scene_1/by_hand.txt", "scene_1/extra.txt", "scene_2/0000_color.png"]
    assert info["removed_stale"] == 1 and (dest / "Real/test/scene_1/0000_color.png").read_bytes() == b"a2"
    # a folder left empty goes with its files
    v3 = _zip(tmp_path / "v3.zip", {"test/scene_3/0000_color.png": b"d"})
    extract(v3, dest, "Real/test", marker=marker)
    assert not (dest / "Real/test/scene_1/0000_color.png").exists() and (dest / "Real/test/scene_3").is_dir()
    assert (dest / "Real/test/scene_1/extra.txt").is_file()


def test_the_cli_extracts_an_archive_placed_by_hand_without_url(tmp_path):
    # HouseCat6D archives have url: null in sources.yaml; extraction needs none
    sources = tmp_path / "sources.yaml"
    sources.write_text("housecat6d:\n  archives:\n    test_scene1.zip: {url: null, sha256: null, dest: test_scene1, "
                       "strip: true}\n")
    z = _zip(tmp_path / "test_scene1.zip", {"test_scene1/rgb/000000.png": b"p"})
    parser = argparse.ArgumentParser()
    download_cmd.add_arguments(parser)
    marker = tmp_path / "hc/.extracted/test_scene1.zip.json"
    args = parser.parse_args(["--sources", str(sources), "--dataset", "housecat6d", "--archive", "test_scene1.zip",
                              "--extract", str(z), "--dest", str(tmp_path / "hc"), "--marker", str(marker)])
    assert download_cmd.run(args) == 0
    assert (tmp_path / "hc/test_scene1/rgb/000000.png").read_bytes() == b"p" and marker.is_file()
    # a download of it still names the file to place by hand
    args = parser.parse_args(["--sources", str(sources), "--dataset", "housecat6d", "--archive", "test_scene1.zip",
                              "--out", str(tmp_path / "raw/test_scene1.zip")])
    with pytest.raises(DataError, match=r"has no URL; .* place it at data/raw/housecat6d/test_scene1.zip"):
        download_cmd.run(args)
