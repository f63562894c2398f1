"""Safe file I/O: atomic writes, restricted unpickling, safe archive extraction.

Users evaluate result pickles from other groups, load checkpoints from release
pages and extract large archives. Everything here guarantees two things:
nothing half-written is ever visible under its final name, and data files
cannot execute code.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import pickle
import stat
import tarfile
import tempfile
import zipfile
from pathlib import Path
from typing import IO, Any, Iterator


class YopoError(Exception):
    """Base class of the errors the CLI reports as a one-line message (exit code 2)."""


class ConfigError(YopoError):
    """A params file or command-line value is invalid (the message names the key)."""


class DataError(YopoError):
    """An input data file is missing, malformed or inconsistent (the message names file and field)."""


class UnsafeFileError(YopoError):
    """A pickle, checkpoint or archive tried to do something a data file must not do."""


# --------------------------------------------------------------------------- atomic writes


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "wb") -> Iterator[IO[Any]]:
    """Open a temporary file next to ``path``; on success fsync and rename it into place.

    On any exception the temporary file is removed and ``path`` is untouched,
    so a reader never sees a partial file under the final name.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_write mode must be 'w' or 'wb', got {mode!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode, **({} if "b" in mode else {"encoding": "utf-8"})) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_write(path, "wb") as fh:
        fh.write(data)


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    with atomic_write(path, "w") as fh:
        fh.write(text)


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


def write_json_atomic(path: str | os.PathLike, obj: Any, indent: int | None = 2) -> None:
    """Serialise ``obj`` as JSON (numpy scalars/arrays allowed) and write it atomically."""
    write_text_atomic(path, json.dumps(obj, indent=indent, default=_json_default, allow_nan=False) + "\n")


def read_json(path: str | os.PathLike) -> Any:
    """Read a JSON file; a missing or malformed file raises :class:`DataError` naming it."""
    path = Path(path)
    try:
        with open(path, encoding="utf-8") as fh:
            return json.load(fh)
    except FileNotFoundError:
        raise DataError(f"{path}: file not found") from None
    except json.JSONDecodeError as exc:
        raise DataError(f"{path}: not valid JSON ({exc})") from None


# --------------------------------------------------------------------------- restricted unpickling

# Globals a numeric result pickle legitimately needs (numpy arrays, dtypes, scalars).
_PICKLE_ALLOWED: frozenset[tuple[str, str]] = frozenset(
    {
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy.core.multiarray", "scalar"),
        ("numpy._core.multiarray", "scalar"),
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("numpy.core.numeric", "_frombuffer"),
        ("numpy._core.numeric", "_frombuffer"),
        ("builtins", "set"),
        ("builtins", "frozenset"),
        ("builtins", "complex"),
        ("builtins", "slice"),
        ("builtins", "range"),
        ("builtins", "bytearray"),
        ("collections", "OrderedDict"),
        ("_codecs", "encode"),  # numpy arrays pickled by Python 2 / protocol 2 use it for raw bytes
    }
)


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file: IO[bytes], source: str) -> None:
        super().__init__(file, encoding="latin1")
        self._source = source

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _PICKLE_ALLOWED:
            return super().find_class(module, name)
        raise UnsafeFileError(
            f"{self._source}: refused to unpickle global {module}.{name} "
            "(result pickles may contain only numpy arrays/dtypes, builtin containers and scalars)"
        )


def safe_load_pickle(path: str | os.PathLike) -> Any:
    """Unpickle ``path`` allowing only numpy arrays/dtypes, builtin containers and scalars.

    Raises :class:`UnsafeFileError` naming the file and the refused global, and
    :class:`DataError` for a missing or truncated file. Nothing in the file runs.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise DataError(f"{path}: file not found") from None
    try:
        return _RestrictedUnpickler(io.BytesIO(data), str(path)).load()
    except UnsafeFileError:
        raise
    except Exception as exc:  # truncated or not a pickle at all
        raise DataError(f"{path}: not a readable pickle ({type(exc).__name__}: {exc})") from None


# Extra globals allowed in checkpoints besides torch's weights_only set.
CHECKPOINT_ALLOWED_GLOBALS: tuple[Any, ...] = (argparse.Namespace,)


def safe_torch_load(path: str | os.PathLike, map_location: Any = "cpu") -> Any:
    """``torch.load(weights_only=True)`` with an explicit allowlist (``argparse.Namespace``).

    Official DINO checkpoints hold their training arguments as an
    ``argparse.Namespace``; anything else beyond tensors and containers is
    refused with :class:`UnsafeFileError` naming the file and the global.
    """
    import torch

    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: checkpoint not found")
    try:
        with torch.serialization.safe_globals(list(CHECKPOINT_ALLOWED_GLOBALS)):
            return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        raise UnsafeFileError(f"{path}: refused to load checkpoint: {exc}".splitlines()[0]) from None
    except (RuntimeError, EOFError, OSError, ValueError) as exc:
        raise DataError(f"{path}: not a readable checkpoint ({type(exc).__name__}: {exc})".splitlines()[0]) from None


# --------------------------------------------------------------------------- safe extraction


def _check_member_path(dest: Path, name: str, archive: Path) -> Path:
    if not name or name.startswith(("/", "\\")) or (len(name) > 1 and name[1] == ":"):
        raise UnsafeFileError(f"{archive}: member {name!r} has an absolute path")
    parts = Path(name.replace("\\", "/")).parts
    if ".." in parts:
        raise UnsafeFileError(f"{archive}: member {name!r} escapes the destination with '..'")
    target = (dest / name).resolve()
    if target != dest and dest not in target.parents:
        raise UnsafeFileError(f"{archive}: member {name!r} resolves outside {dest}")
    return target


def safe_extract(archive: str | os.PathLike, dest: str | os.PathLike) -> list[Path]:
    """Extract a zip or tar archive into ``dest``, refusing unsafe members.

    Refused (with :class:`UnsafeFileError`, before anything is written): absolute
    paths, ``..`` components, symbolic/hard links pointing outside ``dest``,
    device files and FIFOs. A corrupt archive raises :class:`DataError`.
    Returns the extracted file paths.
    """
    archive = Path(archive)
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    dest = dest.resolve()
    written: list[Path] = []
    try:
        if zipfile.is_zipfile(archive):
            with zipfile.ZipFile(archive) as zf:
                infos = zf.infolist()
                for info in infos:
                    _check_member_path(dest, info.filename, archive)
                    if stat.S_ISLNK(info.external_attr >> 16):
                        raise UnsafeFileError(f"{archive}: member {info.filename!r} is a symbolic link")
                bad = zf.testzip()
                if bad is not None:
                    raise DataError(f"{archive}: member {bad!r} is corrupt (CRC mismatch)")
                for info in infos:
                    target = _check_member_path(dest, info.filename, archive)
                    if info.is_dir():
                        target.mkdir(parents=True, exist_ok=True)
                        continue
                    with zf.open(info) as src, atomic_write(target, "wb") as out:
                        while chunk := src.read(1 << 20):
                            out.write(chunk)
                    written.append(target)
        elif tarfile.is_tarfile(archive):
            with tarfile.open(archive) as tf:
                members = tf.getmembers()
                for m in members:
                    target = _check_member_path(dest, m.name, archive)
                    if m.isdev() or m.isfifo():
                        raise UnsafeFileError(f"{archive}: member {m.name!r} is a device file or FIFO")
                    if m.issym() or m.islnk():
                        link_base = target.parent if m.issym() else dest
                        link_target = (link_base / m.linkname).resolve()
                        if m.linkname.startswith("/") or (link_target != dest and dest not in link_target.parents):
                            raise UnsafeFileError(f"{archive}: link {m.name!r} -> {m.linkname!r} points outside {dest}")
                for m in members:
                    target = _check_member_path(dest, m.name, archive)
                    if m.isdir():
                        target.mkdir(parents=True, exist_ok=True)
                    elif m.isfile():
                        src = tf.extractfile(m)
                        assert src is not None
                        with src, atomic_write(target, "wb") as out:
                            while chunk := src.read(1 << 20):
                                out.write(chunk)
                        written.append(target)
                    else:  # links already checked to stay inside dest
                        tf.extract(m, dest, filter="data")
                        written.append(target)
        else:
            raise DataError(f"{archive}: not a zip or tar archive (or truncated)")
    except (zipfile.BadZipFile, tarfile.TarError, EOFError, OSError) as exc:
        if isinstance(exc, YopoError):
            raise
        raise DataError(f"{archive}: corrupt or truncated archive ({type(exc).__name__}: {exc})") from None
    return written
