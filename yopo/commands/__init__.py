"""The ``python -m yopo`` commands, one module each (see :mod:`yopo.cli`).

The helpers here check command-line values that the params schema checks for the same
settings in the file (``evaluation.top_n >= 1``, ``evaluation.score_threshold`` in [0, 1]),
so a flag cannot record or apply a setting the file would refuse, range checks of the other
numeric flags, and a check that an output path can be written. They run before any work.
"""

from __future__ import annotations

import math
from pathlib import Path

from ..io import ConfigError

#: The end of every ``--set`` help (yopo.config.parse_override / load_params).
SET_HELP = ("(repeatable; the value is YAML; a mapping merges into the section as a variant's overrides do: "
            "--set 'train={epochs: 1}' changes train.epochs only)")


def _check_selection(**setting: object) -> None:
    """:func:`yopo.postprocess.check_selection` (the one rule for library callers, params and flags)
    on one flag, as a ConfigError naming it."""
    from ..postprocess import check_selection  # torch: imported only when a command checks a flag

    option = setting.pop("option")
    try:
        check_selection(**setting, names=dict.fromkeys(setting, option))
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def check_top_n(value: int | None, option: str = "--top-n") -> None:
    """Refuse a detection count below 1 (0 or -3 would silently mean "keep all")."""
    if value is not None:
        _check_selection(top_n=value, option=option)


def check_score(value: float | None, option: str = "--score-threshold") -> None:
    """Refuse a score threshold that is NaN, infinite or outside [0, 1] (scores are probabilities)."""
    if value is not None:
        _check_selection(score_threshold=value, option=option)


def check_count(value: int | None, option: str) -> None:
    """Refuse a negative count (a negative slice bound would drop items from the end)."""
    check_min(value, option, 0)


def check_min(value: float | None, option: str, minimum: float, *, strict: bool = False) -> None:
    """Refuse a flag value below ``minimum`` (or at it, with ``strict``), NaN or infinite; None: not given."""
    if value is None:
        return
    if not math.isfinite(value) or value < minimum or (strict and value == minimum):
        bound = f"more than {minimum:g}" if strict else f"at least {minimum:g}"
        raise ConfigError(f"{option} {value}: must be {bound}")


def check_output(path: str | None, option: str = "--out", *, folder: bool = False) -> None:
    """Refuse an output path that cannot be written before any work: for a file, an existing folder;
    for a folder, an existing file; for either, a parent that is a file (the atomic rename or the
    mkdir would otherwise fail with a traceback once the work is done). None: not given."""
    if path is None:
        return
    p = Path(path)
    if p.is_dir() and not folder:
        raise ConfigError(f"{option} {path}: is a folder; give a file path")
    if folder and p.exists() and not p.is_dir():
        raise ConfigError(f"{option} {path}: is a file; give a folder")
    for parent in p.parents:  # the nearest existing ancestor must be a folder
        if parent.exists():
            if not parent.is_dir():
                raise ConfigError(f"{option} {path}: {parent} is a file, not a folder")
            break
