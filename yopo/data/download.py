"""Resumable, checksum-verified downloads of dataset archives, and their safe extraction.

``fetch(url, dest, sha256)``:

* http(s):// with ``Range: bytes=N-`` resume of ``dest.part`` (a 200 reply to a Range request
  restarts from zero; a 416 reply means the part is already complete when its size is the
  remote total, else that it is unusable and is discarded); file:// URLs are read
  with the same resume logic (seek), so the whole chain can be exercised offline;
* the server's validator (a strong ETag, else Last-Modified; size and mtime for file://) is kept
  in ``dest.part.json`` and a resume sends it as ``If-Range``, so a part of an older version of
  the remote file is never completed with bytes of a newer one (the server then answers 200 and
  the download restarts). A part left by an earlier run without a stored validator is resumed
  only when ``sha256`` is known (the digest catches a splice); otherwise it is restarted from
  zero: correctness over bandwidth;
* a transfer that ends early (connection dropped, fewer bytes than ``Content-Length``), a
  connection error, HTTP 5xx or 429 is retried (resumed) up to ``retries`` times with back-off;
* ``sha256`` must be 64 hex digits (checked before anything is fetched). The finished file is
  checked against it (when known); a mismatch discards it and fetches once more from scratch,
  then fails with :class:`~yopo.io.DataError` naming the URL, the expected and the actual digest;
* for an archive name (.zip, .tar, .tar.gz, .tgz) a ``text/html`` reply is refused (Google
  Drive's confirmation page, a login or quota page) and, when no ``sha256`` is known (a verified
  file is by definition the one sources.yaml names), the finished file must carry the zip or tar
  signature before it is renamed into place;
* an existing ``dest`` is re-verified and kept only if it matches a known ``sha256``. Without a
  digest an existing archive that fails the signature check is fetched again; any other existing
  file is kept, also when the server reports another size (the reply may be an HTML page, or a
  new version: nothing tells which is right). A warning names the file and both sizes; delete
  the file, or fill in its sha256, to fetch it again;
* the data is fsynced and renamed onto ``dest`` only when complete and verified, so a
  half-downloaded archive is never visible under its final name;
* a tqdm progress bar (bytes, rate, ETA) on stderr.

``extract(archive, dest, subdir, strip)`` extracts with :func:`yopo.io.safe_extract` into a
temporary folder next to the destination and moves the content into place, stripping a single
top-level folder if asked (links are then checked against that folder, their final home);
existing links in the destination are replaced, never followed. With a ``marker`` it records the
extracted files (relative to ``dest``) in a listing next to the marker, removes the files that
the previous extraction of the same archive listed and this one no longer holds, and writes the
marker JSON (file count, archive digest) last.
"""

from __future__ import annotations

import http.client
import io
import json
import os
import re
import shutil
import sys
import tarfile
import time
import urllib.error
import urllib.parse
import urllib.request
import zipfile
from pathlib import Path, PurePosixPath
from typing import IO, Any, Callable

from ..io import (DataError, UnsafeFileError, YopoError, clean_stale_temps, file_digest, make_temp_dir, path_inside,
                  read_json, safe_extract, write_json_atomic)

CHUNK = 1 << 20
ARCHIVE_SUFFIXES = (".zip", ".tar", ".tar.gz", ".tgz")
_SHA256 = re.compile(r"[0-9a-fA-F]{64}")


def check_sha256(value: Any, where: str) -> str | None:
    """``value`` as a lower-case hex SHA-256, or None when it is null or empty.

    A malformed value (a pasted ``sha256sum`` line, a truncated digest) is a DataError naming
    ``where`` (the sources key or the option): otherwise it is only noticed after two full
    downloads that cannot match it.
    """
    if value is None or value == "":
        return None
    if not isinstance(value, str) or not _SHA256.fullmatch(value):
        raise DataError(f"{where}: sha256 {value!r} is not a SHA-256 digest (64 hexadecimal characters; "
                        "of `sha256sum` output only the first column)")
    return value.lower()


def _archive_kind(name: str) -> str | None:
    """'zip' or 'tar' for an archive file name, None for any other name."""
    low = name.lower()
    if not low.endswith(ARCHIVE_SUFFIXES):
        return None
    return "zip" if low.endswith(".zip") else "tar"


def _has_archive_signature(path: Path, kind: str) -> bool:
    """Whether ``path`` reads as a ``kind`` archive (zip end record, or a first tar header; cheap)."""
    try:
        return zipfile.is_zipfile(path) if kind == "zip" else tarfile.is_tarfile(path)
    except OSError:
        return False


def _head(path: Path, n: int = 16) -> bytes:
    """The first ``n`` bytes of ``path`` (for error messages)."""
    with open(path, "rb") as fh:
        return fh.read(n)


def sha256_file(path: str | os.PathLike, chunk: int = CHUNK) -> str:
    """Hex SHA-256 of a file (:func:`yopo.io.file_digest`)."""
    return file_digest(path, "sha256", chunk)


class _Response:
    """A byte stream starting at ``offset``, the total size if known, the server's validator of
    the file's version (strong ETag, else Last-Modified) and its Content-Type, if given."""

    def __init__(self, stream: IO[bytes], offset: int, total: int | None, close: Callable[[], None],
                 validator: str | None = None, content_type: str | None = None) -> None:
        self.stream, self.offset, self.total, self.close = stream, offset, total, close
        self.validator, self.content_type = validator, content_type


def _validator(headers: Any) -> str | None:
    """The validator usable in If-Range: a strong ETag, else Last-Modified (weak ETags are not allowed)."""
    etag = headers.get("ETag")
    if etag and not etag.startswith("W/"):
        return etag
    return headers.get("Last-Modified") or None


def _unsatisfied_range_total(content_range: str) -> int | None:
    """TOTAL of a 416 reply's ``Content-Range: bytes */TOTAL`` (None if absent or malformed)."""
    head, _, total = content_range.strip().partition("/")
    return int(total) if head.strip() == "bytes *" and total.isdigit() else None


def _open(url: str, offset: int, timeout: float, if_range: str | None = None) -> _Response:
    """Open ``url`` at byte ``offset`` (0 if the server ignores the Range request, or if the file
    no longer matches the validator ``if_range``)."""
    parsed = urllib.parse.urlparse(url)
    if parsed.scheme == "file":
        path = Path(urllib.request.url2pathname(parsed.path))
        if not path.is_file():
            raise DataError(f"{url}: file not found")
        st = path.stat()
        total = st.st_size
        validator = f"file:{st.st_size}:{st.st_mtime_ns}"
        fh = open(path, "rb")
        if offset > total or (if_range is not None and if_range != validator):
            offset = 0
        fh.seek(offset)
        return _Response(fh, offset, total, fh.close, validator)
    if parsed.scheme not in ("http", "https"):
        raise DataError(f"{url}: unsupported URL scheme {parsed.scheme!r} (http, https or file)")
    req = urllib.request.Request(url, headers={"User-Agent": "yopo-download/1"})
    if offset > 0:
        req.add_header("Range", f"bytes={offset}-")
        if if_range:
            # the server sends the whole file (200) instead of the rest if its version changed
            req.add_header("If-Range", if_range)
    try:
        resp = urllib.request.urlopen(req, timeout=timeout)
    except urllib.error.HTTPError as exc:
        if exc.code == 416 and offset > 0:
            # "bytes */TOTAL": a part of exactly TOTAL bytes is complete (the checksum decides);
            # otherwise it is not a prefix of the remote file: restart
            total = _unsatisfied_range_total(exc.headers.get("Content-Range", "") if exc.headers else "")
            if total == offset:
                return _Response(io.BytesIO(b""), offset, total, lambda: None,
                                 _validator(exc.headers) if exc.headers else None)
            return _open(url, 0, timeout)
        if exc.code >= 500 or exc.code == 429:
            # overloaded or briefly broken server: retried like a dropped connection
            raise ConnectionError(f"{url}: HTTP {exc.code} {exc.reason}") from None
        raise DataError(f"{url}: HTTP {exc.code} {exc.reason}") from None
    except (urllib.error.URLError, OSError) as exc:
        raise ConnectionError(f"{url}: {exc}") from None
    validator, ctype = _validator(resp.headers), resp.headers.get("Content-Type")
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
        return _Response(resp, offset, total, resp.close, validator, ctype)
    total = int(length) if length is not None else None
    return _Response(resp, 0, total, resp.close, validator, ctype)


def _progress_bar(total: int | None, initial: int, desc: str, enabled: bool):
    if not enabled:
        return None
    try:
        from tqdm import tqdm

        return tqdm(total=total, initial=initial, unit="B", unit_scale=True, unit_divisor=1024, desc=desc,
                    file=sys.stderr, mininterval=1.0)
    except ImportError:  # pragma: no cover
        return None


def _part_info_path(part: Path) -> Path:
    """Where the validator of ``part``'s remote version is kept (``dest.part.json``)."""
    return part.with_name(part.name + ".json")


def _stored_validator(part: Path, url: str) -> str | None:
    """The validator stored for ``part`` when it was started from ``url`` (None if absent or unreadable)."""
    try:
        info = read_json(_part_info_path(part))
    except (YopoError, OSError, ValueError):
        return None
    if not isinstance(info, dict) or info.get("url") != url or not isinstance(info.get("validator"), str):
        return None
    return info["validator"]


def _discard_part(part: Path) -> None:
    """Remove a partial download and its stored validator."""
    for p in (part, _part_info_path(part)):
        p.unlink(missing_ok=True)


def _refuse_html(url: str, dest: Path, resp: _Response) -> None:
    """DataError for a text/html reply to an archive download (a confirmation, login or quota page)."""
    ctype = (resp.content_type or "").split(";")[0].strip().lower()
    if ctype == "text/html" and _archive_kind(dest.name):
        resp.close()
        raise DataError(f"{url}: the server sent an HTML page (Content-Type {resp.content_type}), not the archive "
                        f"{dest.name}; this is usually a confirmation, login or quota page (Google Drive shows one for "
                        f"large files). Download it in a browser and place it at {dest}")


def _transfer(url: str, dest: Path, part: Path, timeout: float, progress: bool) -> int | None:
    """Append the rest of ``url`` to ``part`` (the download of ``dest``); return the remote total size
    (None if unknown).

    Raises ConnectionError (resumable) if the transfer ends early.
    """
    offset = part.stat().st_size if part.exists() else 0
    stored = _stored_validator(part, url) if offset > 0 else None
    resp = _open(url, offset, timeout, if_range=stored)
    if resp.offset > 0 and stored and resp.validator and resp.validator != stored:
        # a server that honours Range but ignores If-Range: the rest belongs to another version
        resp.close()
        resp = _open(url, 0, timeout)
    _refuse_html(url, dest, resp)
    try:
        if resp.offset == 0:
            # A fresh start: remember which version of the remote file this part holds, so that
            # a later resume (If-Range) never appends bytes of another version to it. A plain
            # write: a torn file reads as "no validator", which only makes the next run restart.
            _part_info_path(part).write_text(json.dumps({"url": url, "validator": resp.validator}), encoding="utf-8")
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
        _discard_part(part)
        raise ConnectionError(f"{url}: received {got} bytes, more than the announced {resp.total}; restarting")
    return resp.total


def _remote_size(url: str, timeout: float) -> int | None:
    """The size the server announces for ``url`` (None if it is unknown or the request fails)."""
    try:
        r = _open(url, 0, timeout)
    except (DataError, ConnectionError):
        return None
    r.close()
    return r.total


def _keep_existing(url: str, dest: Path, timeout: float, log: Callable[[str], None]) -> bool:
    """Without a known digest: whether the existing ``dest`` is kept (else it is fetched again).

    An archive name without the zip/tar signature (an HTML page saved under it, a truncated
    browser download) is fetched again. Any other file is kept, also when the server reports
    another size: the reply may be an HTML page or a new version, and nothing tells which file
    is right, so a complete file is never deleted on a size difference alone.
    """
    kind = _archive_kind(dest.name)
    if kind and not _has_archive_signature(dest, kind):
        log(f"{dest}: present but not a {kind} archive (starts with {_head(dest)!r}); fetching again")
        return False
    size, have = _remote_size(url, timeout), dest.stat().st_size
    if size is None or size == have:
        log(f"{dest}: present (no SHA-256 known; size {'matches' if size is not None else 'not checked'})")
    else:
        log(f"warning: {dest}: kept, although it has {have} bytes and {url} reports {size}; no SHA-256 is known "
            f"to tell which is right. Delete {dest} to download it again, or fill in its sha256 to verify it")
    return True


def fetch(url: str, dest: str | os.PathLike, sha256: str | None = None, retries: int = 3, timeout: float = 60.0,
          progress: bool = True, log: Callable[[str], None] | None = None, backoff: float = 2.0) -> Path:
    """Download ``url`` to ``dest`` (resumable, verified, atomic); returns ``dest``. See the module docstring."""
    dest = Path(dest)
    log = log or (lambda m: print(m, file=sys.stderr, flush=True))
    sha256 = check_sha256(sha256, url)
    kind = _archive_kind(dest.name)
    dest.parent.mkdir(parents=True, exist_ok=True)
    if dest.exists():
        if sha256:
            got = sha256_file(dest)
            if got == sha256:
                log(f"{dest}: present, SHA-256 verified")
                return dest
            log(f"{dest}: present but SHA-256 {got} != expected {sha256}; fetching again")
            dest.unlink()
        elif _keep_existing(url, dest, timeout, log):
            return dest
        else:
            dest.unlink()
    part = dest.with_name(dest.name + ".part")
    if part.exists() and not sha256 and _stored_validator(part, url) is None:
        # Nothing would notice a part of an older version of the remote file completed with the
        # rest of the new one: without a stored validator or a digest, start again.
        log(f"{part}: partial download with neither a stored ETag/Last-Modified nor a known SHA-256; "
            "restarting from zero")
        _discard_part(part)
    restarts = 0
    attempt = 0
    while True:
        try:
            _transfer(url, dest, part, timeout, progress)
        except ConnectionError as exc:
            attempt += 1
            if attempt > retries:
                kept = f"; partial data kept in {part} and resumed next time" if part.exists() else ""
                raise DataError(f"{url}: download failed after {retries} retries ({exc}){kept}") from None
            log(f"{exc}; resuming (retry {attempt}/{retries})")
            time.sleep(min(backoff * attempt, 10.0))
            continue
        if sha256:
            got = sha256_file(part)
            if got != sha256:
                _discard_part(part)
                if restarts >= 1:
                    raise DataError(f"{url}: SHA-256 mismatch after a fresh download (expected {sha256}, got {got}); "
                                    "the server's file differs from workflow/sources.yaml. Nothing was kept.")
                restarts += 1
                log(f"{url}: SHA-256 mismatch (expected {sha256}, got {got}); corrupted transfer, fetching again")
                continue
        if not sha256 and kind and not _has_archive_signature(part, kind):
            # unverified: at least the file must be an archive (not a confirmation or error page)
            head = _head(part)
            _discard_part(part)
            what = "an HTML page" if head.lstrip().startswith(b"<") else f"a file starting with {head!r}"
            raise DataError(f"{url}: got {what}, not a {kind} archive; nothing was kept. Download {dest.name} in a "
                            f"browser and place it at {dest}")
        os.replace(part, dest)
        with open(dest, "rb") as fh:
            os.fsync(fh.fileno())
        _part_info_path(part).unlink(missing_ok=True)
        log(f"{dest}: downloaded" + (", SHA-256 verified" if sha256 else " (no SHA-256 known: not verified)"))
        return dest


def _listing_path(marker: Path) -> Path:
    """The listing of the files an extraction wrote, next to its marker (``<archive>.files.json``).

    It is a file of its own because Snakemake deletes a job's output (the marker) before it
    re-runs the job, and the previous listing is needed exactly then.
    """
    return marker.with_name(marker.name.removesuffix(".json") + ".files.json")


def _read_listing(path: Path, root: Path) -> list[str]:
    """The relative paths of a listing written for the extraction root ``root`` (empty if absent,
    unreadable or written for another root: then nothing is removed)."""
    try:
        listing = read_json(path)
        files = listing.get("files") if listing.get("root") == str(root.resolve()) else None
    except (YopoError, OSError, ValueError, AttributeError):
        return []
    return [f for f in files if isinstance(f, str)] if isinstance(files, list) else []


def _check_subdir(archive: Path, dest: Path, subdir: str) -> None:
    """DataError naming ``subdir`` unless it is a relative folder that stays inside ``dest``."""
    parts = subdir.replace("\\", "/").split("/")
    if Path(subdir).is_absolute() or subdir.startswith(("/", "\\")) or ".." in parts or re.match(r"^[A-Za-z]:", subdir):
        raise DataError(f"{archive}: subdir {subdir!r} must be a relative folder inside {dest} (not absolute, no '..')")


def _remove_stale(dest: Path, names: list[str]) -> int:
    """Remove the files and links ``names`` (relative to ``dest``) and the folders left empty; returns the count.

    Only paths that stay inside ``dest`` without passing through a link are touched.
    """
    root = dest.resolve()
    parents: dict[Path, bool] = {}
    removed = 0
    emptied: set[Path] = set()
    for name in names:
        parts = PurePosixPath(name).parts
        if not parts or PurePosixPath(name).is_absolute() or ".." in parts:
            continue
        p = dest.joinpath(*parts)
        if p.parent not in parents:
            parents[p.parent] = path_inside(root, p.parent.resolve())
        if parents[p.parent] and (p.is_symlink() or p.is_file()):
            p.unlink()
            removed += 1
            emptied.add(p.parent)
    for d in sorted(emptied, key=lambda d: len(d.parts), reverse=True):
        while d != dest and dest in d.parents:
            try:
                d.rmdir()
            except OSError:  # not empty (or already gone): keep it and its parents
                break
            d = d.parent
    return removed


def extract(archive: str | os.PathLike, dest: str | os.PathLike, subdir: str = "", strip: bool = True,
            marker: str | os.PathLike | None = None) -> dict[str, Any]:
    """Safely extract ``archive`` into ``dest/subdir``.

    With ``strip`` a single top-level folder of the archive is removed (``camera_train.zip``
    holds ``train/...``, which goes to ``CAMERA/train``); a link in it must then stay inside that
    folder. Extraction happens in a temporary folder inside ``dest``; entries are then moved into
    place (existing files and links replaced; an existing link is never followed). ``subdir``
    must be relative without ``..``. With a ``marker``, the extracted files are listed (relative
    to ``dest``) in ``<marker>.files.json``; files that the previous listing of this marker holds
    and this archive does not are removed (no other file of ``dest``: several archives share it).
    The marker JSON is written last, so its presence means the extraction completed.
    """
    archive, dest = Path(archive), Path(dest)
    if subdir:
        _check_subdir(archive, dest, subdir)
    target = dest / subdir if subdir else dest
    dest.mkdir(parents=True, exist_ok=True)
    # A killed earlier run leaves its staging folder behind: remove those of dead writers first.
    clean_stale_temps(dest, recursive=False)
    tmp = make_temp_dir(dest, f"extract.{archive.name}")
    prefix = PurePosixPath(*Path(subdir).parts) if subdir else PurePosixPath()
    try:
        try:
            files = safe_extract(archive, tmp)
            top = [p for p in tmp.iterdir()]
            stripped = strip and len(top) == 1 and top[0].is_dir() and not top[0].is_symlink()
            src = top[0] if stripped else tmp
            src_resolved = src.resolve()
            names = []
            for f in files:
                if stripped and f.is_symlink() and not path_inside(src_resolved, f.resolve()):
                    # safe_extract checked the link against the staging folder; once the top folder
                    # is stripped it would point one level higher, possibly outside dest
                    raise UnsafeFileError(f"{archive}: link {f.relative_to(tmp.resolve()).as_posix()!r} -> "
                                          f"{os.readlink(f)!r} points outside the top folder {src.name!r}, "
                                          "which is stripped on extraction")
                names.append((prefix / PurePosixPath(*f.relative_to(src_resolved).parts)).as_posix())
            target.mkdir(parents=True, exist_ok=True)
            for entry in sorted(src.iterdir()):
                _merge(entry, target / entry.name)
        except YopoError:
            raise
        except OSError as exc:
            raise DataError(f"{archive}: extraction into {target} failed ({type(exc).__name__}: {exc})") from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    info = {"archive": str(archive), "sha256": sha256_file(archive), "files": len(files), "dest": str(target)}
    if marker is not None:
        marker = Path(marker)
        listing = _listing_path(marker)
        new = set(names)
        stale = [n for n in _read_listing(listing, dest) if n not in new]
        if stale:
            # a file that another archive's listing names is that archive's (several share a dest)
            others = set()
            for other in sorted(listing.parent.glob("*.files.json")):
                if other != listing:
                    others.update(_read_listing(other, dest))
            try:
                info["removed_stale"] = _remove_stale(dest, [n for n in stale if n not in others])
            except OSError as exc:
                raise DataError(f"{archive}: removing the files of its previous version from {dest} failed "
                                f"({type(exc).__name__}: {exc})") from None
        write_json_atomic(listing, {"archive": str(archive), "root": str(dest.resolve()), "files": names}, indent=None)
        info["file_list"] = str(listing)
        write_json_atomic(marker, info)
    return info


def _merge(src: Path, dst: Path) -> None:
    """Move ``src`` onto ``dst``, merging folders; an existing link at ``dst`` is replaced, never followed."""
    if dst.is_symlink():
        # Following it would write outside the target (a link planted by an earlier archive) or
        # make rmtree fail: the link itself is what this entry replaces.
        dst.unlink()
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


def archive_entry(sources: dict[str, Any], dataset: str, archive: str, where: str = "sources",
                  need_url: bool = True) -> dict[str, Any]:
    """The entry of ``archive`` of ``dataset``; DataError naming the file and key when absent, when
    its sha256 is malformed, or (``need_url``: for a download) when it has no URL."""
    try:
        entry = sources[dataset]["archives"][archive]
    except (KeyError, TypeError):
        raise DataError(f"{where}: no entry {dataset}.archives.{archive}") from None
    if not isinstance(entry, dict):
        raise DataError(f"{where}: {dataset}.archives.{archive} must be a mapping (url, sha256, dest, strip)")
    entry = dict(entry, sha256=check_sha256(entry.get("sha256"), f"{where}: {dataset}.archives.{archive}"))
    if need_url and not entry.get("url"):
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
