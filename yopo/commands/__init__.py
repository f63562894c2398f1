"""The ``python -m yopo`` commands, one module each (see :mod:`yopo.cli`).

The helpers here check command-line values that the params schema checks for the same
settings in the file (``evaluation.top_n >= 1``, ``evaluation.score_threshold`` in [0, 1]),
so a flag cannot record or apply a setting the file would refuse. They run before any work.
"""

from __future__ import annotations

import math

from ..io import ConfigError

#: The end of every ``--set`` help (yopo.config.parse_override / load_params).
SET_HELP = ("(repeatable; the value is YAML; a mapping merges into the section as a variant's overrides do: "
            "--set 'train={epochs: 1}' changes train.epochs only)")


def check_top_n(value: int | None, option: str = "--top-n") -> None:
    """Refuse a detection count below 1 (0 or -3 would silently mean "keep all")."""
    if value is not None and value < 1:
        raise ConfigError(f"{option} {value}: must be at least 1 (detections kept per image)")


def check_score(value: float | None, option: str = "--score-threshold") -> None:
    """Refuse a score threshold that is NaN, infinite or outside [0, 1] (scores are probabilities)."""
    if value is not None and not (math.isfinite(value) and 0.0 <= value <= 1.0):
        raise ConfigError(f"{option} {value}: must be a score in [0, 1]")


def check_count(value: int | None, option: str) -> None:
    """Refuse a negative count (a negative slice bound would drop items from the end)."""
    if value is not None and value < 0:
        raise ConfigError(f"{option} {value}: must be 0 or more")
