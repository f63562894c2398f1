"""Downloads against a local HTTP server on 127.0.0.1: resume, checksum, atomicity; safe extraction."""

from __future__ import annotations

import hashlib
import http.server
import os
import threading
import zipfile

import pytest

from yopo.data.download import extract, fetch, sha256_file
from yopo.io import DataError, UnsafeFileError

PAYLOAD = os.urandom(3 * (1 << 20) + 12345)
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
        data = st["payload"]
        start = 0
        rng = self.headers.get("Range")
        if rng and not st.get("ignore_range"):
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
