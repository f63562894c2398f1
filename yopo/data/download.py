"""Resumable, checksum-verified downloads of dataset archives, and their safe extraction.

``fetch(url, dest, sha256)``:

* http(s):// with ``Range: bytes=N-`` resume of ``dest.part`` (a 200 reply to a Range request
  restarts from zero; a 416 reply means the part is already complete when its size is the
  remote total, else that it is unusable and is discarded); file:// URLs are read
  with the same resume logic (seek), so the whole chain can be exercised offline;
* a transfer that ends early (connection dropped, fewer bytes than ``Content-Length``) is
  resumed up to ``retries`` times;
* the finished file is checked against ``sha256`` (when known); a mismatch discards it and
  fetches once more from scratch, then fails with :class:`~yopo.io.DataError` naming the URL,
  the expected and the actual digest. An existing ``dest`` is re-verified and kept only if it
  matches; without a known digest an existing file is kept if its size equals the server's;
* the data is fsynced and renamed onto ``dest`` only when complete and verified, so a
  half-downloaded archive is never visible under its final name;
* a tqdm progress bar (bytes, rate, ETA) on stderr.

``extract(archive, dest, subdir, strip)`` extracts with :func:`yopo.io.safe_extract` into a
temporary folder next to the destination and moves the content into place, stripping a single
top-level folder if asked; it writes a marker JSON (file count, archive digest) last.
"""

from __future__ import annotations

import http.client
import io
import os
import shutil
import sys
import time
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path
from typing import IO, Any, Callable

from ..io import DataError, clean_stale_temps, file_digest, make_temp_dir, safe_extract, write_json_atomic

CHUNK = 1 << 20


def sha256_file(path: str | os.PathLike, chunk: int = CHUNK) -> str:
    """Hex SHA-256 of a file (:func:`yopo.io.file_digest`)."""
    return file_digest(path, "sha256", chunk)


class _Response:
    """A byte stream starting at ``offset`` plus the total size if known."""

    def __init__(self, stream: IO[bytes], offset: int, total: int | None, close: Callable[[], None]) -> None:
        self.stream, self.offset, self.total, self.close = stream, offset, total, close


def _unsatisfied_range_total(content_range: str) -> int | None:
    """TOTAL of a 416 reply's ``Content-Range: bytes */TOTAL`` (None if absent or malformed)."""
    head, _, total = content_range.strip().partition("/")
    return int(total) if head.strip() == "bytes *" and total.isdigit() else None


def _open(url: str, offset: int, timeout: float) -> _Response:
    """Open ``url`` at byte ``offset`` (0 if the server ignores the Range request)."""
    parsed = urllib.parse.urlparse(url)
    if parsed.scheme == "file":
        path = Path(urllib.request.url2pathname(parsed.path))
        if not path.is_file():
            raise DataError(f"{url}: file not found")
        total = path.stat().st_size
        fh = open(path, "rb")
        if offset > total:
            offset = 0
        fh.seek(offset)
        return _Response(fh, offset, total, fh.close)
    if parsed.scheme not in ("http", "https"):
        raise DataError(f"{url}: unsupported URL scheme {parsed.scheme!r} (http, https or file)")
    req = urllib.request.Request(url, headers={"User-Agent": "yopo-download/1"})
    if offset > 0:
        req.add_header("Range", f"bytes={offset}-")
    try:
        resp = urllib.request.urlopen(req, timeout=timeout)
    except urllib.error.HTTPError as exc:
        if exc.code == 416 and offset > 0:
            # "bytes */TOTAL": a part of exactly TOTAL bytes is complete (the checksum decides);
            # otherwise it is not a prefix of the remote file: restart
            total = _unsatisfied_range_total(exc.headers.get("Content-Range", "") if exc.headers else "")
            if total == offset:
                return _Response(io.BytesIO(b""), offset, total, lambda: None)
            return _open(url, 0, timeout)
        raise DataError(f"{url}: HTTP {exc.code} {exc.reason}") from None
    except (urllib.error.URLError, OSError) as exc:
        raise ConnectionError(f"{url}: {exc}") from None
    length = resp.headers.get("Content-Length")
    if resp.status == 206:
        crange = resp.headers.get("Content-Range", "")  # bytes START-END/TOTAL
        try:
            start = int(crange.split()[1].split("-")[0])
            total_s = crange.split("/")[-1]
            total = int(total_s) if total_s != "*" else None
        except (IndexError, ValueError):
            resp.close()
            raise DataError(f"{url}: malformed Content-Range {crange!r}") from None
        if start != offset:
            resp.close()
            return _open(url, 0, timeout)
        return _Response(resp, offset, total, resp.close)
    total = int(length) if length is not None else None
    return _Response(resp, 0, total, resp.close)


def _progress_bar(total: int | None, initial: int, desc: str, enabled: bool):
    if not enabled:
        return None
    try:
        from tqdm import tqdm

        return tqdm(total=total, initial=initial, unit="B", unit_scale=True, unit_divisor=1024, desc=desc,
                    file=sys.stderr, mininterval=1.0)
    except ImportError:  # pragma: no cover
        return None


def _transfer(url: str, part: Path, timeout: float, progress: bool) -> int | None:
    """Append the rest of ``url`` to ``part``; return the remote total size (None if unknown).

    Raises ConnectionError (resumable) if the transfer ends early.
    """
    offset = part.stat().st_size if part.exists() else 0
    resp = _open(url, offset, timeout)
    try:
        mode = "ab" if resp.offset > 0 else "wb"
        got = resp.offset
        bar = _progress_bar(resp.total, got, part.name.removesuffix(".part"), progress)
        try:
            with open(part, mode) as out:
                while True:
                    try:
                        b = resp.stream.read(CHUNK)
                    except (http.client.IncompleteRead, ConnectionError, TimeoutError, OSError) as exc:
                        out.flush()
                        os.fsync(out.fileno())
                        raise ConnectionError(f"{url}: transfer interrupted at {got} bytes ({exc})") from None
                    if not b:
                        break
                    out.write(b)
                    got += len(b)
                    if bar is not None:
                        bar.update(len(b))
                out.flush()
                os.fsync(out.fileno())
        finally:
            if bar is not None:
                bar.close()
    finally:
        resp.close()
    if resp.total is not None and got < resp.total:
        raise ConnectionError(f"{url}: transfer ended early ({got} of {resp.total} bytes)")
    if resp.total is not None and got > resp.total:
        part.unlink()
        raise ConnectionError(f"{url}: received {got} bytes, more than the announced {resp.total}; restarting")
    return resp.total


def _remote_size(url: str, timeout: float) -> int | None:
    try:
        r = _open(url, 0, timeout)
    except (DataError, ConnectionError):
        return None
    r.close()
    return r.total


def fetch(url: str, dest: str | os.PathLike, sha256: str | None = None, retries: int = 3, timeout: float = 60.0,
          progress: bool = True, log: Callable[[str], None] | None = None, backoff: float = 2.0) -> Path:
    """Download ``url`` to ``dest`` (resumable, verified, atomic); returns ``dest``. See the module docstring."""
    dest = Path(dest)
    log = log or (lambda m: print(m, file=sys.stderr, flush=True))
    sha256 = sha256.lower() if sha256 else None
    dest.parent.mkdir(parents=True, exist_ok=True)
    if dest.exists():
        if sha256:
            got = sha256_file(dest)
            if got == sha256:
                log(f"{dest}: present, SHA-256 verified")
                return dest
            log(f"{dest}: present but SHA-256 {got} != expected {sha256}; fetching again")
            dest.unlink()
        else:
            size = _remote_size(url, timeout)
            if size is None or size == dest.stat().st_size:
                log(f"{dest}: present (no SHA-256 known; size {'matches' if size else 'not checked'})")
                return dest
            log(f"{dest}: present with {dest.stat().st_size} bytes, remote has {size}; fetching again")
            dest.unlink()
    part = dest.with_name(dest.name + ".part")
    restarts = 0
    attempt = 0
    while True:
        try:
            _transfer(url, part, timeout, progress)
        except ConnectionError as exc:
            attempt += 1
            if attempt > retries:
                raise DataError(f"{url}: download failed after {retries} retries ({exc}); partial data kept in "
                                f"{part} and resumed next time") from None
            log(f"{exc}; resuming (retry {attempt}/{retries})")
            time.sleep(min(backoff * attempt, 10.0))
            continue
        if sha256:
            got = sha256_file(part)
            if got != sha256:
                part.unlink()
                if restarts >= 1:
                    raise DataError(f"{url}: SHA-256 mismatch after a fresh download (expected {sha256}, got {got}); "
                                    "the server's file differs from workflow/sources.yaml. Nothing was kept.")
                restarts += 1
                log(f"{url}: SHA-256 mismatch (expected {sha256}, got {got}); corrupted transfer, fetching again")
                continue
        os.replace(part, dest)
        with open(dest, "rb") as fh:
            os.fsync(fh.fileno())
        log(f"{dest}: downloaded" + (", SHA-256 verified" if sha256 else " (no SHA-256 known: not verified)"))
        return dest


def extract(archive: str | os.PathLike, dest: str | os.PathLike, subdir: str = "", strip: bool = True,
            marker: str | os.PathLike | None = None) -> dict[str, Any]:
    """Safely extract ``archive`` into ``dest/subdir``.

    With ``strip`` a single top-level folder of the archive is removed (``camera_train.zip``
    holds ``train/...``, which goes to ``CAMERA/train``). Extraction happens in a temporary
    folder inside ``dest``; entries are then moved into place (existing files replaced). The
    ``marker`` JSON is written last, so its presence means the extraction completed.
    """
    archive, dest = Path(archive), Path(dest)
    target = dest / subdir if subdir else dest
    dest.mkdir(parents=True, exist_ok=True)
    # A killed earlier run leaves its staging folder behind: remove those of dead writers first.
    clean_stale_temps(dest, recursive=False)
    tmp = make_temp_dir(dest, f"extract.{archive.name}")
    try:
        files = safe_extract(archive, tmp)
        top = [p for p in tmp.iterdir()]
        src = top[0] if strip and len(top) == 1 and top[0].is_dir() else tmp
        target.mkdir(parents=True, exist_ok=True)
        for entry in sorted(src.iterdir()):
            _merge(entry, target / entry.name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    info = {"archive": str(archive), "sha256": sha256_file(archive), "files": len(files), "dest": str(target)}
    if marker is not None:
        write_json_atomic(marker, info)
    return info


def _merge(src: Path, dst: Path) -> None:
    if src.is_dir() and not src.is_symlink():
        if dst.exists() and not dst.is_dir():
            dst.unlink()
        if not dst.exists():
            os.replace(src, dst)
            return
        for e in src.iterdir():
            _merge(e, dst / e.name)
    else:
        if dst.is_dir():
            shutil.rmtree(dst)
        os.replace(src, dst)


def load_sources(path: str | os.PathLike) -> dict[str, Any]:
    """``workflow/sources.yaml`` (or a synthetic pack manifest) as a dict: {dataset: {archives: {name: {...}}}}."""
    import yaml

    p = Path(path)
    try:
        data = yaml.safe_load(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DataError(f"{p}: sources file not found") from None
    except yaml.YAMLError as exc:
        raise DataError(f"{p}: not valid YAML ({exc})") from None
    if not isinstance(data, dict):
        raise DataError(f"{p}: expected a mapping of datasets")
    return data


def archive_entry(sources: dict[str, Any], dataset: str, archive: str, where: str = "sources") -> dict[str, Any]:
    """The entry of ``archive`` of ``dataset``; DataError naming the file and key when absent or without a URL."""
    try:
        entry = sources[dataset]["archives"][archive]
    except (KeyError, TypeError):
        raise DataError(f"{where}: no entry {dataset}.archives.{archive}") from None
    if not entry.get("url"):
        raise DataError(f"{where}: {dataset}.archives.{archive} has no URL; {entry.get('note', 'download it by hand')} "
                        f"and place it at data/raw/{dataset}/{archive}")
    return entry


# --------------------------------------------------------------------------- synthetic "remote"

# Which official-style archive holds which folder of a generated synthetic tree (flavour -> list of
# (archive, folder in the tree, top-level name inside the zip, extraction dest under data/<group>)).
_SYNTHETIC_ARCHIVES = {
    "real": [("real_train.zip", "Real/train", "train", "Real/train"),
             ("real_test.zip", "Real/test", "test", "Real/test"),
             ("obj_models.zip", "obj_models", "obj_models", "obj_models"),
             ("gts.zip", "gts", "gts", "gts"),
             ("deformnet_eval.zip", "results", "deformnet_eval", "results")],
    "camera": [("camera_train.zip", "CAMERA/train", "train", "CAMERA/train"),
               ("camera_val25K.zip", "CAMERA/val", "val", "CAMERA/val"),
               ("obj_models.zip", "obj_models", "obj_models", "obj_models"),
               ("gts.zip", "gts", "gts", "gts"),
               ("deformnet_eval.zip", "results", "deformnet_eval", "results")],
}


def pack_synthetic(src_roots: list[str | os.PathLike], flavour: str, out_dir: str | os.PathLike,
                   group: str | None = None) -> Path:
    """Pack generated synthetic trees (one per split) into official-style zip archives in ``out_dir``
    and write ``out_dir/manifest.yaml`` in the format of ``workflow/sources.yaml`` with file:// URLs
    and SHA-256 digests. Zips are deterministic (fixed timestamps, sorted members)."""
    import zipfile

    import yaml

    from ..io import atomic_write, write_text_atomic

    if flavour not in _SYNTHETIC_ARCHIVES:
        raise DataError(f"flavour {flavour!r} must be real or camera")
    group = group or f"synthetic_{flavour}"
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    roots = [Path(r) for r in src_roots]
    archives: dict[str, Any] = {}
    for name, folder, top, dest in _SYNTHETIC_ARCHIVES[flavour]:
        files: dict[str, Path] = {}
        for r in roots:
            base = r / folder
            if base.is_dir():
                for f in base.rglob("*"):
                    # Dot-names are stamps and temporaries (a killed writer's staging folder).
                    if f.is_file() and not any(p.startswith(".") for p in f.relative_to(base).parts):
                        files[f"{top}/{f.relative_to(base).as_posix()}"] = f
        if not files:
            continue
        with atomic_write(out / name, "wb") as fh:
            with zipfile.ZipFile(fh, "w", compression=zipfile.ZIP_STORED) as zf:
                for arc in sorted(files):
                    info = zipfile.ZipInfo(arc, date_time=(2020, 1, 1, 0, 0, 0))
                    info.external_attr = 0o644 << 16
                    zf.writestr(info, files[arc].read_bytes())
        archives[name] = {"url": (out / name).resolve().as_uri(), "sha256": sha256_file(out / name),
                          "dest": dest, "strip": True, "files": len(files)}
    if not archives:
        raise DataError(f"{[str(r) for r in roots]}: nothing to pack (no generated synthetic tree)")
    manifest = out / "manifest.yaml"
    write_text_atomic(manifest, yaml.safe_dump({group: {"archives": archives}}, sort_keys=True))
    return manifest
