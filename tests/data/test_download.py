"""Downloads against a local HTTP server on 127.0.0.1: resume, checksum, atomicity; safe extraction."""

from __future__ import annotations

import argparse
import hashlib
import http.server
import json
import os
import threading
import zipfile

import pytest

from archive_fixture import zip_bytes
from yopo.commands import download as download_cmd
from yopo.data.download import archive_entry, extract, fetch, sha256_file
from yopo.io import DataError, UnsafeFileError


# a real zip (downloads of *.zip must carry the zip signature), ~3 MB of incompressible bytes
PAYLOAD = zip_bytes({"a/blob.bin": os.urandom(3 * (1 << 20) + 12345)})
SHA = hashlib.sha256(PAYLOAD).hexdigest()


class _Handler(http.server.BaseHTTPRequestHandler):
    state: dict = {}

    def log_message(self, *a):  # quiet
        pass

    def do_GET(self):  # noqa: N802
        st = self.state
        if self.path != "/a.zip":
            self.send_error(404)
            return
        st["requests"].append(self.headers.get("Range"))
        st.setdefault("if_range", []).append(self.headers.get("If-Range"))
        if st.get("fail", 0) > 0:  # a transient server error
            st["fail"] -= 1
            self.send_error(st.get("fail_code", 503))
            return
        data = st["payload"]
        start = 0
        rng = self.headers.get("Range")
        if_range = self.headers.get("If-Range")
        # RFC 9110: a Range with an If-Range that no longer matches gets the whole file (200)
        if rng and not st.get("ignore_range") and (if_range is None or if_range == st.get("etag")):
            start = int(rng.split("=")[1].split("-")[0])
            if start >= len(data):  # RFC 9110: nothing left at that offset
                self.send_response(416)
                self.send_header("Content-Range", f"bytes */{len(data)}")
                self.send_header("Content-Length", "0")
                self.end_headers()
                return
            self.send_response(206)
            self.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
        else:
            self.send_response(200)
        body = data[start:]
        if st.get("corrupt", 0) > 0:
            st["corrupt"] -= 1
            body = bytes([body[0] ^ 0xFF]) + body[1:]
        self.send_header("Content-Length", str(len(body)))
        for header, key in (("ETag", "etag"), ("Content-Type", "ctype")):
            if st.get(key):
                self.send_header(header, st[key])
        self.end_headers()
        if st.get("truncate", 0) > 0:
            st["truncate"] -= 1
            self.wfile.write(body[: len(body) // 3])
            self.wfile.flush()
            self.close_connection = True
            return
        self.wfile.write(body)


@pytest.fixture
def server():
    state = {"payload": PAYLOAD, "requests": []}
    handler = type("H", (_Handler,), {"state": state})
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    th = threading.Thread(target=httpd.serve_forever, daemon=True)
    th.start()
    yield f"http://127.0.0.1:{httpd.server_address[1]}/a.zip", state
    httpd.shutdown()
    httpd.server_close()


def test_plain_download_verified(server, tmp_path):
    url, st = server
    out = fetch(url, tmp_path / "a.zip", SHA, progress=False, log=lambda m: None, backoff=0)
    assert out.read_bytes() == PAYLOAD and not (tmp_path / "a.zip.part").exists()
    fetch(url, out, SHA, progress=False, log=lambda m: None, backoff=0)  # present and verified: no new request
    assert st["requests"] == [None]


def test_resume_after_truncation(server, tmp_path):
    url, st = server
    st["truncate"] = 2
    out = fetch(url, tmp_path / "a.zip", SHA, progress=False, log=lambda m: None, backoff=0, retries=3)
    assert sha256_file(out) == SHA
    assert st["requests"][0] is None and all(r and r.startswith("bytes=") for r in st["requests"][1:])
    assert len(st["requests"]) == 3


def test_a_complete_part_is_kept_on_416_and_a_longer_one_restarts(server, tmp_path):
    # a download killed after its last byte but before the rename: the server answers the Range
    # request with 416 "bytes */TOTAL"; the part is complete, so nothing is fetched again
    url, st = server
    (tmp_path / "a.zip.part").write_bytes(PAYLOAD)
    out = fetch(url, tmp_path / "a.zip", SHA, progress=False, log=lambda m: None, backoff=0)
    assert out.read_bytes() == PAYLOAD and st["requests"] == [f"bytes={len(PAYLOAD)}-"]
    # a part longer than the remote file is not a prefix of it: fetched again from the start
    st["requests"].clear()
    out.unlink()
    (tmp_path / "a.zip.part").write_bytes(PAYLOAD + b"junk")
    out = fetch(url, tmp_path / "a.zip", SHA, progress=False, log=lambda m: None, backoff=0)
    assert out.read_bytes() == PAYLOAD and st["requests"] == [f"bytes={len(PAYLOAD) + 4}-", None]


def test_resume_when_server_ignores_range(server, tmp_path):
    url, st = server
    st["truncate"], st["ignore_range"] = 1, True
    out = fetch(url, tmp_path / "a.zip", SHA, progress=False, log=lambda m: None, backoff=0)
    assert out.read_bytes() == PAYLOAD


def test_corrupted_transfer_refetched(server, tmp_path):
    url, st = server
    st["corrupt"] = 1
    out = fetch(url, tmp_path / "a.zip", SHA, progress=False, log=lambda m: None, backoff=0)
    assert out.read_bytes() == PAYLOAD and len(st["requests"]) == 2


def test_persistent_mismatch_is_a_clear_error_and_keeps_nothing(server, tmp_path):
    url, _ = server
    with pytest.raises(DataError, match=r"SHA-256 mismatch after a fresh download \(expected 0{64}, got " + SHA):
        fetch(url, tmp_path / "a.zip", "0" * 64, progress=False, log=lambda m: None, backoff=0)
    assert list(tmp_path.iterdir()) == []


def test_existing_corrupt_file_is_replaced(server, tmp_path):
    url, _ = server
    (tmp_path / "a.zip").write_bytes(PAYLOAD[:1000])
    fetch(url, tmp_path / "a.zip", SHA, progress=False, log=lambda m: None, backoff=0)
    assert (tmp_path / "a.zip").read_bytes() == PAYLOAD


def test_give_up_after_retries(server, tmp_path):
    url, st = server
    st["truncate"] = 10
    with pytest.raises(DataError, match=r"download failed after 1 retries"):
        fetch(url, tmp_path / "a.zip", SHA, progress=False, log=lambda m: None, backoff=0, retries=1)
    assert not (tmp_path / "a.zip").exists() and (tmp_path / "a.zip.part").exists()  # resumable later
    st["truncate"] = 0
    fetch(url, tmp_path / "a.zip", SHA, progress=False, log=lambda m: None, backoff=0)
    assert (tmp_path / "a.zip").read_bytes() == PAYLOAD


def test_file_url_with_resume(tmp_path):
    src = tmp_path / "src.bin"
    src.write_bytes(PAYLOAD)
    part = tmp_path / "out" / "x.bin.part"
    part.parent.mkdir()
    part.write_bytes(PAYLOAD[:5000])
    out = fetch(src.as_uri(), tmp_path / "out" / "x.bin", SHA, progress=False, log=lambda m: None, backoff=0)
    assert out.read_bytes() == PAYLOAD


def test_http_error_names_url(server, tmp_path):
    url, _ = server
    with pytest.raises(DataError, match=r"/missing.zip: HTTP 404"):
        fetch(url.replace("a.zip", "missing.zip"), tmp_path / "n", None, progress=False, log=lambda m: None)
    with pytest.raises(DataError, match=r"file:///nonexistent/x.zip: file not found"):
        fetch("file:///nonexistent/x.zip", tmp_path / "n", None, progress=False, log=lambda m: None)
    assert list(tmp_path.iterdir()) == []


def test_extract_strips_top_folder_and_writes_marker(tmp_path):
    z = tmp_path / "camera_train.zip"
    with zipfile.ZipFile(z, "w") as zf:
        zf.writestr("train/00000/0000_meta.txt", "1 1 02876657 abc\n")
        zf.writestr("train/00001/0000_meta.txt", "x")
    info = extract(z, tmp_path / "data", "CAMERA/train", strip=True, marker=tmp_path / "data/.done/camera_train.json")
    assert (tmp_path / "data/CAMERA/train/00000/0000_meta.txt").is_file() and info["files"] == 2
    assert (tmp_path / "data/.done/camera_train.json").is_file()
    assert not [p for p in (tmp_path / "data").iterdir() if p.name.startswith(".extract")]


def test_extract_refuses_unsafe_and_truncated(tmp_path):
    z = tmp_path / "evil.zip"
    with zipfile.ZipFile(z, "w") as zf:
        zf.writestr("../escape.txt", "x")
    with pytest.raises(UnsafeFileError):
        extract(z, tmp_path / "d", marker=tmp_path / "m.json")
    assert not (tmp_path / "m.json").exists() and not (tmp_path / "escape.txt").exists()
    good = tmp_path / "good.zip"
    with zipfile.ZipFile(good, "w") as zf:
        zf.writestr("a/b.txt", "y" * 10000)
    good.write_bytes(good.read_bytes()[:-60])
    with pytest.raises(DataError):
        extract(good, tmp_path / "d2", marker=tmp_path / "m2.json")
    assert not (tmp_path / "m2.json").exists()


# --------------------------------------------------------------------------- unverified downloads (sha256: null)

OLD = zip_bytes({"a/blob.bin": os.urandom(1 << 20)})  # an earlier version of the remote file
QUIET = dict(progress=False, log=lambda m: None, backoff=0)


def test_a_part_of_an_older_version_is_restarted_not_completed(server, tmp_path):
    url, st = server
    st["etag"] = '"v2"'
    part = tmp_path / "a.zip.part"
    part.write_bytes(OLD[: len(OLD) // 2])
    (tmp_path / "a.zip.part.json").write_text(json.dumps({"url": url, "validator": '"v1"'}))
    out = fetch(url, tmp_path / "a.zip", None, **QUIET)
    # the resume asked for the version the part holds; the server sent the whole new file
    assert st["requests"] == [f"bytes={len(OLD) // 2}-"] and st["if_range"] == ['"v1"']
    assert out.read_bytes() == PAYLOAD and not (tmp_path / "a.zip.part.json").exists()


def test_a_part_without_a_stored_validator_restarts_when_no_digest_is_known(server, tmp_path):
    url, st = server
    (tmp_path / "a.zip.part").write_bytes(OLD[: len(OLD) // 2])  # e.g. left by an earlier version of yopo
    out = fetch(url, tmp_path / "a.zip", None, **QUIET)
    assert st["requests"] == [None] and out.read_bytes() == PAYLOAD


def test_an_interrupted_unverified_download_resumes_with_if_range(server, tmp_path):
    url, st = server
    st["etag"], st["truncate"] = '"v2"', 1
    out = fetch(url, tmp_path / "a.zip", None, **QUIET)
    assert out.read_bytes() == PAYLOAD
    assert st["requests"][0] is None and st["requests"][1].startswith("bytes=") and st["if_range"] == [None, '"v2"']


@pytest.mark.parametrize("ctype", ["text/html", "text/html; charset=utf-8"])
def test_an_html_reply_is_refused_for_an_archive(server, tmp_path, ctype):
    # Google Drive answers a scripted download of a large file with a confirmation page
    url, st = server
    st["payload"], st["ctype"] = b"<!DOCTYPE html><html>Google Drive can't scan this file</html>", ctype
    with pytest.raises(DataError, match=r"/a.zip: the server sent an HTML page .*Download it in a browser and "
                                        r"place it at .*deformnet_eval.zip"):
        fetch(url, tmp_path / "deformnet_eval.zip", None, **QUIET)
    assert list(tmp_path.iterdir()) == []


def test_a_download_without_the_archive_signature_is_refused(server, tmp_path):
    url, st = server
    st["payload"], st["ctype"] = b"<html>quota exceeded</html>", "application/octet-stream"
    with pytest.raises(DataError, match=r"/a.zip: got an HTML page, not a zip archive; nothing was kept"):
        fetch(url, tmp_path / "x.zip", None, **QUIET)
    assert list(tmp_path.iterdir()) == []
    st["payload"] = b"not an archive " * 200
    with pytest.raises(DataError, match=r"not a tar archive"):
        fetch(url, tmp_path / "x.tar.gz", None, **QUIET)
    assert list(tmp_path.iterdir()) == []


def test_an_existing_archive_is_kept_when_the_server_reports_another_size(server, tmp_path):
    # e.g. deformnet_eval.zip fetched in a browser while the URL now answers with an HTML page
    url, st = server
    st["payload"] = b"<!DOCTYPE html><html>Virus scan warning</html>"
    good = tmp_path / "deformnet_eval.zip"
    good.write_bytes(OLD)
    logs = []
    fetch(url, good, None, progress=False, log=logs.append, backoff=0)
    assert good.read_bytes() == OLD
    assert any("warning" in m and str(good) in m and str(len(OLD)) in m and str(len(st["payload"])) in m for m in logs), logs
    # an existing "archive" that is not one (a saved HTML page) is fetched again
    st["payload"] = PAYLOAD
    good.write_bytes(b"<html>login</html>")
    fetch(url, good, None, **QUIET)
    assert good.read_bytes() == PAYLOAD


def test_a_malformed_sha256_is_refused_before_any_request(server, tmp_path):
    url, st = server
    with pytest.raises(DataError, match=r"sha256 '[0-9a-f]{64}  a.zip' is not a SHA-256 digest"):
        fetch(url, tmp_path / "a.zip", f"{SHA}  a.zip", **QUIET)
    assert st["requests"] == [] and list(tmp_path.iterdir()) == []
    sources = {"nocs": {"archives": {"a.zip": {"url": url, "sha256": SHA[:-1]}}}}
    with pytest.raises(DataError, match=r"sources.yaml: nocs.archives.a.zip: sha256 '[0-9a-f]{63}' is not"):
        archive_entry(sources, "nocs", "a.zip", "sources.yaml")
    parser = argparse.ArgumentParser()
    download_cmd.add_arguments(parser)
    args = parser.parse_args(["--url", url, "--sha256", "xyz", "--out", str(tmp_path / "a.zip"), "--no-progress"])
    with pytest.raises(DataError, match=r"--sha256: sha256 'xyz' is not a SHA-256 digest"):
        download_cmd.run(args)
    assert st["requests"] == []
    assert archive_entry({"n": {"archives": {"a.zip": {"url": url, "sha256": SHA.upper()}}}}, "n", "a.zip")["sha256"] == SHA


@pytest.mark.parametrize("code", [500, 503, 429])
def test_server_errors_and_throttling_are_retried(server, tmp_path, code):
    url, st = server
    st["fail"], st["fail_code"] = 2, code
    out = fetch(url, tmp_path / "a.zip", SHA, retries=3, **QUIET)
    assert out.read_bytes() == PAYLOAD and len(st["requests"]) == 3
    st["fail"] = 5
    with pytest.raises(DataError, match=rf"download failed after 1 retries \(.*HTTP {code}"):
        fetch(url, tmp_path / "b.zip", SHA, retries=1, **QUIET)
