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
