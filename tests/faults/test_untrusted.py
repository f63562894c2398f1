"""Untrusted result pickles and checkpoints cannot run code (issue 9, item 1).

Every crafted file here would, if loaded with plain ``pickle.load`` / ``torch.load``,
create a marker file. Loading it through ``yopo.io`` must refuse with an error that
names the file and the disallowed global, and the marker must not exist afterwards.
"""

from __future__ import annotations

import builtins
import os
import pickle
import subprocess
import sys
import zipfile
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest

from yopo.io import UnsafeFileError, YopoError, pickle_globals, safe_load_pickle, safe_torch_load


class _Reduce:
    """An object whose unpickling calls ``func(*args)``."""

    def __init__(self, func, *args):
        self.func, self.args = func, args

    def __reduce__(self):
        return self.func, self.args


def _payloads(marker: Path) -> dict[str, tuple[object, str]]:
    """name -> (object to pickle, the global the error must name)."""
    m = str(marker)
    code = f"open({m!r}, 'w').write('pwned')"
    return {
        "os_system": (_Reduce(os.system, f"touch {m}"), f"{os.system.__module__}.system"),
        "subprocess_popen": (_Reduce(subprocess.Popen, ["touch", m]), "subprocess.Popen"),
        "subprocess_call": (_Reduce(subprocess.check_call, ["touch", m]), "subprocess.check_call"),
        "builtins_exec": (_Reduce(builtins.exec, code), "builtins.exec"),
        "builtins_eval": (_Reduce(builtins.eval, code), "builtins.eval"),
        "builtins_import": (_Reduce(builtins.__import__, "os"), "builtins.__import__"),
        "builtins_getattr": (_Reduce(getattr, _Reduce(builtins.__import__, "os"), "system"), "builtins.getattr"),
        "numpy_runstring": (_Reduce(np.testing._private.utils.runstring, code, {}), "numpy.testing._private.utils.runstring"),
        "nested_in_containers": ({"results": [OrderedDict(a=(1, {"x": _Reduce(os.system, f"touch {m}")}))]}, "system"),
        "inside_object_array": (np.array([1, _Reduce(builtins.exec, code)], dtype=object), "builtins.exec"),
    }


# Hand-written opcodes reaching a callable without a normal __reduce__: INST (protocol 0),
# STACK_GLOBAL with memoised strings (protocol 4), and GLOBAL written as Python 2 names.
def _raw_payloads(marker: Path) -> dict[str, tuple[bytes, str]]:
    m = str(marker).encode()
    return {
        "inst_opcode": (b"(S'touch " + m + b"'\nios\nsystem\n.", "os.system"),
        "stack_global_memo": (
            b"\x80\x04\x8c\x08builtins\x94\x8c\x04exec\x94\x93\x94\x8c" + bytes([len(b"open('" + m + b"','w')")])
            + b"open('" + m + b"','w')" + b"\x85\x94R\x94.",
            "builtins.exec",
        ),
        "python2_builtin_eval": (b"c__builtin__\neval\n(S'open(\"" + m + b"\",\"w\")'\ntR.", "eval"),
    }


def _write_pickles(tmp: Path, marker: Path) -> list[tuple[str, Path, str]]:
    out = []
    for name, (obj, glob) in _payloads(marker).items():
        p = tmp / f"{name}.pkl"
        p.write_bytes(pickle.dumps(obj, protocol=4))
        out.append((name, p, glob))
    for name, (raw, glob) in _raw_payloads(marker).items():
        p = tmp / f"{name}.pkl"
        p.write_bytes(raw)
        out.append((name, p, glob))
    return out


def test_crafted_payloads_do_run_with_plain_pickle(tmp_path):
    """Sanity: the payloads are real (plain pickle.loads runs them)."""
    marker = tmp_path / "PWNED"
    for name, p, _glob in _write_pickles(tmp_path, marker):
        if name in ("builtins_import", "builtins_getattr", "nested_in_containers", "inside_object_array",
                    "subprocess_popen", "subprocess_call"):
            continue  # harmless or slow by themselves; same mechanism as os_system
        marker.unlink(missing_ok=True)
        pickle.loads(p.read_bytes())
        assert marker.exists(), f"payload {name} did not run under plain pickle"
    marker.unlink(missing_ok=True)


def test_result_pickles_cannot_run_code(tmp_path):
    marker = tmp_path / "PWNED"
    cases = _write_pickles(tmp_path, marker)
    assert len(cases) >= 12
    for name, p, glob in cases:
        with pytest.raises(UnsafeFileError) as info:
            safe_load_pickle(p)
        msg = str(info.value)
        assert str(p) in msg, (name, msg)
        assert glob in msg and "refused to unpickle global" in msg, (name, msg)
        assert not marker.exists(), f"{name}: the payload ran"


def test_refused_global_is_never_imported(tmp_path, monkeypatch):
    """find_class must refuse before importing: importing a module can itself run code."""
    marker = tmp_path / "IMPORTED"
    (tmp_path / "yopo_canary_mod.py").write_text(f"open({str(marker)!r}, 'w').write('x')\ndef f(): pass\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    p = tmp_path / "canary.pkl"
    p.write_bytes(b"\x80\x02cyopo_canary_mod\nf\n)R.")
    with pytest.raises(UnsafeFileError, match="yopo_canary_mod.f"):
        safe_load_pickle(p)
    assert not marker.exists() and "yopo_canary_mod" not in sys.modules


# --------------------------------------------------------------------------- checkpoints


def _torch_payload_files(tmp: Path, marker: Path) -> list[tuple[str, Path, str]]:
    import torch

    out = []
    for name, (obj, glob) in _payloads(marker).items():
        if name == "inside_object_array":
            continue
        for legacy in (False, True):
            p = tmp / f"{name}{'_legacy' if legacy else ''}.pth"
            torch.save({"model": {"w": torch.zeros(2)}, "args": obj}, p, _use_new_zipfile_serialization=not legacy)
            out.append((name, p, glob))
    # A checkpoint whose data.pkl was replaced by hand-written opcodes.
    base = tmp / "base.pth"
    torch.save({"w": torch.zeros(1)}, base)
    for name, (raw, glob) in _raw_payloads(marker).items():
        p = tmp / f"{name}.pth"
        with zipfile.ZipFile(base) as zin, zipfile.ZipFile(p, "w", zipfile.ZIP_STORED) as zout:
            for info in zin.infolist():
                data = raw if info.filename.endswith("data.pkl") else zin.read(info)
                zout.writestr(info.filename, data)
        out.append((name, p, glob))
    return out


def test_checkpoints_cannot_run_code(tmp_path):
    marker = tmp_path / "PWNED"
    cases = _torch_payload_files(tmp_path, marker)
    for name, p, glob in cases:
        with pytest.raises(UnsafeFileError) as info:
            safe_torch_load(p)
        msg = str(info.value)
        assert str(p) in msg and "disallowed global" in msg and glob in msg, (name, msg)
        assert "\n" not in msg
        assert not marker.exists(), f"{name}: the payload ran"


def test_checkpoint_cli_message(tmp_path):
    """What a user sees: one line on stderr naming file and global, exit code 2, nothing ran."""
    import torch

    marker = tmp_path / "PWNED"
    p = tmp_path / "checkpoint0011_4scale.pth"
    torch.save({"model": {}, "args": _Reduce(os.system, f"touch {marker}")}, p)
    code = (
        "import sys\nfrom yopo.io import safe_torch_load, YopoError\n"
        "try:\n    safe_torch_load(sys.argv[1])\nexcept YopoError as e:\n    print(f'error: {e}', file=sys.stderr); sys.exit(2)\n"
    )
    res = subprocess.run([sys.executable, "-c", code, str(p)], capture_output=True, text=True, timeout=120,
                         cwd=Path(__file__).resolve().parents[2])
    assert res.returncode == 2
    assert str(p) in res.stderr and "system" in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert not marker.exists()


def test_pickle_globals_reads_without_running(tmp_path):
    marker = tmp_path / "PWNED"
    raw = pickle.dumps({"a": _Reduce(os.system, f"touch {marker}"), "b": np.zeros(2)}, protocol=4)
    names = pickle_globals(raw)
    assert f"{os.system.__module__}.system" in names and any("_reconstruct" in n for n in names)
    assert pickle_globals(_raw_payloads(marker)["inst_opcode"][0]) == ["os.system"]
    assert not marker.exists()


def test_numpy_tensor_checkpoint_refused_with_name(tmp_path):
    """Numpy inside a checkpoint is not on the allowlist: refused, named, and not a crash."""
    import torch

    p = tmp_path / "np.pth"
    torch.save({"x": np.arange(3)}, p)
    with pytest.raises(YopoError) as info:
        safe_torch_load(p)
    assert str(p) in str(info.value) and "numpy" in str(info.value)


# --------------------------------------------------------------------------- numpy's own hooks
#
# Refusing globals is not enough: numpy's pickle hooks trust the file. These crafted result pickles
# use only allowed globals, yet (with the plain allowlist) allocate gigabytes from ~100 bytes, or
# make numpy read memory it does not own (a crash, or arbitrary objects). They are loaded in a
# child process with a 4 GiB address-space limit, so that a regression fails the test instead of
# crashing or exhausting the machine running it.


class _WithState:
    """An object whose unpickling calls ``func(*args)`` and then sets ``state`` (BUILD)."""

    def __init__(self, func, args, state):
        self.func, self.args, self.state = func, args, state

    def __reduce__(self):
        return self.func, self.args, self.state


def _hostile_numpy_pickles() -> dict[str, tuple[bytes, str]]:
    """name -> (pickle, what the error must say)."""
    try:  # numpy 2; numpy 1 spells numpy.core
        from numpy._core.multiarray import _reconstruct, scalar
        from numpy._core.numeric import _frombuffer
    except ImportError:  # pragma: no cover
        from numpy.core.multiarray import _reconstruct, scalar
        from numpy.core.numeric import _frombuffer

    def void8(state):
        return _WithState(np.dtype, ("V8", False, True), state)

    def over_bytes(dtype):
        return pickle.dumps(_Reduce(_frombuffer, b"A" * 8, dtype, (1,), "C"), protocol=2)

    objects = pickle.dumps(np.array([1, "a", None], dtype=object), protocol=2)
    used_dtype = b"cnumpy\ndtype\nX\x02\x00\x00\x00V8\x89\x88\x87Rq\x01"
    fields = pickle.dumps((3, "|", None, ("a",), {"a": (np.dtype("i8"), 0)}, 8, 1, 16), protocol=2)[2:-1]
    return {
        "ndarray_of_a_shape": (pickle.dumps(_Reduce(np.ndarray, (2**31,), np.dtype("u1")), protocol=2),
                               "numpy.ndarray(<shape>) is not allowed"),
        "ndarray_newobj": (b"\x80\x02cnumpy\nndarray\nJ\x00\x00\x00\x80\x85\x81.", "not a type object"),
        "reconstruct_of_a_shape": (pickle.dumps(_Reduce(_reconstruct, np.ndarray, (2**31,), b"B"), protocol=2),
                                   "_reconstruct with shape (2147483648,) is not allowed"),
        "scalar_without_data": (pickle.dumps(_Reduce(scalar, np.dtype("V100000000")), protocol=2),
                                "scalar without its data is not allowed"),
        "set_of_a_range": (pickle.dumps(_Reduce(set, range(10**10)), protocol=2), "set(range(...)) is not allowed"),
        # numpy copies the list into an object array of the stated shape without checking its length
        "object_array_longer_than_its_list": (objects.replace(b"K\x03\x85", b"M\xe8\x03\x85", 1),
                                              "object array of shape (1000,) with 3 items is not allowed"),
        "dtype_field_outside_the_item": (over_bytes(void8((3, "|", None, ("a",), {"a": (np.dtype("i8"), 100000)},
                                                           8, 1, 16))), "numpy dtype with an invalid layout"),
        "bytes_marked_as_objects": (over_bytes(void8((3, "|", None, None, None, 8, 1, 63))),
                                    "inconsistent layout or flags"),
        "object_field_marked_as_bytes": (over_bytes(void8((3, "|", None, ("a",), {"a": (np.dtype("O"), 0)}, 8, 1, 0))),
                                         "inconsistent layout or flags"),
        # the layout is checked when it is set: changing it after an array uses the dtype is refused
        "dtype_changed_after_use": (b"\x80\x02" + used_dtype + b"cnumpy._core.numeric\n_frombuffer\n(C\x08AAAAAAAAh\x01"
                                    b"K\x01\x85X\x01\x00\x00\x00CtRh\x01" + fields + b"b\x86.",
                                    "changing the state of a numpy dtype already in use is not allowed"),
        "state_of_an_allowed_function": (b"\x80\x02c__builtin__\nbytearray\n}X\x01\x00\x00\x00aK\x01sb.",
                                         "setting the state of a function is not allowed"),
    }


_LOAD_ALL = """
import json, resource, sys
resource.setrlimit(resource.RLIMIT_AS, (4 << 30, 4 << 30))
from yopo.io import YopoError, safe_load_pickle
for path in sys.argv[1:]:
    print(json.dumps({"start": path}), flush=True)
    try:
        obj = safe_load_pickle(path)
        print(json.dumps({"path": path, "loaded": type(obj).__name__}), flush=True)
    except YopoError as exc:
        print(json.dumps({"path": path, "error": type(exc).__name__, "message": str(exc)}), flush=True)
"""


def test_numpy_hooks_cannot_allocate_or_read_out_of_bounds(tmp_path):
    import json

    cases = _hostile_numpy_pickles()
    paths = []
    for name, (raw, _) in cases.items():
        paths.append(tmp_path / f"{name}.pkl")
        paths[-1].write_bytes(raw)
    assert max(len(raw) for raw, _ in cases.values()) < 400
    res = subprocess.run([sys.executable, "-c", _LOAD_ALL, *map(str, paths)], capture_output=True, text=True,
                         timeout=120, cwd=Path(__file__).resolve().parents[2])
    lines = [json.loads(line) for line in res.stdout.splitlines()]
    last = lines[-1] if lines else "?"
    assert res.returncode == 0, f"the loader died (rc {res.returncode}) on {last}: {res.stderr[-1500:]}"
    outcome = {Path(d["path"]).stem: d for d in lines if "path" in d}
    for name, (_, expect) in cases.items():
        got = outcome[name]
        assert got.get("error") in ("DataError", "UnsafeFileError"), (name, got)
        assert expect in got["message"] and f"{name}.pkl" in got["message"], (name, got["message"])


def test_numpy_data_that_numpy_itself_writes_still_load(tmp_path):
    """The checks above refuse nothing numpy writes: aligned, titled, nested and subarray
    structured dtypes, object arrays, strings, datetimes and scalars, with every protocol."""
    arrays = {
        "aligned": np.zeros(3, dtype=np.dtype([("a", "u1"), ("b", "f8")], align=True)),
        "titles": np.zeros(2, dtype={"names": ["a"], "formats": ["i4"], "offsets": [4], "itemsize": 12,
                                     "titles": ["T"]}),
        "nested_objects": np.array([((None, [1.0, 2.0]),)], dtype=[("x", [("y", "O"), ("z", "f4", (2,))])]),
        "subarray_field": np.arange(12.0).reshape(2, 6).view([("a", "f8", (3, 2))]),
        "objects": np.array([np.zeros(2), "s", None, {"k": (1, 2)}], dtype=object),
        "strings": np.array(["ab", "c"]), "bytes": np.array([b"ab"]), "dates": np.array(["2020-01-01"], dtype="M8[D]"),
        "fortran": np.asfortranarray(np.arange(6.0).reshape(2, 3)), "zero_d": np.array(3.5), "empty": np.zeros((0, 3)),
        "scalars": [np.float32(1), np.bool_(True), np.str_("x"), np.int64(5), np.datetime64("2020")],
    }
    for protocol in range(pickle.HIGHEST_PROTOCOL + 1):
        p = tmp_path / f"ok{protocol}.pkl"
        p.write_bytes(pickle.dumps(arrays, protocol=protocol))
        back = safe_load_pickle(p)
        assert back.keys() == arrays.keys()
        for k, v in arrays.items():
            if isinstance(v, np.ndarray):
                assert back[k].dtype == v.dtype and back[k].shape == v.shape, (protocol, k)
                assert repr(back[k]) == repr(v), (protocol, k)
            else:
                assert back[k] == v, (protocol, k)
