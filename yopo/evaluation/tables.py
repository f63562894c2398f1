"""The paper's tables from metrics files: Markdown, CSV and LaTeX, ours beside the paper's.

:data:`TABLE_TARGETS` is the one place that says which result file fills which row:
``table name -> [(row label, result file relative to the metrics folder), ...]``. The
workflow imports it to know which files to produce. Ablation rows are the variant names of
``params.yaml`` (``variants:``), their files ``ablation/<table>/<variant>.json``.

For every row the rendered table shows the paper's numbers, ours (with the protocol that the
metrics file records) and the difference ours - paper; a row whose file does not exist says
"not run" (and names the file). Baselines appear with the paper's numbers only.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from ..io import DataError, read_json, write_text_atomic
from . import paper_numbers as P

# --------------------------------------------------------------------------- which file fills which row

TABLE_TARGETS: dict[str, list[tuple[str, str]]] = {
    "table2_comparison": [
        ("CAMERA25 | YOPO R50", "camera25_r50.json"),
        ("CAMERA25 | YOPO Swin-L", "camera25_swinl.json"),
        ("REAL275 | YOPO R50", "real275_r50_joint.json"),  # joint training only, as the paper's Table 2
        ("REAL275 | YOPO Swin-L", "real275_swinl_joint.json"),  # joint CAMERA+REAL training only
        ("REAL275 | YOPO Swin-L*", "real275_swinl.json"),  # + REAL275 fine-tuning (the final model)
    ],
    "table3_components": [(v, f"ablation/table3_components/{v}.json") for v in P.TABLE3],
    "table4_matching": [(v, f"ablation/table4_matching/{v}.json") for v in P.TABLE4],
    "table5_box_conditioning": [(v, f"ablation/table5_box_conditioning/{v}.json") for v in P.TABLE5],
    "table6_box_supervision": [(v, f"ablation/table6_box_supervision/{v}.json") for v in P.TABLE6],
    "table7_rgbd_housecat": [
        ("REAL275 | RGB | YOPO (Ours)", "real275_swinl.json"),
        ("HouseCat6D | RGB | YOPO (Ours)", "housecat6d_swinl.json"),
    ],
    # The embedded CPU default: tiny YOPO on the synthetic REAL-like held-out split (no paper numbers).
    "synthetic": [
        ("synthetic | YOPO tiny (joint)", "synthetic_tiny_joint.json"),
        ("synthetic | YOPO tiny* (+ fine-tuning)", "synthetic_tiny.json"),
    ],
    "inference_time": [
        ("R50", "bench/inference_r50.json"),
        ("Swin-L", "bench/inference_swinl.json"),
    ],
}

#: Which configuration the rows that carry the final model's paper numbers were trained with. The
#: paper's text adopts lambda_scale = 5 (Sec. "Loss", and Table 4's discussion); its tables chain at 50
#: (Table 3 row 6 = Table 4's MC 5/50/50 row, whose numbers the text quotes for "5/50/5"). Both are run.
SCALE_WEIGHT_NOTE = (
    "lambda_scale: the main runs (Tables 2 and 7) use the text's final weights 5/50/5 (params.yaml loss); "
    "Table 3 rows 7-10 and Table 5 row 5, which print the same paper numbers, follow the ablation tables' "
    "chain at 5/50/50 (Table 3 row 6 = Table 4 row 5) and are separate runs: the paper's two readings side by side."
)

INFERENCE_KEYS = ("total_ms", "fps", "backbone_ms", "transformer_ms", "pose_head_ms")
"""Keys read from an inference-time JSON (``bench/inference_*.json``); ``device`` is shown too."""


@dataclass
class Row:
    section: str
    label: str
    source: str  # "paper", "ours", "delta"
    protocol: str
    file: str
    cells: dict[str, float | str | None] = field(default_factory=dict)


@dataclass
class Table:
    name: str
    title: str
    metrics: tuple[str, ...]
    rows: list[Row]
    notes: list[str]


TITLES = {
    "table2_comparison": "Table 2: comparison on CAMERA25 and REAL275 (RGB only)",
    "table3_components": "Table 3: component ablation on REAL275",
    "table4_matching": "Table 4: 3D-aware matching cost and loss weights on REAL275",
    "table5_box_conditioning": "Table 5: box-conditioned prediction heads on REAL275",
    "table6_box_supervision": "Table 6: direct 2D boxes vs projected cuboids on REAL275",
    "table7_rgbd_housecat": "Table 7: RGB and RGB-D methods on REAL275 and HouseCat6D",
    "synthetic": "Embedded default: tiny YOPO on the synthetic REAL-like test split (CPU)",
    "inference_time": "Inference time per image",
}

#: Metrics shown for the synthetic table (all ten cells of the metrics file).
SYNTHETIC_METRICS = ("IoU25", "IoU50", "IoU75", "5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm", "10deg10cm", "10deg", "10cm")


def _load(source: Path | Mapping[str, Any], rel: str) -> dict[str, Any] | None:
    """The metrics (or bench) file ``rel`` as a mapping; None where it does not exist (not run yet)."""
    if isinstance(source, Mapping):
        data, where = source.get(rel), rel
    else:
        path = Path(source) / rel
        if not path.exists():
            return None
        data, where = read_json(path), str(path)
    if data is not None and not isinstance(data, Mapping):
        raise DataError(f"{where}: expected a JSON object, found {type(data).__name__}")
    return data


def _values(data: Mapping[str, Any], keys: tuple[str, ...], where: str) -> dict[str, float | None]:
    """``data[k]`` for every k of ``keys``: a number, or None where the file records it as undefined.
    A key that is absent is an error, so that a file of another format cannot pass as a paper's "-"."""
    missing = [k for k in keys if k not in data]
    if missing:
        raise DataError(f"{where}: no {', '.join(missing)} (have: {', '.join(map(str, data)) or 'nothing'})")
    out: dict[str, float | None] = {}
    for k in keys:
        v = data[k]
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)):
            raise DataError(f"{where}: {k} = {v!r} is not a finite number or null")
        out[k] = None if v is None else float(v)
    return out


def _metric_rows(section: str, label: str, paper: Mapping[str, float | None] | None, metrics: tuple[str, ...],
                 rel: str | None, source: Path | Mapping[str, Any], expected_protocol: str) -> list[Row]:
    rows = []
    if paper is not None:
        rows.append(Row(section, label, "paper", "paper", "", {m: paper.get(m) for m in metrics}))
    if rel is None:
        return rows
    data = _load(source, rel)
    if data is None:
        rows.append(Row(section, label, "ours", "-", rel, {m: "not run" for m in metrics}))
        return rows
    mean = data.get("mean")
    if not isinstance(mean, Mapping):
        raise DataError(f"{rel}: field mean missing (not a metrics file)")
    proto = str(data.get("protocol", "?"))
    if expected_protocol and proto != expected_protocol:
        proto += f" (paper table: {expected_protocol})"
    ours: dict[str, float | str | None] = dict(_values(mean, metrics, f"{rel}: mean"))
    rows.append(Row(section, label, "ours", proto, rel, ours))
    if paper is not None:
        delta = {m: (None if ours[m] is None or paper.get(m) is None else float(ours[m]) - float(paper[m]))  # type: ignore[arg-type]
                 for m in metrics}
        rows.append(Row(section, label, "delta", "", rel, delta))
    return rows


def _variant_descriptions() -> dict[str, str]:
    """Row text of each ablation variant from params.yaml (best effort; empty if unreadable)."""
    try:
        from ..config import DEFAULT_PARAMS, load_yaml

        variants = load_yaml(DEFAULT_PARAMS).get("variants", {}) or {}
        return {k: str(v.get("row", "")).replace(" | ", ", ") for k, v in variants.items() if isinstance(v, Mapping)}
    except Exception:  # noqa: BLE001 - descriptions are cosmetic
        return {}


def build_tables(source: str | Path | Mapping[str, Any]) -> list[Table]:
    """All tables as :class:`Table` objects; ``source`` is a metrics folder or {relative file: metrics}."""
    src = source if isinstance(source, Mapping) else Path(source)
    files = {name: dict(targets) for name, targets in TABLE_TARGETS.items()}
    desc = _variant_descriptions()
    tables: list[Table] = []
    # Table 2
    rows: list[Row] = []
    for ds in ("CAMERA25", "REAL275"):
        for label, paper in P.TABLE2[ds].items():
            rel = files["table2_comparison"].get(f"{ds} | {label}")
            if rel is None and all(v is None for v in paper.values()):
                continue
            rows += _metric_rows(ds, label, paper, P.T2_METRICS, rel, src, "nocs")
    tables.append(Table("table2_comparison", TITLES["table2_comparison"], P.T2_METRICS, rows, [
        "Our rows use the metrics file's protocol (nocs = object-deformnet compute_mAP, the DMSR/MonoDiff9D family). "
        "The paper does not state its evaluation code; LaPose and GIVEPose report the strict (eval_utils_cass) protocol.",
        "YOPO Swin-L = joint CAMERA+REAL training; YOPO Swin-L* = + REAL275 fine-tuning.",
        SCALE_WEIGHT_NOTE,
    ]))
    # Tables 3-6
    for name, paper_rows in (("table3_components", P.TABLE3), ("table4_matching", P.TABLE4),
                             ("table5_box_conditioning", P.TABLE5), ("table6_box_supervision", P.TABLE6)):
        rows = []
        for variant, rel in TABLE_TARGETS[name]:
            label = f"{variant} ({desc[variant]})" if desc.get(variant) else variant
            rows += _metric_rows("REAL275", label, paper_rows.get(variant), P.T2_METRICS, rel, src, "nocs")
        notes = ["Rows are params.yaml variants; results from ablation/<table>/<variant>.json."]
        if name in ("table3_components", "table5_box_conditioning"):
            notes.append(SCALE_WEIGHT_NOTE)
        tables.append(Table(name, TITLES[name], P.T2_METRICS, rows, notes))
    # Table 7
    rows = []
    for ds, metrics, proto in (("REAL275", P.T7_REAL_METRICS, "nocs"), ("HouseCat6D", P.T7_HOUSECAT_METRICS, "housecat")):
        for label, paper in P.TABLE7[ds].items():
            rel = files["table7_rgbd_housecat"].get(f"{ds} | {label}")
            rows += _metric_rows(ds, label, paper, metrics, rel, src, proto)
    all7 = tuple(dict.fromkeys(P.T7_REAL_METRICS + P.T7_HOUSECAT_METRICS))
    tables.append(Table("table7_rgbd_housecat", TITLES["table7_rgbd_housecat"], all7, rows, [
        "REAL275 rows: IoU25 not in the paper; HouseCat6D rows: IoU75 not in the paper (shown as -).",
        "HouseCat6D uses the housecat protocol (VI-Net evaluate_housecat: 10 classes, bottle/can/glass symmetric).",
        SCALE_WEIGHT_NOTE,
    ]))
    # the embedded synthetic default (no paper row: the scenes are ours)
    rows = []
    for label, rel in TABLE_TARGETS["synthetic"]:
        section, name = label.split(" | ")
        rows += _metric_rows(section, name, None, SYNTHETIC_METRICS, rel, src, "nocs")
    tables.append(Table("synthetic", TITLES["synthetic"], SYNTHETIC_METRICS, rows, [
        "Synthetic NOCS-format scenes generated by yopo.data.synthetic; there are no paper numbers for them.",
    ]))
    # inference time
    rows = []
    for label, rel in TABLE_TARGETS["inference_time"]:
        rows.append(Row("", label, "paper", P.INFERENCE_DEVICE, "", dict(P.INFERENCE_MS[label])))
        data = _load(src, rel)
        if data is None:
            rows.append(Row("", label, "ours", "-", rel, {k: "not run" for k in INFERENCE_KEYS}))
            continue
        ours = _values(data, INFERENCE_KEYS, rel)
        rows.append(Row("", label, "ours", str(data.get("device", "?")), rel, ours))
        rows.append(Row("", label, "delta", "", rel, {
            k: (None if ours[k] is None or P.INFERENCE_MS[label].get(k) is None
                else ours[k] - float(P.INFERENCE_MS[label][k])) for k in INFERENCE_KEYS}))  # type: ignore[operator]
    tables.append(Table("inference_time", TITLES["inference_time"], INFERENCE_KEYS, rows,
                        ["The protocol column holds the device for timing rows."]))
    return tables


# --------------------------------------------------------------------------- rendering


def _fmt(v: float | str | None, source: str) -> str:
    if v is None:
        return "-"
    if isinstance(v, str):
        return v
    return f"{v:+.1f}" if source == "delta" else f"{v:.1f}"


def _md_row(cells: list[str]) -> str:
    # a raw "|" inside a cell (Table 7's "RGB-D | NOCS") would start a new column
    return "| " + " | ".join(c.replace("|", r"\|") for c in cells) + " |"


def to_markdown(t: Table) -> str:
    head = ["row", "source", "protocol / device", *t.metrics]
    lines = [f"## {t.title}", "", _md_row(head), "|" + "---|" * len(head)]
    for r in t.rows:
        label = f"{r.section} {r.label}".strip()
        src = {"paper": "paper", "ours": "ours", "delta": "Δ ours−paper"}[r.source]
        lines.append(_md_row([label, src, r.protocol] + [_fmt(r.cells.get(m), r.source) for m in t.metrics]))
    missing = sorted({r.file for r in t.rows if r.source == "ours" and r.protocol == "-"})
    lines.append("")
    lines += [f"- {n}" for n in t.notes]
    if missing:
        lines.append(f"- Not run yet (file missing): {', '.join(missing)}")
    return "\n".join(lines) + "\n"


def to_csv(t: Table) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["table", "section", "row", "source", "protocol", "file", *t.metrics])
    for r in t.rows:
        w.writerow([t.name, r.section, r.label, r.source, r.protocol, r.file]
                   + ["" if r.cells.get(m) is None else r.cells.get(m) for m in t.metrics])
    return buf.getvalue()


def _tex(s: str) -> str:
    for a, b in (("\\", r"\textbackslash{}"), ("_", r"\_"), ("%", r"\%"), ("&", r"\&"), ("#", r"\#"),
                 ("*", r"$^*$"), ("Δ", r"$\Delta$"), ("−", "-"), ("|", r"\textbar{}")):
        s = s.replace(a, b)
    return s


def to_latex(t: Table) -> str:
    cols = "ll" + "l" + "r" * len(t.metrics)
    lines = [r"\begin{table}[t]", r"\centering", rf"\caption{{{_tex(t.title)}}}", rf"\begin{{tabular}}{{{cols}}}",
             r"\toprule", " & ".join(["Row", "Source", "Protocol"] + [_tex(m) for m in t.metrics]) + r" \\", r"\midrule"]
    for r in t.rows:
        cells = [_fmt(r.cells.get(m), r.source) for m in t.metrics]
        cells = ["--" if c == "-" else ("n/r" if c == "not run" else c) for c in cells]
        lines.append(" & ".join([_tex(f"{r.section} {r.label}".strip()), _tex(r.source), _tex(r.protocol)] + cells)
                     + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}", r"\end{table}"]
    return "\n".join(lines) + "\n"


def render_tables(metrics_dir_or_mapping: str | Path | Mapping[str, Any], out_dir: str | Path) -> dict[str, list[Path]]:
    """Write ``<table>.md``, ``.csv`` and ``.tex`` for every table plus ``tables.md`` (all Markdown).

    Returns {table name: [paths]}. Every file is written atomically.
    """
    out = Path(out_dir)
    written: dict[str, list[Path]] = {}
    md_all = []
    for t in build_tables(metrics_dir_or_mapping):
        md = to_markdown(t)
        md_all.append(md)
        paths = [out / f"{t.name}.md", out / f"{t.name}.csv", out / f"{t.name}.tex"]
        for p, text in zip(paths, (md, to_csv(t), to_latex(t))):
            write_text_atomic(p, text)
        written[t.name] = paths
    write_text_atomic(out / "tables.md", "# YOPO: paper tables, ours vs published\n\n" + "\n".join(md_all))
    written["all"] = [out / "tables.md"]
    return written


__all__ = ["TABLE_TARGETS", "INFERENCE_KEYS", "SCALE_WEIGHT_NOTE", "Table", "Row", "build_tables", "render_tables",
           "to_markdown", "to_csv", "to_latex"]
