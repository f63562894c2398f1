"""Safe file I/O: atomic writes, restricted unpickling, safe archive extraction.

Users evaluate result pickles from other groups, load checkpoints from release
pages, extract large archives and run trainings that get killed. Everything
here guarantees three things:

* nothing half-written is ever visible under its final name (temporary file in
  the same folder, fsync, rename; a disk-full error leaves the previous file);
* data files cannot execute code (restricted unpicklers for result pickles and
  checkpoints; refused globals are named in the error);
* an archive cannot write outside its destination (absolute paths, ``..``,
  links leading outside and special files are refused before anything is written).

Errors are :class:`YopoError` subclasses whose message names the file and the
offending field or member; the CLI prints them as one line and exits with code 2.
"""

from __future__ import annotations

import _compat_pickle
import argparse
import contextlib
import errno
import hashlib
import importlib
import io
import json
import math
import os
import pickle
import pickletools
import re
import shutil
import socket
import stat
import tarfile
import tempfile
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Callable, Iterable, Iterator


class YopoError(Exception):
    """Base class of the errors the CLI reports as a one-line message (exit code 2)."""


class ConfigError(YopoError):
    """A params file or command-line value is invalid (the message names the key)."""


class DataError(YopoError):
    """An input data file is missing, malformed or inconsistent (the message names file and field)."""


class UnsafeFileError(YopoError):
    """A pickle, checkpoint or archive tried to do something a data file must not do."""


class DiskFullError(YopoError, OSError):
    """Writing failed because the disk (or quota) is full; the previous file, if any, is unchanged."""


_DISK_FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG})

_CHUNK = 1 << 20  # streaming unit for copies, checksums and extraction

# --------------------------------------------------------------------------- temporary names
#
# Every temporary file or folder made here is called ``.<name>.<host><pid>.<random>.yopo.tmp[<suffix>]`` (so it also matches ``.*.tmp``)
# so that (a) it never matches a Snakemake/DVC output pattern, (b) a reader can tell it is not
# finished, and (c) :func:`clean_stale_temps` can tell whether its writer is still alive.

TEMP_MARKER = ".yopo.tmp"
_HOST_TAG = hashlib.sha1(socket.gethostname().encode()).hexdigest()[:6]
_TEMP_RE = re.compile(r"^\.(?P<name>.*)\.(?P<host>[0-9a-f]{6})(?P<pid>\d+)\.[^.]+" + re.escape(TEMP_MARKER) + r"(\.[^.]*)?$")
_MAX_NAME = 255


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


# Read once at import: os.umask can only be read by setting it, which would briefly give files
# that other threads create meanwhile the wrong mode.
_UMASK = _umask()
_DEFAULT_FILE_MODE = 0o666 & ~_UMASK
_DEFAULT_DIR_MODE = 0o777 & ~_UMASK


def _temp_prefix(name: str, suffix: str) -> str:
    # mkstemp adds 8 random characters; keep the whole name within the file-system limit, which
    # counts bytes (a CJK character is 3), so cut the name on a character boundary by its bytes.
    room = max(_MAX_NAME - len(TEMP_MARKER) - len(os.fsencode(suffix)) - 8 - len(_HOST_TAG) - 12 - 3, 1)
    used = 0
    for end, char in enumerate(name):
        used += len(os.fsencode(char))
        if used > room:
            name = name[:end]
            break
    return f".{name}.{_HOST_TAG}{os.getpid()}."


def is_temp_name(name: str) -> bool:
    """Whether ``name`` (a file name, not a path) is a temporary made by this module."""
    return _TEMP_RE.match(name) is not None


def _fsync_dir(folder: Path) -> None:
    """Make a rename in ``folder`` durable (best effort: not every file system supports it)."""
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def sync_filesystem(path: str | os.PathLike) -> None:
    """Flush everything written to the file system holding ``path`` (Linux ``syncfs``; else ``sync``)."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        fd = os.open(path, os.O_RDONLY)
        try:
            if libc.syncfs(fd) == 0:
                return
        finally:
            os.close(fd)
    except (OSError, AttributeError):
        pass
    os.sync()


def _disk_full_cause(exc: BaseException) -> OSError | None:
    """The disk-full ``OSError`` behind ``exc``, if any.

    Writers often mask it: ``torch.save`` turns a failed write into a RuntimeError
    about the zip position, raised while handling the original OSError.
    """
    seen = 0
    e: BaseException | None = exc
    while e is not None and seen < 20:
        if isinstance(e, YopoError):
            return None
        if isinstance(e, OSError) and e.errno in _DISK_FULL_ERRNOS:
            return e
        e = e.__cause__ or e.__context__
        seen += 1
    return None


def _disk_full(path: Path, exc: OSError) -> DiskFullError:
    return DiskFullError(
        exc.errno,
        f"{path}: disk full while writing ({os.strerror(exc.errno or errno.ENOSPC)}); "
        "nothing was written under this name and any previous version is unchanged",
    )


# --------------------------------------------------------------------------- atomic writes


def _raise_if_disk_full(path: Path, exc: BaseException) -> None:
    """Re-raise ``exc`` as :class:`DiskFullError` naming ``path`` when a full disk caused it."""
    full = _disk_full_cause(exc)
    if full is not None:
        raise _disk_full(path, full) from exc


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "wb", *, fsync: bool = True) -> Iterator[IO[Any]]:
    """Open a temporary file next to ``path``; on success fsync and rename it into place.

    On any exception (including a full disk) the temporary file is removed and
    ``path`` is untouched, so a reader never sees a partial file under the final
    name. A full disk raises :class:`DiskFullError` (also an ``OSError``). The
    file gets the usual permissions (``0o666`` minus the umask).

    ``fsync=False`` keeps the atomic rename but skips the per-file fsyncs (for
    many small files written in one go, e.g. extraction, followed by one
    :func:`sync_filesystem`): a kill never shows a partial file either way; only
    a power cut could then lose renamed-but-unsynced data.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_write mode must be 'w' or 'wb', got {mode!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fd, tmp = tempfile.mkstemp(prefix=_temp_prefix(path.name, ""), suffix=TEMP_MARKER, dir=path.parent)
    except OSError as exc:  # no inode or quota left
        if exc.errno in _DISK_FULL_ERRNOS:
            raise _disk_full(path, exc) from exc
        raise
    try:
        os.fchmod(fd, _DEFAULT_FILE_MODE)
        with os.fdopen(fd, mode, **({} if "b" in mode else {"encoding": "utf-8"})) as fh:
            yield fh
            if not fh.closed:
                fh.flush()
                if fsync:
                    os.fsync(fh.fileno())
        if fh.closed and fsync:  # the body closed it (some writers do): make the data durable anyway
            with open(tmp, "rb") as again:
                os.fsync(again.fileno())
        os.replace(tmp, path)
        if fsync:
            _fsync_dir(path.parent)
    except BaseException as exc:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        _raise_if_disk_full(path, exc)
        raise


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary *path* (same folder, same suffix) that is renamed to ``path`` on success.

    For writers that take a file name rather than a file object, e.g.
    ``cv2.imwrite`` (which picks the format from the suffix) or ``np.savez``.
    The temporary does not exist yet; if the body raises, or creates no file
    (``cv2.imwrite`` returns False instead of raising), ``path`` is untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    suffix = TEMP_MARKER + path.suffix
    fd, tmp_name = tempfile.mkstemp(prefix=_temp_prefix(path.name, suffix), suffix=suffix, dir=path.parent)
    os.close(fd)
    os.unlink(tmp_name)  # reserve a unique name; the writer creates the file
    tmp = Path(tmp_name)
    try:
        yield tmp
        if not tmp.is_file():
            raise DataError(f"{path}: the writer produced no file")
        os.chmod(tmp, _DEFAULT_FILE_MODE)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    except BaseException as exc:
        with contextlib.suppress(FileNotFoundError, IsADirectoryError):
            os.unlink(tmp)
        _raise_if_disk_full(path, exc)
        raise


@contextlib.contextmanager
def atomic_directory(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary folder next to ``path``; on success it replaces ``path`` as a whole.

    For stages whose output is a folder (Snakemake ``directory()``): the folder
    appears complete or not at all. An existing ``path`` is moved aside first
    and deleted only after the new one is in place; if the new one cannot be put
    in place, the old one is moved back.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=_temp_prefix(path.name, ""), suffix=TEMP_MARKER, dir=path.parent))
    old: Path | None = None
    try:
        yield tmp
        os.chmod(tmp, _DEFAULT_DIR_MODE)
        if path.exists() or path.is_symlink():
            old = Path(tempfile.mkdtemp(prefix=_temp_prefix(path.name + ".old", ""), suffix=TEMP_MARKER, dir=path.parent))
            os.rmdir(old)
            os.replace(path, old)
        os.replace(tmp, path)
        _fsync_dir(path.parent)
        if old is not None:
            _remove_tree(old)
    except BaseException as exc:
        _remove_tree(tmp)
        if old is not None and (old.exists() or old.is_symlink()) and not (path.exists() or path.is_symlink()):
            # the previous output was moved aside but the new one is not in place: put it back, or
            # it would sit under a temporary name that clean_stale_temps later deletes
            with contextlib.suppress(OSError):
                os.replace(old, path)
        _raise_if_disk_full(path, exc)
        raise


def _remove_tree(p: Path) -> None:
    if p.is_symlink() or p.is_file():
        with contextlib.suppress(FileNotFoundError):
            p.unlink()
    elif p.exists():
        shutil.rmtree(p, ignore_errors=True)


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_write(path, "wb") as fh:
        fh.write(data)


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    with atomic_write(path, "w") as fh:
        fh.write(text)


def copy_file_atomic(src: str | os.PathLike, dst: str | os.PathLike) -> None:
    """Copy ``src`` to ``dst`` in 1 MiB chunks through a temporary file (never half a copy)."""
    src = Path(src)
    try:
        fin = open(src, "rb")
    except FileNotFoundError:
        raise DataError(f"{src}: file not found") from None
    with fin, atomic_write(dst, "wb") as out:
        shutil.copyfileobj(fin, out, _CHUNK)


def make_temp_dir(parent: str | os.PathLike, name: str) -> Path:
    """A new empty staging folder in ``parent`` named like this module's temporaries.

    Use it for work that is moved into place at the end (e.g. extraction then
    rename): if the process is killed, :func:`clean_stale_temps` recognises and
    removes the folder on the next run.
    """
    parent = Path(parent)
    parent.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=_temp_prefix(name, ""), suffix=TEMP_MARKER, dir=parent))


def clean_stale_temps(root: str | os.PathLike, max_age_s: float = 7 * 24 * 3600.0,
                      recursive: bool = True) -> list[Path]:
    """Remove the temporaries that killed writers left under ``root`` (recursively by default).

    A temporary is stale when its writer ran on this host and is no longer
    alive, or (written on another host) it is older than ``max_age_s``. Live
    writers' temporaries are kept, so this is safe to call while other jobs run.
    Returns the removed paths.
    """
    root = Path(root)
    removed: list[Path] = []
    if not root.is_dir():
        return removed
    now = time.time()
    for folder, dirnames, filenames in os.walk(root):
        if not recursive and Path(folder) != root:
            break
        for name in list(dirnames) + filenames:
            m = _TEMP_RE.match(name)
            if m is None:
                continue
            p = Path(folder) / name
            try:
                age = now - p.lstat().st_mtime
            except FileNotFoundError:
                continue
            if m.group("host") == _HOST_TAG:
                stale = not _pid_alive(int(m.group("pid")))
            else:
                stale = age > max_age_s
            if stale:
                _remove_tree(p)
                removed.append(p)
                if name in dirnames:
                    dirnames.remove(name)
        if not recursive:
            dirnames.clear()
    return removed


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    # A zombie (killed, not yet reaped) is not a live writer.
    with contextlib.suppress(OSError):
        with open(f"/proc/{pid}/stat", "rb") as fh:
            if fh.read().rsplit(b")", 1)[-1].split()[0] == b"Z":
                return False
    return True


# --------------------------------------------------------------------------- devices


def resolve_device(spec: str | None = "auto", option: str = "--device") -> Any:
    """The ``torch.device`` of ``spec``; ``auto`` (or None): the first CUDA device when there is one,
    else the CPU. A string torch cannot read (``gpu``), or CUDA on a machine without it, is a
    :class:`ConfigError` naming ``option`` (torch's RuntimeError would be a traceback)."""
    import torch  # here: yopo.io is imported by commands that never need torch

    if spec in (None, "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(spec)
    except (RuntimeError, TypeError):
        raise ConfigError(f"{option} {spec}: not a torch device; use auto, cpu, cuda or cuda:N") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"{option} {spec}: CUDA is not available on this machine (use cpu or auto)")
    return dev


# --------------------------------------------------------------------------- input paths


def expand_paths(paths: Iterable[str | os.PathLike], accept: Callable[[Path], bool], *, recursive: bool,
                 empty: str, missing: str) -> list[Path]:
    """Command-line inputs as files: a file is kept as given; a folder becomes its files that
    ``accept`` keeps (sorted; with ``recursive``, those of every subfolder too).

    Temporaries of files still being written are skipped (:func:`iter_files`). A folder with no
    such file raises :class:`DataError` ``"<folder>: <empty>"``; a path that is neither raises
    ``"<path>: <missing>"``.
    """
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = [q for q in iter_files(p, recursive=recursive) if accept(q)]
            if not found:
                raise DataError(f"{p}: {empty}")
            out.extend(found)
        elif p.is_file():
            out.append(p)
        else:
            raise DataError(f"{p}: {missing}")
    return out


# --------------------------------------------------------------------------- JSON


def _json_default(obj: Any) -> Any:
    try:
        import numpy as np

        if isinstance(obj, np.generic):
            return obj.item()
        if isinstance(obj, np.ndarray):
            return obj.tolist()
    except ImportError:  # pragma: no cover
        pass
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"object of type {type(obj).__name__} is not JSON serialisable")


def _first_non_finite(obj: Any, where: str = "") -> str | None:
    """Key path of the first NaN/inf float in a JSON-like object (``None`` if all finite)."""
    try:
        import numpy as np

        if isinstance(obj, np.ndarray) and obj.dtype.kind in "fc":
            bad = np.argwhere(~np.isfinite(obj))
            return f"{where}[{','.join(map(str, bad[0]))}]" if len(bad) else None
        if isinstance(obj, np.floating):
            obj = float(obj)
    except ImportError:  # pragma: no cover
        pass
    if isinstance(obj, float):
        return None if math.isfinite(obj) else where or "<top level>"
    if isinstance(obj, dict):
        for k, v in obj.items():
            hit = _first_non_finite(v, f"{where}.{k}" if where else str(k))
            if hit:
                return hit
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            hit = _first_non_finite(v, f"{where}[{i}]")
            if hit:
                return hit
    return None


def write_json_atomic(path: str | os.PathLike, obj: Any, indent: int | None = 2) -> None:
    """Serialise ``obj`` as JSON (numpy scalars/arrays allowed) and write it atomically.

    NaN and infinity are not JSON: they raise :class:`DataError` naming the file
    and the key path, before anything is written.
    """
    try:
        text = json.dumps(obj, indent=indent, default=_json_default, allow_nan=False)
    except ValueError as exc:
        where = _first_non_finite(obj)
        raise DataError(f"{path}: {where or 'a value'}: NaN/infinity cannot be written as JSON ({exc})") from None
    except TypeError as exc:
        raise DataError(f"{path}: cannot be written as JSON ({exc})") from None
    write_text_atomic(path, text + "\n")


def read_text(path: str | os.PathLike, what: str = "file", error: type[YopoError] | None = None) -> str:
    """The UTF-8 text of ``path``. A missing, unreadable or non-UTF-8 file, or a folder, raises
    ``error`` (default :class:`DataError`) naming it and saying what it should be (``what``)."""
    err = error or DataError
    try:
        with open(path, encoding="utf-8") as fh:
            return fh.read()
    except FileNotFoundError:
        raise err(f"{path}: {what} not found") from None
    except IsADirectoryError:
        raise err(f"{path}: is a folder, expected a {what}") from None
    except PermissionError:
        raise err(f"{path}: permission denied (cannot read the {what})") from None
    except UnicodeDecodeError as exc:
        raise err(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except OSError as exc:  # e.g. NotADirectoryError: a file used as a folder in the path
        raise err(f"{path}: cannot read the {what} ({exc.strerror or exc})") from None


def read_json(path: str | os.PathLike) -> Any:
    """Read a JSON file; a missing, unreadable or malformed file raises :class:`DataError` naming it.

    Strict JSON, the counterpart of :func:`write_json_atomic`: ``NaN`` / ``Infinity`` (which
    Python's json module reads by default but the writer refuses) and a key repeated in one
    object (json keeps the last silently) are errors naming the file and the key.
    """
    path = Path(path)

    def refuse_constant(name: str) -> Any:
        raise DataError(f"{path}: {name} is not valid JSON (NaN and infinity are not JSON numbers)")

    def unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for key, value in pairs:
            if key in out:
                raise DataError(f"{path}: duplicate key {key!r} in a JSON object (which value is meant?)")
            out[key] = value
        return out

    text = read_text(path, "JSON file")
    try:
        return json.loads(text, parse_constant=refuse_constant, object_pairs_hook=unique_keys)
    except json.JSONDecodeError as exc:
        raise DataError(f"{path}: not valid JSON ({exc})") from None


# --------------------------------------------------------------------------- checksums


_DIGEST_BY_LENGTH = {32: "md5", 40: "sha1", 64: "sha256", 128: "sha512"}


def file_digest(path: str | os.PathLike, algorithm: str = "sha256", chunk_size: int = _CHUNK) -> str:
    """Hex digest of a file, read in chunks (constant memory for any file size)."""
    path = Path(path)
    try:
        h = hashlib.new(algorithm)
    except (ValueError, TypeError):
        raise ConfigError(f"{path}: unsupported hash algorithm {algorithm!r} (md5, sha1, sha256, sha512, ...)") \
            from None
    try:
        with open(path, "rb") as fh:
            while chunk := fh.read(chunk_size):
                h.update(chunk)
    except FileNotFoundError:
        raise DataError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise DataError(f"{path}: is a folder, expected a file to checksum") from None
    except PermissionError:
        raise DataError(f"{path}: permission denied") from None
    return h.hexdigest()


def verify_checksum(path: str | os.PathLike, expected: str, algorithm: str | None = None) -> str:
    """Check a file against ``expected`` (hex, optionally ``"sha256:<hex>"``); return the digest.

    The algorithm is taken from the prefix, from ``algorithm``, or from the length
    of the hex digest (32 md5, 40 sha1, 64 sha256). A mismatch raises
    :class:`DataError` naming the file and both digests.
    """
    path = Path(path)
    exp = expected.strip().lower()
    if ":" in exp:
        algorithm, exp = exp.split(":", 1)
    algorithm = algorithm or _DIGEST_BY_LENGTH.get(len(exp))
    if algorithm is None or not re.fullmatch(r"[0-9a-f]+", exp):
        raise ConfigError(f"{path}: expected checksum {expected!r} is not a md5/sha1/sha256/sha512 hex digest")
    try:
        digits = hashlib.new(algorithm).digest_size * 2
    except (ValueError, TypeError):
        raise ConfigError(f"{path}: expected checksum {expected!r}: unsupported hash algorithm {algorithm!r}") from None
    if len(exp) != digits:  # a typo in the expected value, not a corrupt file: do not ask to delete it
        raise ConfigError(f"{path}: expected checksum {expected!r} has {len(exp)} hex digits, "
                          f"a {algorithm} digest has {digits}")
    actual = file_digest(path, algorithm)
    if actual != exp:
        raise DataError(
            f"{path}: checksum mismatch ({algorithm}: expected {exp}, got {actual}); "
            "the file is corrupt or incomplete, delete it and download again"
        )
    return actual


# --------------------------------------------------------------------------- restricted unpickling
#
# Refusing globals is not enough: numpy's pickle hooks trust the file. ``ndarray(shape)``,
# ``_reconstruct(ndarray, shape)`` and ``scalar(dtype)`` allocate whatever a 100-byte file asks
# for; ``ndarray.__setstate__`` of an object array reads past the end of a list shorter than
# its shape (a crash, or arbitrary objects); and a dtype's state can put a field outside the
# item or mark plain bytes as object pointers. So the numpy callables are wrapped, and the
# BUILD step (``__setstate__``) is checked: it is allowed on a fresh empty array and on a dtype
# not yet used, and the resulting layout must be one numpy's own constructor accepts.


def _safe_bytearray(*args: Any) -> bytearray:
    # bytearray(10**12) would allocate a terabyte: only the from-bytes form pickles use.
    if len(args) == 1 and isinstance(args[0], int):
        raise pickle.UnpicklingError("bytearray(<int>) is not allowed")
    return bytearray(*args)


def _safe_bytes(*args: Any) -> bytes:
    # Protocols 0-2 write b'' as bytes() (an empty array's data); bytes(10**12) is refused as above.
    if len(args) == 1 and isinstance(args[0], int):
        raise pickle.UnpicklingError("bytes(<int>) is not allowed")
    return bytes(*args)


def _from_items(kind: type) -> Callable[..., Any]:
    # A function, not the class itself: NEWOBJ calls cls.__new__, and frozenset.__new__ would
    # consume its argument unchecked. Pickles pass the items; a range would fill memory.
    def make(*args: Any) -> Any:
        if any(isinstance(a, range) for a in args):
            raise pickle.UnpicklingError(f"{kind.__name__}(range(...)) is not allowed")
        return kind(*args)

    return make


_SAFE_SET, _SAFE_FROZENSET = _from_items(set), _from_items(frozenset)


def _numpy(module: str, name: str) -> Callable[[], Any]:
    # numpy 1.x pickles say numpy.core, numpy 2.x numpy._core; resolve to whichever exists
    # (importing the numpy.core shim under numpy 2 would print a DeprecationWarning).
    def get() -> Any:
        for mod in (module.replace("numpy.core", "numpy._core"), module):
            with contextlib.suppress(ImportError, AttributeError):
                return getattr(importlib.import_module(mod), name)
        raise pickle.UnpicklingError(f"{module}.{name} is not available in this numpy")

    return get


_np_reconstruct = _numpy("numpy.core.multiarray", "_reconstruct")
_np_scalar = _numpy("numpy.core.multiarray", "scalar")
_np_frombuffer = _numpy("numpy.core.numeric", "_frombuffer")


def _ndarray_placeholder(*args: Any, **kwargs: Any) -> Any:
    """What a pickle gets for ``numpy.ndarray``: calling it is refused (``ndarray((2**31,))`` would
    allocate 2 GiB from a tiny file); as the first argument of ``_reconstruct`` it means ndarray."""
    raise pickle.UnpicklingError("numpy.ndarray(<shape>) is not allowed (numpy pickles use _reconstruct)")


def _is_shape(shape: Any) -> bool:
    return isinstance(shape, tuple) and all(type(n) is int and n >= 0 for n in shape)


# NPY_ITEM_REFCOUNT | NPY_LIST_PICKLE | NPY_ITEM_IS_POINTER | NPY_NEEDS_INIT | NPY_NEEDS_PYAPI:
# the dtype flags that say "these bytes are object pointers"; a state may not invent them.
_DTYPE_OBJECT_FLAGS = 0x1F


def _check_dtype(dt: Any) -> None:
    """Refuse a dtype (just given its pickled state) whose layout numpy's constructor would not make."""
    import numpy as np

    try:
        if dt.fields is not None:
            names = list(dt.names or ())
            titles = [dt.fields[n][2] if len(dt.fields[n]) > 2 else None for n in names]
            spec: dict[str, Any] = {"names": names, "formats": [dt.fields[n][0] for n in names],
                                    "offsets": [dt.fields[n][1] for n in names], "itemsize": dt.itemsize}
            if any(t is not None for t in titles):
                spec["titles"] = titles
            rebuilt = np.dtype(spec)  # refuses fields outside the item and overlapping objects
        elif dt.subdtype is not None:
            rebuilt = np.dtype(dt.subdtype)
        else:
            rebuilt = np.dtype(dt.str)
    except (TypeError, ValueError, KeyError, IndexError) as exc:
        raise pickle.UnpicklingError(f"numpy dtype with an invalid layout is not allowed ({exc})") from None
    if (rebuilt != dt or rebuilt.itemsize != dt.itemsize or set(rebuilt.fields or ()) != set(dt.fields or ())
            or (rebuilt.flags & _DTYPE_OBJECT_FLAGS) != (dt.flags & _DTYPE_OBJECT_FLAGS)):
        raise pickle.UnpicklingError(f"numpy dtype {dt} with an inconsistent layout or flags is not allowed")


def _check_array_state(array: Any, state: Any) -> None:
    """Refuse an ndarray ``__setstate__`` that numpy would not check itself."""
    import numpy as np

    if array.size:
        raise pickle.UnpicklingError("setting the state of a numpy array that holds data is not allowed")
    if not isinstance(state, tuple) or len(state) not in (4, 5) or not _is_shape(state[-4]):
        raise pickle.UnpicklingError("numpy array state of an unexpected form is not allowed")
    shape, dtype, _fortran, data = state[-4:]
    count = math.prod(shape)
    if isinstance(dtype, np.dtype):
        # numpy copies an object array's items from the list without checking its length
        if dtype.hasobject and (not isinstance(data, list) or len(data) != count):
            have = len(data) if isinstance(data, list) else type(data).__name__
            raise pickle.UnpicklingError(f"object array of shape {shape} with {have} items is not allowed")
        if dtype.itemsize == 0 and count:  # no bytes to check: any number of elements
            raise pickle.UnpicklingError(f"array of shape {shape} with zero-size items is not allowed")


def _latin1_encode(text: str, encoding: str = "latin1") -> bytes:
    # Only the latin-1 round trip numpy uses; other codecs (zlib, ...) are refused.
    if encoding.lower().replace("-", "").replace("_", "") not in ("latin1", "iso88591", "l1"):
        raise pickle.UnpicklingError(f"_codecs.encode with codec {encoding!r} is not allowed")
    return text.encode("latin1")


def _dotted(module: str, name: str) -> str:
    return f"{module}.{name}"


def _py3_name(dotted: str) -> str:
    """``commands.Popen`` (a protocol-2 pickle's Python 2 spelling) -> ``subprocess.Popen``."""
    module, _, name = dotted.rpartition(".")
    module, name = _compat_pickle.NAME_MAPPING.get((module, name), (module, name))
    return _dotted(_compat_pickle.IMPORT_MAPPING.get(module, module), name)


class _RestrictedUnpickler(pickle._Unpickler):
    """Result-pickle loader: an allowlist of globals, numpy's hooks wrapped, BUILD checked.

    Built on ``pickle._Unpickler``, the pure-Python reference implementation (about 0.2 ms per
    result pickle, against 0.05 ms for the C one), because only its BUILD opcode can be
    intercepted (its ``dispatch`` table); array data are single byte strings either way.
    """

    dispatch = dict(pickle._Unpickler.dispatch)

    def __init__(self, file: IO[bytes], source: str) -> None:
        super().__init__(file, encoding="latin1")
        self._source = source
        self._final: dict[int, Any] = {}  # dtypes whose layout numpy has used (kept alive: ids stay unique)

    def _finalise(self, *dtypes: Any) -> None:
        import numpy as np

        for dt in dtypes:
            if isinstance(dt, np.dtype):
                self._final[id(dt)] = dt

    def _reconstruct(self, subtype: Any, shape: Any, dtype: Any) -> Any:
        import numpy as np

        # numpy writes _reconstruct(ndarray, (0,), 'b') and the real shape and data in the state
        if subtype is not _ndarray_placeholder:
            raise pickle.UnpicklingError(f"numpy _reconstruct of {subtype!r} is not allowed")
        if not _is_shape(shape) or math.prod(shape) != 0:
            raise pickle.UnpicklingError(f"numpy _reconstruct with shape {shape!r} is not allowed "
                                         "(numpy pickles an empty array and sets its data from the file)")
        self._finalise(dtype)
        return _np_reconstruct()(np.ndarray, shape, dtype)

    def _frombuffer(self, buf: Any, dtype: Any, shape: Any, order: str = "C") -> Any:
        if type(buf) not in (bytes, bytearray):  # a view of an array could outlive that array's data
            raise pickle.UnpicklingError(f"numpy _frombuffer of a {type(buf).__name__} is not allowed")
        self._finalise(dtype)
        return _np_frombuffer()(buf, dtype, shape, order)

    def _scalar(self, dtype: Any, *data: Any) -> Any:
        if len(data) != 1:  # scalar(dtype) allocates dtype.itemsize bytes (a 'V2000000000': 2 GB)
            raise pickle.UnpicklingError("numpy scalar without its data is not allowed")
        self._finalise(dtype)
        return _np_scalar()(dtype, *data)

    def _dtype(self, obj: Any, align: Any = False, _copy: Any = True) -> Any:
        import numpy as np

        # numpy pickles name the type ('<f8', 'V12'); fields come in the (checked) BUILD state. A
        # spec of other dtypes could hold one whose state changes after this layout is checked.
        if not isinstance(obj, str):
            raise pickle.UnpicklingError(f"numpy.dtype({type(obj).__name__}) is not allowed")
        return np.dtype(obj, bool(align), True)  # always a copy: a BUILD must not touch numpy's shared dtypes

    # Globals a numeric result pickle legitimately needs (numpy arrays, dtypes, scalars).
    _ALLOWED: dict[tuple[str, str], Callable[["_RestrictedUnpickler"], Any]] = {
        ("numpy.core.multiarray", "_reconstruct"): lambda u: u._reconstruct,
        ("numpy._core.multiarray", "_reconstruct"): lambda u: u._reconstruct,
        ("numpy.core.multiarray", "scalar"): lambda u: u._scalar,
        ("numpy._core.multiarray", "scalar"): lambda u: u._scalar,
        ("numpy.core.numeric", "_frombuffer"): lambda u: u._frombuffer,
        ("numpy._core.numeric", "_frombuffer"): lambda u: u._frombuffer,
        ("numpy", "ndarray"): lambda u: _ndarray_placeholder,
        ("numpy", "dtype"): lambda u: u._dtype,
        ("builtins", "set"): lambda u: _SAFE_SET,
        ("builtins", "frozenset"): lambda u: _SAFE_FROZENSET,
        ("builtins", "complex"): lambda u: complex,
        ("builtins", "slice"): lambda u: slice,
        ("builtins", "range"): lambda u: range,
        ("builtins", "bytearray"): lambda u: _safe_bytearray,
        ("builtins", "bytes"): lambda u: _safe_bytes,
        ("collections", "OrderedDict"): lambda u: __import__("collections").OrderedDict,
        # numpy arrays pickled with protocol <= 2 carry their raw bytes as latin-1 text.
        ("_codecs", "encode"): lambda u: _latin1_encode,
    }

    def find_class(self, module: str, name: str) -> Any:
        # Protocol <= 2 pickles (and Python 2 ones) use Python 2 names such as __builtin__.set.
        module, name = _compat_pickle.NAME_MAPPING.get((module, name), (module, name))
        module = _compat_pickle.IMPORT_MAPPING.get(module, module)
        get = self._ALLOWED.get((module, name))
        if get is not None:
            return get(self)
        raise UnsafeFileError(
            f"{self._source}: refused to unpickle global {_dotted(module, name)} "
            "(result pickles may contain only numpy arrays/dtypes, builtin containers and scalars)"
        )

    def persistent_load(self, pid: Any) -> Any:
        raise UnsafeFileError(f"{self._source}: refused a persistent reference {str(pid)[:60]!r} in a result pickle")

    def load_build(self) -> None:
        import numpy as np

        inst, state = self.stack[-2], self.stack[-1]
        if isinstance(inst, np.dtype):
            if self._final.get(id(inst)) is inst:
                raise pickle.UnpicklingError("changing the state of a numpy dtype already in use is not allowed")
            super().load_build()
            _check_dtype(inst)
            self._finalise(inst, *(f[0] for f in (inst.fields or {}).values()), *(inst.subdtype or ())[:1])
        elif isinstance(inst, np.ndarray):
            _check_array_state(inst, state)
            self._finalise(state[-3])
            super().load_build()
        else:  # e.g. a wrapper function's __dict__: only numpy's own objects have a pickled state
            raise pickle.UnpicklingError(f"setting the state of a {type(inst).__name__} is not allowed")

    dispatch[pickle.BUILD[0]] = load_build


def safe_load_pickle(path: str | os.PathLike) -> Any:
    """Unpickle ``path`` allowing only numpy arrays/dtypes, builtin containers and scalars.

    Raises :class:`UnsafeFileError` naming the file and the refused global (or
    persistent reference), and :class:`DataError` for a missing, truncated or
    malformed file, or one whose numpy data would allocate memory the file does not
    hold or are inconsistent (numpy itself does not check). Nothing in the file runs:
    a refused global is never imported.
    """
    path = Path(path)
    try:
        fh = open(path, "rb")
    except FileNotFoundError:
        raise DataError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise DataError(f"{path}: is a folder, expected a pickle file") from None
    with fh:
        try:
            return _RestrictedUnpickler(fh, str(path)).load()
        except UnsafeFileError:
            raise
        except Exception as exc:  # truncated, not a pickle, or a refused call
            raise DataError(f"{path}: not a readable pickle ({type(exc).__name__}: {exc})") from None


# --------------------------------------------------------------------------- checkpoints

# Extra globals allowed in checkpoints besides torch's weights_only set.
CHECKPOINT_ALLOWED_GLOBALS: tuple[Any, ...] = (argparse.Namespace,)

_TORCH_GLOBAL_RE = re.compile(r"GLOBAL ([\w.]+)")


def safe_torch_load(path: str | os.PathLike, map_location: Any = "cpu") -> Any:
    """``torch.load(weights_only=True)`` with an explicit allowlist (``argparse.Namespace``).

    Official DINO checkpoints hold their training arguments as an
    ``argparse.Namespace``; anything else beyond tensors and containers is
    refused with :class:`UnsafeFileError` naming the file and the global. A
    missing, truncated or corrupt file raises :class:`DataError` naming it.
    """
    import torch

    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: checkpoint not found")
    try:
        with torch.serialization.safe_globals(list(CHECKPOINT_ALLOWED_GLOBALS)):
            return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        text = str(exc)
        if "Weights only load failed" not in text:
            raise DataError(f"{path}: not a readable checkpoint ({_one_line(text)})") from None
        m = _TORCH_GLOBAL_RE.search(text)
        allowed = _allowed_checkpoint_names()
        names = [g for g in map(_py3_name, _checkpoint_globals(path)) if g not in allowed]
        if not names and m:  # torch names builtins without their module
            names = [_py3_name(m.group(1) if "." in m.group(1) else f"builtins.{m.group(1)}")]
        if names:
            raise UnsafeFileError(
                f"{path}: refused to load checkpoint: disallowed global {names[0]} "
                "(checkpoints may hold only tensors, containers, scalars and argparse.Namespace)"
            ) from None
        detail = next((ln.strip() for ln in text.splitlines()[1:] if ln.strip() and "weights_only" not in ln), text)
        raise DataError(f"{path}: not a readable checkpoint (weights-only loader: {_one_line(detail)})") from None
    except YopoError:
        raise
    except Exception as exc:  # truncated zip, not a checkpoint at all, ...
        raise DataError(
            f"{path}: not a readable checkpoint (truncated or corrupt; {type(exc).__name__}: {_one_line(str(exc))})"
        ) from None


def _allowed_checkpoint_names() -> set[str]:
    import torch

    names = {f"{g.__module__}.{g.__qualname__}" for g in CHECKPOINT_ALLOWED_GLOBALS}
    with contextlib.suppress(Exception):
        names |= {f"{g.__module__}.{g.__qualname__}" for g in torch.serialization.get_safe_globals() if not isinstance(g, tuple)}
    with contextlib.suppress(Exception):
        from torch import _weights_only_unpickler as wou

        names |= set(wou._get_allowed_globals())
    return names


def pickle_globals(data: bytes) -> list[str]:
    """The ``module.name`` globals a pickle refers to, found without running it.

    Reads the opcodes only (``GLOBAL``, ``INST``, ``STACK_GLOBAL`` with the two
    strings pushed before it); used to name what a loader refused.
    """
    found: list[str] = []
    strings: list[str] = []
    memo: dict[int, Any] = {}
    last: Any = None
    try:
        for op, arg, _pos in pickletools.genops(data):
            if op.name in ("GLOBAL", "INST"):
                found.append(".".join(str(arg).split(" ", 1)))
            elif op.name == "STACK_GLOBAL" and len(strings) >= 2:
                found.append(f"{strings[-2]}.{strings[-1]}")
            if isinstance(arg, str) and op.name in ("SHORT_BINUNICODE", "BINUNICODE", "BINUNICODE8", "UNICODE", "STRING", "BINSTRING", "SHORT_BINSTRING"):
                strings.append(arg)
                last = arg
            elif op.name in ("MEMOIZE",):
                memo[len(memo)] = last
            elif op.name in ("PUT", "BINPUT", "LONG_BINPUT"):
                memo[arg] = last
            elif op.name in ("GET", "BINGET", "LONG_BINGET") and isinstance(memo.get(arg), str):
                strings.append(memo[arg])
                last = memo[arg]
            else:
                last = None
    except Exception:  # truncated: report what was seen
        pass
    return list(dict.fromkeys(found))


def _checkpoint_globals(path: Path) -> list[str]:
    """Globals in a checkpoint's pickle (zip format: ``*/data.pkl``; legacy: the file itself)."""
    try:
        if zipfile.is_zipfile(path):
            with zipfile.ZipFile(path) as zf:
                name = next((n for n in zf.namelist() if n.endswith("data.pkl")), None)
                return pickle_globals(zf.read(name)) if name else []
        with open(path, "rb") as fh:
            data = fh.read(64 << 20)
        out: list[str] = []
        buf = io.BytesIO(data)
        while buf.tell() < len(data):  # legacy files are several pickles back to back
            start = buf.tell()
            out += pickle_globals(data[start:])
            try:
                for _ in pickletools.genops(buf):
                    pass
            except Exception:
                break
            if buf.tell() == start:
                break
        return out
    except Exception:
        return []


def _one_line(text: str, limit: int = 300) -> str:
    line = " ".join(text.split())
    return line if len(line) <= limit else line[: limit - 3] + "..."


# --------------------------------------------------------------------------- safe extraction


@dataclass(slots=True)
class _Member:
    """One archive member, reduced to what extraction needs."""

    name: str  # as stored in the archive
    parts: tuple[str, ...]  # normalised path components below dest
    kind: str  # "dir" | "file" | "symlink" | "hardlink"
    size: int = 0
    mode: int | None = None  # permission bits as stored (None: default)
    linkname: str = ""
    link_parts: tuple[str, ...] = ()  # normalised link target below dest
    ref: Any = None  # ZipInfo / TarInfo


def _split(name: str) -> list[str]:
    return [p for p in name.replace("\\", "/").split("/") if p not in ("", ".")]


def _member_parts(archive: Path, name: str) -> tuple[str, ...]:
    if "\x00" in name:
        raise UnsafeFileError(f"{archive}: member {name!r} has a NUL byte in its name")
    if not name or name.startswith(("/", "\\")) or re.match(r"^[A-Za-z]:", name):
        raise UnsafeFileError(f"{archive}: member {name!r} has an absolute path")
    parts = _split(name)
    if ".." in parts:
        raise UnsafeFileError(f"{archive}: member {name!r} escapes the destination with '..'")
    return tuple(parts)


def _file_mode(mode: int | None) -> int:
    """Permission bits as tarfile's ``filter='data'`` sets them for regular files."""
    if not mode:
        return _DEFAULT_FILE_MODE
    mode &= 0o755  # no setuid/setgid/sticky, no group/other write
    if not mode & 0o100:
        mode &= ~0o111
    return mode | 0o600


def _zip_members(archive: Path, zf: zipfile.ZipFile) -> list[_Member]:
    out = []
    for info in zf.infolist():
        parts = _member_parts(archive, info.filename)
        unix = info.external_attr >> 16 if info.create_system == 3 else 0
        ftype = stat.S_IFMT(unix)
        if ftype in (stat.S_IFCHR, stat.S_IFBLK, stat.S_IFIFO, stat.S_IFSOCK):
            raise UnsafeFileError(f"{archive}: member {info.filename!r} is a device file, FIFO or socket")
        if ftype == stat.S_IFLNK:
            if info.file_size > 4096:
                raise UnsafeFileError(f"{archive}: member {info.filename!r} is a symbolic link with an oversized target")
            target = zf.read(info).decode("utf-8", "surrogateescape")
            out.append(_Member(info.filename, parts, "symlink", linkname=target, ref=info))
        elif info.is_dir() or ftype == stat.S_IFDIR:
            out.append(_Member(info.filename, parts, "dir", ref=info))
        else:
            out.append(_Member(info.filename, parts, "file", info.file_size, stat.S_IMODE(unix) or None, ref=info))
    return out


def _tar_members(archive: Path, tf: tarfile.TarFile) -> list[_Member]:
    out = []
    for m in tf.getmembers():
        parts = _member_parts(archive, m.name)
        if m.isdev() or m.isfifo():
            raise UnsafeFileError(f"{archive}: member {m.name!r} is a device file or FIFO")
        if m.issym():
            out.append(_Member(m.name, parts, "symlink", linkname=m.linkname, ref=m))
        elif m.islnk():
            out.append(_Member(m.name, parts, "hardlink", linkname=m.linkname, ref=m))
        elif m.isdir():
            out.append(_Member(m.name, parts, "dir", ref=m))
        elif m.isfile():
            out.append(_Member(m.name, parts, "file", m.size, m.mode, ref=m))
        else:
            raise UnsafeFileError(f"{archive}: member {m.name!r} has an unsupported type {m.type!r}")
    return out


def path_inside(root: Path, p: Path) -> bool:
    """Whether the (resolved) path ``p`` is ``root`` or below it."""
    return p == root or root in p.parents


def _check_plan(archive: Path, dest: Path, members: list[_Member]) -> None:
    """Refuse the whole archive if any member could write or point outside ``dest``.

    Links are checked against the archive's own links (lexically, so that a chain
    like ``d/l1 -> ..``, ``d/l2 -> l1/..`` is caught before anything exists on disk)
    and against what already exists under ``dest`` (``resolve`` follows real links).
    """
    symlinks = {m.parts for m in members if m.kind == "symlink"}
    files_so_far: set[tuple[str, ...]] = set()
    kinds: dict[tuple[str, ...], str] = {}
    resolved: dict[tuple[str, ...], Path] = {}

    def on_disk(parts: tuple[str, ...]) -> Path:
        # Where ``parts`` lands given what already exists under dest (links followed); the
        # parent is resolved once per folder, not once per member.
        parent = parts[:-1]
        if parent not in resolved:
            resolved[parent] = dest.joinpath(*parent).resolve()
        return resolved[parent] / parts[-1] if parts else dest
    for m in members:
        if not m.parts and m.kind != "dir":
            raise UnsafeFileError(f"{archive}: member {m.name!r} would replace the destination folder itself")
        previous = kinds.setdefault(m.parts, m.kind)
        if previous != m.kind and "symlink" in (previous, m.kind):
            raise UnsafeFileError(f"{archive}: member {m.name!r} appears both as a symbolic link and as a {previous if m.kind == 'symlink' else m.kind}")
        for i in range(1, len(m.parts)):
            if m.parts[:i] in symlinks:
                raise UnsafeFileError(
                    f"{archive}: member {m.name!r} would be written through the symbolic link {'/'.join(m.parts[:i])!r}"
                )
        landing = on_disk(m.parts)
        if m.kind == "dir" or landing.is_symlink():  # an existing link in its place: refuse if it leads out
            landing = landing.resolve()
        if not path_inside(dest, landing):
            raise UnsafeFileError(f"{archive}: member {m.name!r} resolves outside {dest} (through an existing link)")
        if m.kind == "symlink":
            if not m.linkname or m.linkname.startswith(("/", "\\")) or re.match(r"^[A-Za-z]:", m.linkname):
                raise UnsafeFileError(f"{archive}: link {m.name!r} -> {m.linkname!r} points to an absolute path")
            stack = list(m.parts[:-1])
            comps = _split(m.linkname)
            for j, comp in enumerate(comps):
                if tuple(stack) in symlinks and stack:
                    raise UnsafeFileError(
                        f"{archive}: link {m.name!r} -> {m.linkname!r} goes through the symbolic link {'/'.join(stack)!r}"
                    )
                if comp == "..":
                    if not stack:
                        raise UnsafeFileError(f"{archive}: link {m.name!r} -> {m.linkname!r} points outside {dest}")
                    stack.pop()
                else:
                    stack.append(comp)
            m.link_parts = tuple(stack)
            if not path_inside(dest, dest.joinpath(*m.parts[:-1], m.linkname).resolve()):
                raise UnsafeFileError(f"{archive}: link {m.name!r} -> {m.linkname!r} points outside {dest}")
        elif m.kind == "hardlink":
            if not m.linkname or m.linkname.startswith(("/", "\\")) or re.match(r"^[A-Za-z]:", m.linkname):
                raise UnsafeFileError(f"{archive}: hard link {m.name!r} -> {m.linkname!r} points to an absolute path")
            target = _split(m.linkname)
            if ".." in target:
                raise UnsafeFileError(f"{archive}: hard link {m.name!r} -> {m.linkname!r} points outside {dest}")
            if tuple(target) not in files_so_far:
                raise UnsafeFileError(
                    f"{archive}: hard link {m.name!r} -> {m.linkname!r} does not point to a regular file earlier in the archive"
                )
            m.link_parts = tuple(target)
        if m.kind in ("file", "hardlink"):
            files_so_far.add(m.parts)
    if isinstance(members[0].ref if members else None, tarfile.TarInfo):
        # Belt and braces: the standard library's own 'data' filter must agree.
        for m in members:
            try:
                tarfile.data_filter(m.ref, str(dest))
            except tarfile.FilterError as exc:
                raise UnsafeFileError(f"{archive}: member {m.name!r} refused by the 'data' filter ({exc})") from None


def _archive_kind(archive: Path) -> str:
    try:
        with open(archive, "rb") as fh:
            head = fh.read(512)
    except FileNotFoundError:
        raise DataError(f"{archive}: archive not found") from None
    except IsADirectoryError:
        raise DataError(f"{archive}: is a folder, expected an archive") from None
    if head[:4] in (b"PK\x03\x04", b"PK\x05\x06", b"PK\x07\x08"):
        return "zip"
    if head[:2] == b"\x1f\x8b" or head[:3] == b"BZh" or head[:6] == b"\xfd7zXZ\x00" or head[257:262] == b"ustar":
        return "tar"
    if tarfile.is_tarfile(archive):
        return "tar"
    if zipfile.is_zipfile(archive):
        return "zip"
    raise DataError(f"{archive}: not a zip or tar archive (or truncated)")


def _free_bytes(p: Path) -> int:
    while not p.exists():
        p = p.parent
    return shutil.disk_usage(p).free


def list_archive(archive: str | os.PathLike) -> list[str]:
    """Member names of a zip or tar archive (after the same safety checks as :func:`safe_extract`)."""
    archive = Path(archive)
    with _open_archive(archive) as (kind, handle):
        members = _zip_members(archive, handle) if kind == "zip" else _tar_members(archive, handle)
        _check_plan(archive, archive.resolve().parent / f".{archive.name}.yopo-list-check", members)
    return [m.name for m in members]


@contextlib.contextmanager
def _open_archive(archive: Path) -> Iterator[tuple[str, Any]]:
    kind = _archive_kind(archive)
    try:
        handle = zipfile.ZipFile(archive) if kind == "zip" else tarfile.open(archive)
    except (zipfile.BadZipFile, tarfile.TarError, EOFError, OSError, ValueError) as exc:
        raise DataError(f"{archive}: corrupt or truncated archive ({type(exc).__name__}: {exc})") from None
    with handle:
        try:
            yield kind, handle
        except YopoError:
            raise
        except (zipfile.BadZipFile, tarfile.TarError, EOFError, ValueError, RuntimeError, NotImplementedError) as exc:
            raise DataError(f"{archive}: corrupt or truncated archive ({type(exc).__name__}: {exc})") from None
        except OSError as exc:
            if exc.errno in _DISK_FULL_ERRNOS:
                raise _disk_full(archive, exc) from exc
            if exc.errno is None or isinstance(exc, (zipfile.BadZipFile,)):
                raise DataError(f"{archive}: corrupt or truncated archive ({type(exc).__name__}: {exc})") from None
            raise DataError(f"{archive}: extraction failed ({type(exc).__name__}: {exc})") from None
        except Exception as exc:  # zlib.error, lzma.LZMAError, gzip.BadGzipFile (an OSError), ...
            raise DataError(f"{archive}: corrupt or truncated archive ({type(exc).__name__}: {exc})") from None


def safe_extract(
    archive: str | os.PathLike,
    dest: str | os.PathLike,
    progress: bool = False,
) -> list[Path]:
    """Extract a zip or tar archive into ``dest``, refusing unsafe members.

    Refused with :class:`UnsafeFileError`, before anything is written (not even
    ``dest`` is created): absolute paths, ``..`` components, members written
    through a link, symbolic links pointing outside ``dest`` (also through
    chains of links), hard links to anything but an earlier regular member,
    device files, FIFOs and sockets. Permissions follow tarfile's
    ``filter='data'`` (no setuid/setgid, no group/other write); ownership and
    timestamps are not restored.

    Data is streamed in 1 MiB chunks (memory does not grow with the archive);
    each file is written to a temporary and renamed, and the zip CRC is checked
    while streaming. If the archive turns out corrupt midway (or the disk fills)
    every file and folder this call created is removed again and
    :class:`DataError` (or :class:`DiskFullError`) is raised, so nothing partial
    remains in a new ``dest``; files that already existed in ``dest`` and were
    replaced before the failure keep their new content (extract into a fresh
    folder, e.g. :func:`make_temp_dir`, and rename it to keep the old tree intact).
    An archive that does not fit the free space is refused up front.
    Returns the extracted files and links, in archive order.
    """
    archive = Path(archive)
    dest_given = Path(dest)
    dest = dest_given.resolve()
    with _open_archive(archive) as (kind, handle):
        members = _zip_members(archive, handle) if kind == "zip" else _tar_members(archive, handle)
        _check_plan(archive, dest, members)
        need = sum(m.size for m in members if m.kind == "file")
        free = _free_bytes(dest)
        if need > free:
            raise DiskFullError(
                errno.ENOSPC,
                f"{archive}: extracting needs {need / 1e9:.2f} GB but only {free / 1e9:.2f} GB are free under {dest_given}",
            )
        return _extract_plan(archive, dest, kind, handle, members, progress)


def _extract_plan(archive: Path, dest: Path, kind: str, handle: Any, members: list[_Member], progress: bool) -> list[Path]:
    created_files: list[Path] = []
    created_dirs: list[Path] = []
    written: list[Path] = []

    def makedirs(d: Path) -> None:
        missing = []
        while not d.exists() and not d.is_symlink():
            missing.append(d)
            d = d.parent
        for p in reversed(missing):
            p.mkdir()
            created_dirs.append(p)

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=sum(m.size for m in members), unit="B", unit_scale=True, desc=f"extract {archive.name}")
    try:
        makedirs(dest)
        for m in members:
            target = dest.joinpath(*m.parts)
            if m.kind == "dir":
                makedirs(target)
                continue
            makedirs(target.parent)
            existed = target.exists() or target.is_symlink()
            if m.kind == "file":
                src = handle.open(m.ref) if kind == "zip" else handle.extractfile(m.ref)
                with src, atomic_write(target, "wb", fsync=False) as out:
                    os.fchmod(out.fileno(), _file_mode(m.mode))
                    while chunk := src.read(_CHUNK):
                        out.write(chunk)
                        if bar is not None:
                            bar.update(len(chunk))
            elif m.kind == "symlink":
                _replace_with(target, lambda tmp: os.symlink(m.linkname, tmp))
            else:  # hard link to an earlier regular member: link, or copy where links are not possible
                source = dest.joinpath(*m.link_parts)

                def link_or_copy(tmp: str, source: Path = source) -> None:
                    try:
                        os.link(source, tmp)
                    except OSError:
                        shutil.copy2(source, tmp)

                _replace_with(target, link_or_copy)
            if not existed:
                created_files.append(target)
            written.append(target)
        sync_filesystem(dest)  # one flush for the whole archive instead of an fsync per member
    except BaseException:
        for p in reversed(created_files):
            with contextlib.suppress(OSError):
                p.unlink()
        for d in reversed(created_dirs):
            with contextlib.suppress(OSError):
                d.rmdir()
        raise
    finally:
        if bar is not None:
            bar.close()
    return written


def _replace_with(target: Path, make: Callable[[str], None]) -> None:
    """Create a link (or copy) under a temporary name, then rename it over ``target``."""
    tmp = tempfile.mktemp(prefix=_temp_prefix(target.name, ""), suffix=TEMP_MARKER, dir=target.parent)
    try:
        make(tmp)
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def iter_files(root: str | os.PathLike, pattern: str = "*", recursive: bool = True) -> Iterable[Path]:
    """Files under ``root`` (or, without ``recursive``, directly in it) matching ``pattern``, sorted,
    skipping this module's temporaries."""
    root = Path(root)
    found = root.rglob(pattern) if recursive else root.glob(pattern)
    return sorted(p for p in found if p.is_file() and not is_temp_name(p.name))
