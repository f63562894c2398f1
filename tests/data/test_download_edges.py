"""fetch/extract edge cases found unpinned by a mutation-testing round of yopo/data/download.py: empty
digests, weak ETags, the retry and refetch counts, a stale over-long part, a bad 206 reply, and archives
with more than one top-level folder."""

from __future__ import annotations

import hashlib
import http.server
import threading

import pytest

from archive_fixture import zip_bytes
from yopo.data import download as dl
from yopo.data.download import archive_entry, check_sha256, extract, fetch
from yopo.io import DataError

QUIET = dict(progress=False, log=lambda m: None, backoff=0)
PAYLOAD = zip_bytes({"a/blob.bin": bytes(range(256)) * 64})
SHA = hashlib.sha256(PAYLOAD).hexdigest()


@pytest.fixture
def server():
    """/a.zip with Range support (416 ``bytes */TOTAL`` past the end); ``state["bad_206"]`` answers a
    Range request with 206 and a Content-Range TOTAL 50 bytes short of what it sends."""
    state: dict = {"requests": []}

    class H(http.server.BaseHTTPRequestHandler):
        def log_message(self, *a):
            pass

        def do_GET(self):  # noqa: N802
            rng = self.headers.get("Range")
            state["requests"].append(rng)
            start = int(rng.split("=")[1].split("-")[0]) if rng else 0
            if rng and state.get("bad_206"):
                self.send_response(206)
                self.send_header("Content-Range", f"bytes {start}-{start + 99}/{start + 50}")
                self.send_header("Content-Length", "100")
                self.end_headers()
                self.wfile.write(b"x" * 100)
                return
            if start >= len(PAYLOAD):
                self.send_response(416)
                self.send_header("Content-Range", f"bytes */{len(PAYLOAD)}")
                self.send_header("Content-Length", "0")
                self.end_headers()
                return
            self.send_response(206 if rng else 200)
            if rng:
                self.send_header("Content-Range", f"bytes {start}-{len(PAYLOAD) - 1}/{len(PAYLOAD)}")
            self.send_header("Content-Length", str(len(PAYLOAD) - start))
            self.end_headers()
            self.wfile.write(PAYLOAD[start:])

    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), H)
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    yield f"http://127.0.0.1:{httpd.server_address[1]}/a.zip", state
    httpd.shutdown()
    httpd.server_close()


def test_an_empty_sha256_means_unknown():
    """sources.yaml's ``sha256: ""`` (a digest not filled in yet) is "unknown", like null, not malformed."""
    assert check_sha256("", "k") is None and check_sha256(None, "k") is None
    entry = archive_entry({"n": {"archives": {"a.zip": {"url": "file:///x", "sha256": ""}}}}, "n", "a.zip")
    assert entry["sha256"] is None


def test_a_weak_etag_is_not_used_as_if_range_validator():
    """RFC 9110 forbids a weak ETag in If-Range: Last-Modified is used instead, or nothing."""
    assert dl._validator({"ETag": 'W/"abc"', "Last-Modified": "Tue, 01 Jan 2030 00:00:00 GMT"}) == \
        "Tue, 01 Jan 2030 00:00:00 GMT"
    assert dl._validator({"ETag": 'W/"abc"'}) is None
    assert dl._validator({"ETag": '"abc"', "Last-Modified": "x"}) == '"abc"'


def test_a_part_longer_than_the_remote_file_restarts_without_using_a_retry(server, tmp_path):
    """416 with a TOTAL other than the part's size: the part is not a prefix, the download restarts at
    once from zero, also with retries=0 (it is not a transfer failure)."""
    url, st = server
    part = tmp_path / "a.zip.part"
    part.write_bytes(PAYLOAD + b"extra bytes of some other file")
    out = fetch(url, tmp_path / "a.zip", SHA, retries=0, **QUIET)
    assert out.read_bytes() == PAYLOAD and not part.exists()
    assert st["requests"] == [f"bytes={len(PAYLOAD) + 30}-", None]


def test_more_bytes_than_announced_discard_the_part(server, tmp_path):
    """A 206 reply carrying more bytes than its Content-Range total: the part cannot be trusted and is
    removed, so the failure leaves nothing to resume from."""
    url, st = server
    st["bad_206"] = True
    part = tmp_path / "a.zip.part"
    part.write_bytes(PAYLOAD[:100])
    with pytest.raises(DataError, match="more than the announced") as info:
        fetch(url, tmp_path / "a.zip", SHA, retries=0, **QUIET)
    assert not part.exists() and "partial data kept" not in str(info.value)


def _fake_transfers(monkeypatch, plan):
    """Replace the network transfer: each call takes the next entry of ``plan`` (an exception to raise,
    or the bytes the finished part holds); returns the list of calls made."""
    calls = []

    def transfer(url, dest, part, timeout, progress):
        calls.append(url)
        what = plan[len(calls) - 1]
        if isinstance(what, Exception):
            raise what
        part.write_bytes(what)
        return len(what)

    monkeypatch.setattr(dl, "_transfer", transfer)
    return calls


def test_retries_counts_the_retries_after_the_first_attempt(monkeypatch, tmp_path):
    calls = _fake_transfers(monkeypatch, [ConnectionError("drop"), ConnectionError("drop"), PAYLOAD])
    assert fetch("http://h/a.zip", tmp_path / "a.zip", SHA, retries=2, **QUIET).read_bytes() == PAYLOAD
    assert len(calls) == 3  # the attempt and its 2 retries
    calls = _fake_transfers(monkeypatch, [ConnectionError("drop")] * 3)
    with pytest.raises(DataError, match="download failed after 2 retries"):
        fetch("http://h/b.zip", tmp_path / "b.zip", SHA, retries=2, **QUIET)
    assert len(calls) == 3


def test_a_checksum_mismatch_is_fetched_again_exactly_once(monkeypatch, tmp_path):
    calls = _fake_transfers(monkeypatch, [b"corrupt", PAYLOAD])
    assert fetch("http://h/a.zip", tmp_path / "a.zip", SHA, **QUIET).read_bytes() == PAYLOAD
    assert len(calls) == 2
    calls = _fake_transfers(monkeypatch, [b"corrupt", b"corrupt", PAYLOAD])
    with pytest.raises(DataError, match="SHA-256 mismatch after a fresh download"):
        fetch("http://h/b.zip", tmp_path / "b.zip", SHA, **QUIET)
    assert len(calls) == 2 and not (tmp_path / "b.zip").exists()


def test_strip_keeps_an_archive_with_several_top_level_entries_whole(tmp_path):
    """Only a single top-level folder is stripped; with two, both arrive under dest as they are."""
    arc = tmp_path / "two.zip"
    arc.write_bytes(zip_bytes({"a/x.txt": b"x", "b/y.txt": b"y"}))
    info = extract(arc, tmp_path / "dest", strip=True)
    assert (tmp_path / "dest" / "a" / "x.txt").read_bytes() == b"x"
    assert (tmp_path / "dest" / "b" / "y.txt").read_bytes() == b"y"
    assert info["files"] == 2
