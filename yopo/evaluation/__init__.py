"""Evaluation: the community NOCS/HouseCat6D metrics (exact, vectorised), inputs, tables.

``evaluate(records, protocol)``, ``evaluate_files(paths, protocol)`` and
``write_metrics(metrics, path)`` are the entry points; ``write_predictions`` /
``read_predictions`` define our predictions file (see :mod:`yopo.evaluation.io`).
"""

from .io import load_results, read_predictions, read_result_pickle, validate_record, write_predictions
from .nocs_metrics import (
    METRIC_NAMES,
    PROTOCOLS,
    Protocol,
    evaluate,
    evaluate_files,
    get_protocol,
    write_metrics,
)

__all__ = [
    "METRIC_NAMES", "PROTOCOLS", "Protocol", "evaluate", "evaluate_files", "get_protocol", "write_metrics",
    "load_results", "read_predictions", "read_result_pickle", "validate_record", "write_predictions",
]
