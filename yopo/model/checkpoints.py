"""COCO-DINO checkpoints: declared sources, download, safe loading, layout conversion and the
COCO-DINO -> YOPO initialisation.

Layouts
* ``idea``: IDEA-Research/DINO ``main.py`` files, a dict with ``model`` (the state dict, the keys
  of ``shared/reference/dino_keys``), ``optimizer``, ``lr_scheduler``, ``epoch`` and ``args`` (an
  ``argparse.Namespace``, allowed by :func:`yopo.io.safe_torch_load`).  Loads strictly into
  :class:`yopo.model.dino.DINO` with 91 classes and 900 queries.
* ``detrex``: IDEA-Research/detrex release files (``{'model': ...}``): renamed keys, 80
  contiguous classes, one class/box head per decoder layer (index 6 = encoder head), image PE
  temperature 10000 with offset -0.5.  :func:`detrex_to_idea` renames the keys and expands the
  80 class rows to the 91 COCO-id rows; the model to load them into is built with
  ``detrex_model_kwargs()`` (share_heads=False, pe_temperature=10000, pe_offset=-0.5).

COCO-DINO -> YOPO (:func:`init_from_coco`): every tensor whose name and shape match is copied;
the class heads (``class_embed``, ``transformer.decoder.class_embed``,
``transformer.enc_out_class_embed``) and ``label_enc`` are re-initialised for K classes;
``transformer.tgt_embed`` is reduced from 900 to Q rows by keeping the *first* Q rows: content
query i is paired with the i-th best-scored encoder proposal (top-k is sorted), so the first Q
rows are exactly the learned content queries of the Q best proposals that COCO DINO used.
A JSON report lists the keys loaded, reduced, re-initialised, new (e.g. the pose head) and
ignored.
"""

from __future__ import annotations

import os
import re
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import torch
from torch import Tensor, nn

from ..data.download import check_sha256, fetch
from ..io import DataError, YopoError, atomic_write, file_digest, safe_torch_load, write_json_atomic

__all__ = [
    "WeightSource",
    "SOURCES",
    "COCO_IDS",
    "default_source",
    "sha256_file",
    "download",
    "load_state_dict_file",
    "detect_layout",
    "detrex_to_idea",
    "detrex_model_kwargs",
    "load_official_into",
    "init_from_coco",
    "init_from_scratch",
    "REINIT_PATTERNS",
    "report_path_for",
    "require_weights",
    "make_init",
    "save_init",
]

DRIVE_FOLDER = "https://drive.google.com/drive/folders/1qD5m1NmK0kjE5hh-G17XUX751WsEG-h_"
DETREX_RELEASES = "https://github.com/IDEA-Research/detrex-storage/releases/download"


@dataclass(frozen=True)
class WeightSource:
    """A declared weight file: where it comes from and how to check it."""

    name: str
    filename: str
    layout: str  # 'idea' | 'detrex' | 'swin_backbone'
    backbone: str  # 'r50' | 'swinl'
    num_feature_levels: int
    sha256: str | None = None  # None: not published; the file's hash is recorded in the report
    urls: tuple[str, ...] = ()  # direct download URLs, tried in order
    manual: str | None = None  # where to get it by hand when there is no direct URL
    note: str = ""


SOURCES: dict[str, WeightSource] = {
    s.name: s
    for s in [
        WeightSource("idea_r50_4scale", "checkpoint0011_4scale.pth", "idea", "r50", 4,
                     "0bcd6b0c33d60ed33461ce6f02ce5797a819c7c02eb7e15b76adfb6df307955a", (), DRIVE_FOLDER,
                     "DINO-4scale R50, 12 epochs, 49.0 AP (562 MB, includes optimizer state)"),
        WeightSource("idea_r50_5scale", "checkpoint0011_5scale.pth", "idea", "r50", 5,
                     "1ccc1b6b7139813e4d3bfbeecfcf88347ebc226829769a0bf16c4a114c275cc0", (), DRIVE_FOLDER,
                     "DINO-5scale R50, 12 epochs"),
        WeightSource("idea_swinl_4scale", "checkpoint0011_4scale_swin.pth", "idea", "swinl", 4, None, (), DRIVE_FOLDER,
                     "DINO-4scale Swin-L, 12 epochs, 56.8 AP"),
        WeightSource("idea_swinl_5scale", "checkpoint0027_5scale_swin.pth", "idea", "swinl", 5,
                     "17ddce1592816a0c63a2edc94d4a0877ffeb086f397a6657e151c703a4c850b5", (), DRIVE_FOLDER,
                     "DINO-5scale Swin-L, 36 epochs, 58.5 AP"),
        WeightSource("detrex_r50_4scale", "dino_r50_4scale_12ep_49_2AP.pth", "detrex", "r50", 4, None,
                     (f"{DETREX_RELEASES}/v0.2.0/dino_r50_4scale_12ep_49_2AP.pth",), None, "detrex DINO-R50-4scale 12ep, 49.2 AP"),
        WeightSource("detrex_r50_5scale", "dino_r50_5scale_12ep.pth", "detrex", "r50", 5, None,
                     (f"{DETREX_RELEASES}/v0.2.1/dino_r50_5scale_12ep.pth",), None, "detrex DINO-R50-5scale 12ep, 49.6 AP"),
        WeightSource("detrex_swinl_4scale", "dino_swin_large_4scale_12ep.pth", "detrex", "swinl", 4, None,
                     (f"{DETREX_RELEASES}/v0.1.1/dino_swin_large_4scale_12ep.pth",), None, "detrex DINO-Swin-L-384-4scale 12ep, 56.9 AP"),
        WeightSource("detrex_swinl_5scale", "dino_swin_large_384_5scale_12ep.pth", "detrex", "swinl", 5, None,
                     (f"{DETREX_RELEASES}/v0.2.1/dino_swin_large_384_5scale_12ep.pth",), None, "detrex DINO-Swin-L-384-5scale 12ep, 57.5 AP"),
        WeightSource("swinl_in22k_384", "swin_large_patch4_window12_384_22k.pth", "swin_backbone", "swinl", 4, None,
                     ("https://github.com/SwinTransformer/storage/releases/download/v1.0.0/swin_large_patch4_window12_384_22k.pth",),
                     None, "ImageNet-22k Swin-L backbone only (keys containing 'head' are dropped)"),
    ]
}

# COCO category ids of the 80 contiguous detrex classes (row c of detrex = row COCO_IDS[c] of IDEA)
COCO_IDS: tuple[int, ...] = (
    1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 27, 28, 31, 32, 33, 34,
    35, 36, 37, 38, 39, 40, 41, 42, 43, 44, 46, 47, 48, 49, 50, 51, 52, 53, 54, 55, 56, 57, 58, 59, 60, 61, 62, 63,
    64, 65, 67, 70, 72, 73, 74, 75, 76, 77, 78, 79, 80, 81, 82, 84, 85, 86, 87, 88, 89, 90,
)

# keys re-initialised by the COCO -> YOPO init whatever their shape (class-dependent)
REINIT_PATTERNS: tuple[str, ...] = (
    r"^class_embed\.",
    r"^transformer\.decoder\.class_embed\.",
    r"^transformer\.enc_out_class_embed\.",
    r"^label_enc\.",
)


def default_source(backbone: str, num_feature_levels: int) -> str:
    """The official IDEA checkpoint for a backbone / scale count ('scratch' for the tiny backbone)."""
    if backbone in ("resnet_tiny", "tiny"):
        return "scratch"
    for s in SOURCES.values():
        if s.layout == "idea" and s.backbone == backbone and s.num_feature_levels == num_feature_levels:
            return s.name
    raise YopoError(f"no declared COCO-DINO checkpoint for backbone={backbone!r}, num_feature_levels={num_feature_levels}")


# --------------------------------------------------------------------------- files


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    """Hex SHA-256 of a file (:func:`yopo.io.file_digest`)."""
    return file_digest(path, "sha256", chunk)


def download(
    source: WeightSource | str,
    dest: str | os.PathLike,
    url: str | None = None,
    sha256: str | None = None,
    log: Callable[[str], None] = lambda m: print(m, file=sys.stderr),
    progress: bool = True,
) -> Path:
    """Download a declared weight file to ``dest``, resumable and checksummed.

    The transfer is :func:`yopo.data.download.fetch`'s (the dataset archives' downloader): bytes go
    to ``dest + '.part'``, an existing part is resumed with an HTTP Range request guarded by the
    server's ETag (a part that is already complete is finished, not refused with HTTP 416),
    dropped connections and 5xx replies are retried, and the file appears under ``dest`` only
    after its SHA-256 matched (when one is known), via an atomic rename. Each declared URL is
    tried in turn. An existing ``dest`` with the right hash is kept; one with another hash is an
    error (it is not silently replaced). Sources without a direct URL (the official Google Drive
    folder) raise :class:`DataError` saying where to put the file by hand.
    """
    src = SOURCES[source] if isinstance(source, str) else source
    dest = Path(dest)
    want = check_sha256(sha256 or src.sha256, f"weight source {src.name!r}")
    if dest.is_file():
        if want is None or sha256_file(dest) == want:
            log(f"{dest}: present" + (" (sha256 ok)" if want else ""))
            return dest
        raise DataError(f"{dest}: sha256 {sha256_file(dest)} differs from the declared {want}; remove it to download again")
    urls = (url,) if url else src.urls
    if not urls:
        raise DataError(
            f"{src.filename}: no direct download URL for source {src.name!r}; download it by hand from {src.manual} "
            f"and place it at {dest}" + (f" (sha256 {want})" if want else "")
        )
    errors = []
    for u in urls:
        try:
            return fetch(u, dest, want, progress=progress, log=log)
        except DataError as exc:
            errors.append(str(exc))
            log(str(exc))
    raise DataError(f"{src.filename}: download failed from {', '.join(urls)}: {'; '.join(errors)}")


def load_state_dict_file(path: str | os.PathLike) -> dict[str, Tensor]:
    """Tensors of a checkpoint file (``ckpt['model']`` or a bare state dict), loaded safely;
    a DistributedDataParallel ``module.`` prefix is removed."""
    obj = safe_torch_load(path)
    if isinstance(obj, Mapping) and "model" in obj and isinstance(obj["model"], Mapping):
        obj = obj["model"]
    if not isinstance(obj, Mapping) or not all(isinstance(v, Tensor) for v in obj.values()):
        raise DataError(f"{path}: no state dict found (expected a dict of tensors or a dict with 'model')")
    return _strip_module_prefix(obj)


def _strip_module_prefix(sd: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """``sd`` without the ``module.`` prefix that DistributedDataParallel adds to every key."""
    return {(k[7:] if k.startswith("module.") else k): v for k, v in sd.items()}


def detect_layout(sd: Mapping[str, Tensor]) -> str:
    """'idea', 'detrex' or 'swin_backbone', from the keys only that layout has."""
    if "transformer.level_embed" in sd:
        return "idea"
    if "transformer.level_embeds" in sd:
        return "detrex"
    if any(k.startswith("layers.0.blocks.0.") for k in sd):
        return "swin_backbone"
    first = ", ".join(list(sd)[:3])
    raise DataError(f"unknown checkpoint layout (neither IDEA DINO, detrex DINO nor a Swin backbone): none of "
                    f"'transformer.level_embed' (IDEA), 'transformer.level_embeds' (detrex), 'layers.0.blocks.0.*' "
                    f"(Swin) among its {len(sd)} keys (first: {first or 'none'})")


# --------------------------------------------------------------------------- detrex -> IDEA


_DETREX_RULES: list[tuple[str, str]] = [
    (r"^backbone\.stem\.conv1\.norm\.", "backbone.0.body.bn1."),
    (r"^backbone\.stem\.conv1\.weight$", "backbone.0.body.conv1.weight"),
    (r"^backbone\.res(\d)\.(\d+)\.shortcut\.norm\.", None),  # handled in code (stage index)
    (r"^backbone\.res(\d)\.(\d+)\.shortcut\.weight$", None),
    (r"^backbone\.res(\d)\.(\d+)\.conv(\d)\.norm\.", None),
    (r"^backbone\.res(\d)\.(\d+)\.conv(\d)\.weight$", None),
    (r"^neck\.convs\.(\d+)\.conv\.", r"input_proj.\1.0."),
    (r"^neck\.convs\.(\d+)\.norm\.", r"input_proj.\1.1."),
    (r"^transformer\.level_embeds$", "transformer.level_embed"),
    (r"^transformer\.encoder\.layers\.(\d+)\.attentions\.0\.", r"transformer.encoder.layers.\1.self_attn."),
    (r"^transformer\.encoder\.layers\.(\d+)\.norms\.0\.", r"transformer.encoder.layers.\1.norm1."),
    (r"^transformer\.encoder\.layers\.(\d+)\.norms\.1\.", r"transformer.encoder.layers.\1.norm2."),
    (r"^transformer\.encoder\.layers\.(\d+)\.ffns\.0\.layers\.0\.0\.", r"transformer.encoder.layers.\1.linear1."),
    (r"^transformer\.encoder\.layers\.(\d+)\.ffns\.0\.layers\.1\.", r"transformer.encoder.layers.\1.linear2."),
    (r"^transformer\.decoder\.layers\.(\d+)\.attentions\.0\.attn\.", r"transformer.decoder.layers.\1.self_attn."),
    (r"^transformer\.decoder\.layers\.(\d+)\.attentions\.1\.", r"transformer.decoder.layers.\1.cross_attn."),
    (r"^transformer\.decoder\.layers\.(\d+)\.norms\.0\.", r"transformer.decoder.layers.\1.norm2."),
    (r"^transformer\.decoder\.layers\.(\d+)\.norms\.1\.", r"transformer.decoder.layers.\1.norm1."),
    (r"^transformer\.decoder\.layers\.(\d+)\.norms\.2\.", r"transformer.decoder.layers.\1.norm3."),
    (r"^transformer\.decoder\.layers\.(\d+)\.ffns\.0\.layers\.0\.0\.", r"transformer.decoder.layers.\1.linear1."),
    (r"^transformer\.decoder\.layers\.(\d+)\.ffns\.0\.layers\.1\.", r"transformer.decoder.layers.\1.linear2."),
    (r"^transformer\.(tgt_embed|enc_output|enc_output_norm|decoder\.norm|decoder\.ref_point_head)\.", r"transformer.\1."),
    (r"^backbone\.", "backbone.0."),  # Swin (detectron2 wrapper, same inner layout)
]


def _detrex_key(key: str, num_dec_layers: int, extra_level: int) -> str | None:
    m = re.match(r"^backbone\.res(\d)\.(\d+)\.(shortcut|conv(\d))\.(norm\.)?(.+)$", key)
    if m:
        stage, block, kind, conv_i, norm, rest = m.groups()
        prefix = f"backbone.0.body.layer{int(stage) - 1}.{block}."
        if kind == "shortcut":
            return prefix + ("downsample.1." if norm else "downsample.0.") + rest
        return prefix + (f"bn{conv_i}." if norm else f"conv{conv_i}.") + rest
    m = re.match(r"^neck\.extra_convs\.0\.(conv|norm)\.(.+)$", key)
    if m:
        return f"input_proj.{extra_level}.{0 if m.group(1) == 'conv' else 1}.{m.group(2)}"
    m = re.match(r"^(class_embed|bbox_embed)\.(\d+)\.(.+)$", key)
    if m:
        head, idx, rest = m.group(1), int(m.group(2)), m.group(3)
        if idx == num_dec_layers:
            return f"transformer.enc_out_{head}.{rest}"
        return f"{head}.{idx}.{rest}"
    if re.match(r"^transformer\.decoder\.(class_embed|bbox_embed)\.", key):
        return None  # aliases of the top-level heads
    if key == "label_enc.weight":
        return key
    for pat, rep in _DETREX_RULES:
        if rep is not None and re.match(pat, key):
            return re.sub(pat, rep, key)
    return None


def detrex_model_kwargs() -> dict[str, Any]:
    """DINO kwargs matching a detrex model (besides backbone / scales)."""
    return {"share_heads": False, "pe_temperature": 10000.0, "pe_offset": -0.5, "num_classes": 91, "num_queries": 900}


def detrex_to_idea(sd: Mapping[str, Tensor], num_dec_layers: int = 6, num_feature_levels: int = 4) -> tuple[dict[str, Tensor], dict[str, list[str]]]:
    """Rename a detrex DINO state dict to the IDEA/yopo layout with per-layer heads
    (``class_embed.{l}``, ``bbox_embed.{l}``; also written as ``transformer.decoder.*`` aliases).

    The 80 contiguous class rows go to rows COCO_IDS of 91 (other rows: weight 0, bias -100,
    i.e. never scored); ``label_enc`` (80 rows) goes to rows COCO_IDS of 92 (others 0).
    Returns (state dict, {'mapped': [...], 'ignored': [...]}) in detrex names.
    """
    out: dict[str, Tensor] = {}
    mapped, ignored = [], []
    extra = num_feature_levels - 1
    ids = torch.tensor(COCO_IDS)
    for key, val in sd.items():
        new = _detrex_key(key, num_dec_layers, extra)
        if new is None:
            ignored.append(key)
            continue
        is_class_head = re.search(r"class_embed(\.\d+)?\.(weight|bias)$", new) is not None
        if is_class_head and val.shape[0] != len(COCO_IDS):
            # the 80 rows go to the COCO ids: another count is not a COCO detrex model
            raise DataError(f"detrex checkpoint key {key}: {val.shape[0]} class rows, expected {len(COCO_IDS)} "
                            "(the 80 COCO classes of a detrex COCO model)")
        if new.endswith("class_embed.weight") or re.search(r"class_embed(\.\d+)?\.weight$", new):
            full = val.new_zeros((91, val.shape[1]))
            full[ids] = val
            val = full
        elif re.search(r"class_embed(\.\d+)?\.bias$", new):
            full = val.new_full((91,), -100.0)
            full[ids] = val
            val = full
        elif new == "label_enc.weight" and val.shape[0] == len(COCO_IDS):
            full = val.new_zeros((92, val.shape[1]))
            full[ids] = val
            val = full
        out[new] = val
        mapped.append(key)
    for key in list(out):
        m = re.match(r"^(class_embed|bbox_embed)\.(\d+)\.(.+)$", key)
        if m:
            out[f"transformer.decoder.{key}"] = out[key]
    return out, {"mapped": mapped, "ignored": ignored}


# --------------------------------------------------------------------------- loading / init


def _same_values(a: Tensor, b: Tensor) -> bool:
    """Whether two checkpoint tensors hold the same values (meta tensors: assumed, they have none;
    a shape mismatch is left to ``load_state_dict``, whose error names the key)."""
    if a is b or a.is_meta or b.is_meta or a.shape != b.shape:
        return True
    if a.dtype != b.dtype:
        return False
    if a.device == b.device and a.data_ptr() == b.data_ptr() and a.stride() == b.stride():
        return True  # one storage, as torch.load gives the aliases of a saved shared head (NaN included)
    return torch.equal(a, b.to(a.device))


def _check_shared_tensors(model: nn.Module, sd: Mapping[str, Tensor]) -> None:
    """Raise :class:`DataError` when several keys of ``sd`` fill one shared tensor of ``model``
    with different values.

    A module registered under several names (IDEA DINO's shared class / box heads: every
    decoder layer index, under ``class_embed.*`` and ``transformer.decoder.class_embed.*``) is one
    tensor in the model; ``load_state_dict`` copies each key into it in turn, so without this
    check the last key would win silently and a strict load would still report nothing missing.
    """
    groups: dict[int, list[str]] = {}
    for name, tensor in model.state_dict(keep_vars=True).items():
        if name in sd:  # the same Parameter object under every alias name (id, not data_ptr: meta has none)
            groups.setdefault(id(tensor), []).append(name)
    bad = [(names[0], [n for n in names[1:] if not _same_values(sd[names[0]], sd[n])]) for names in groups.values()]
    bad = [(first, differ) for first, differ in bad if differ]
    if bad:
        first, differ = bad[0]
        shown = ", ".join(differ[:3]) + (f" (and {len(differ) - 3} more)" if len(differ) > 3 else "")
        more = f" (so do the keys of {len(bad) - 1} more shared tensor(s))" if len(bad) > 1 else ""
        raise DataError(
            f"checkpoint key {first} differs from {shown}, yet they fill one shared tensor of the model{more}: "
            "the checkpoint has unshared (per-layer) heads (e.g. IDEA DINO trained with dec_pred_class_embed_share / "
            "dec_pred_bbox_embed_share False); build the model with share_heads=False"
        )


def load_official_into(model: nn.Module, path_or_sd: str | os.PathLike | Mapping[str, Tensor], strict: bool = True) -> dict[str, Any]:
    """Load an IDEA (or detrex, converted) checkpoint into a DINO of the same configuration.

    A DistributedDataParallel ``module.`` prefix is removed (file or mapping). A detrex file
    loaded into a shared-head model gets layer L-1's heads for every layer, as in
    :func:`make_init`, with the same ``info['note']``. Otherwise keys that fill one shared
    tensor must hold equal values (:class:`DataError` naming them: unshared heads).
    """
    sd = _strip_module_prefix(path_or_sd) if isinstance(path_or_sd, Mapping) else load_state_dict_file(path_or_sd)
    layout = detect_layout(sd)
    info: dict[str, Any] = {"layout": layout}
    if layout == "detrex":
        n_dec = len(getattr(model, "class_embed", [])) or 6
        sd, conv = detrex_to_idea(sd, n_dec, getattr(model, "num_feature_levels", 4))
        info["ignored"] = conv["ignored"]
        if getattr(model, "share_heads", True):  # as make_init: a deliberate, reported choice
            info["note"] = _share_detrex_heads(sd, n_dec)
    elif layout != "idea":
        raise DataError(f"checkpoint layout {layout!r} cannot be loaded into a detector")
    _check_shared_tensors(model, sd)
    res = model.load_state_dict(sd, strict=strict)
    info["missing"], info["unexpected"] = list(res.missing_keys), list(res.unexpected_keys)
    return info


def _reinit(key: str, patterns: tuple[str, ...]) -> bool:
    return any(re.search(p, key) for p in patterns)


@dataclass
class InitReport:
    source: dict[str, Any]
    target: dict[str, Any]
    loaded: list[str] = field(default_factory=list)
    reduced: dict[str, str] = field(default_factory=dict)
    reinitialised: list[str] = field(default_factory=list)
    new: list[str] = field(default_factory=list)
    ignored: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["counts"] = {k: len(d[k]) for k in ("loaded", "reduced", "reinitialised", "new", "ignored")}
        return d


def init_from_coco(
    model: nn.Module,
    source_sd: Mapping[str, Tensor],
    source_info: Mapping[str, Any] | None = None,
    reinit_patterns: tuple[str, ...] = REINIT_PATTERNS,
) -> InitReport:
    """Initialise ``model`` (YOPO or DINO with K classes, Q queries) from a COCO-DINO state dict
    in the IDEA layout, in place.

    * same name and shape -> copied (``loaded``), except keys matching ``reinit_patterns``
      (class heads, ``label_enc``), which keep the model's fresh init (``reinitialised``);
    * ``transformer.tgt_embed.weight`` with more source rows -> first Q rows (``reduced``);
    * any other shape mismatch -> error naming the key (nothing is half-loaded);
    * source keys that fill one shared tensor of the model (the shared heads) with different
      values -> error naming them (the checkpoint has unshared heads; nothing is loaded);
    * keys of the model absent from the source -> ``new`` (e.g. the pose head);
    * source keys the model lacks -> ``ignored``.
    """
    target = model.state_dict()
    report = InitReport(source=dict(source_info or {}), target={
        "num_classes": getattr(model, "num_classes", None), "num_queries": getattr(model, "num_queries", None),
        "class": type(model).__name__,
    })
    update: dict[str, Tensor] = {}
    for key, tval in target.items():
        if key not in source_sd:
            report.new.append(key)
            continue
        sval = source_sd[key]
        if _reinit(key, reinit_patterns):
            report.reinitialised.append(key)
            continue
        if tuple(sval.shape) == tuple(tval.shape):
            update[key] = sval.to(tval.dtype)
            report.loaded.append(key)
        elif key.endswith("tgt_embed.weight") and sval.dim() == 2 and sval.shape[1] == tval.shape[1] and sval.shape[0] >= tval.shape[0]:
            update[key] = sval[: tval.shape[0]].to(tval.dtype).clone()
            report.reduced[key] = (
                f"{sval.shape[0]} -> {tval.shape[0]} rows: first {tval.shape[0]} rows (content queries of the "
                f"{tval.shape[0]} best-ranked encoder proposals; top-k selection is sorted)"
            )
        else:
            raise DataError(f"{key}: shape {tuple(sval.shape)} in the COCO checkpoint, {tuple(tval.shape)} in the model; "
                            "the backbone / scales / widths of params.yaml must match the checkpoint")
    report.ignored = [k for k in source_sd if k not in target]
    _check_shared_tensors(model, update)  # e.g. per-layer box heads into the shared head
    model.load_state_dict(update, strict=False)
    return report


def init_from_scratch(model: nn.Module, seed: int | None = None) -> InitReport:
    """Report for a freshly initialised model (the tiny/synthetic configuration)."""
    return InitReport(
        source={"name": "scratch", "seed": seed},
        target={"num_classes": getattr(model, "num_classes", None), "num_queries": getattr(model, "num_queries", None),
                "class": type(model).__name__},
        new=list(model.state_dict().keys()),
    )


def report_path_for(checkpoint_path: str | os.PathLike) -> Path:
    """``results/init/r50_nocs_init.pth`` -> ``results/init/r50_nocs_init.json``."""
    return Path(checkpoint_path).with_suffix(".json")


def save_init(model: nn.Module, report: InitReport, out: str | os.PathLike, meta: Mapping[str, Any] | None = None) -> tuple[Path, Path]:
    """Write the init checkpoint ``{'model': state_dict, 'meta': ...}`` and its JSON report, atomically."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(out, "wb") as f:
        torch.save({"model": model.state_dict(), "meta": dict(meta or {})}, f)
    rep = report_path_for(out)
    write_json_atomic(rep, report.to_json())
    return out, rep


def _share_detrex_heads(sd: dict[str, Tensor], num_dec_layers: int) -> str:
    """A shared-head model gets the last decoder layer's box head for every layer (the
    per-layer detrex heads cannot all be kept); returns a note for the report."""
    last = num_dec_layers - 1
    for key in list(sd):
        m = re.match(r"^(transformer\.decoder\.)?(bbox_embed|class_embed)\.(\d+)\.(.+)$", key)
        if m and int(m.group(3)) != last:
            sd[key] = sd[f"{m.group(1) or ''}{m.group(2)}.{last}.{m.group(4)}"]
    return f"detrex per-layer heads: layer {last}'s box head used for all layers (shared-head model)"


def require_weights(source: str, weights: str | os.PathLike | None) -> WeightSource:
    """The declared source of ``weights``; a clear error when the name or the file is wrong."""
    if source not in SOURCES:
        raise YopoError(f"unknown init source {source!r}; choose 'scratch' or one of {', '.join(SOURCES)}")
    src = SOURCES[source]
    if weights is None:
        raise YopoError(f"init source {source!r} needs the weight file ({src.filename}): pass --weights")
    if not Path(weights).is_file():
        raise DataError(f"{weights}: weight file not found (download it with `python -m yopo init --fetch {source} "
                        f"--dest {weights}`" + (f", or by hand from {src.manual}" if src.manual else "") + ")")
    return src


def make_init(
    model: nn.Module,
    out: str | os.PathLike,
    source: str,
    weights: str | os.PathLike | None = None,
    seed: int | None = None,
    verify_sha256: bool = True,
) -> tuple[Path, Path, InitReport]:
    """Write ``out`` (init checkpoint) and ``out.with_suffix('.json')`` (report).

    ``source`` is a name of :data:`SOURCES` (``weights`` = the downloaded file) or 'scratch'
    (``model`` as freshly built, e.g. for the tiny configuration).
    """
    if source == "scratch":
        report = init_from_scratch(model, seed)
        path, rep = save_init(model, report, out, {"source": "scratch", "seed": seed})
        return path, rep, report
    src = require_weights(source, weights)
    weights = Path(weights)
    digest = sha256_file(weights)
    if verify_sha256 and src.sha256 and digest != src.sha256:
        raise DataError(f"{weights}: sha256 {digest} differs from the declared {src.sha256} of {src.filename}")
    sd = load_state_dict_file(weights)
    layout = detect_layout(sd)
    info: dict[str, Any] = {"name": source, "file": str(weights), "filename": src.filename, "sha256": digest,
                            "declared_sha256": src.sha256, "layout": layout}
    n_dec = len(getattr(model, "class_embed", [])) or 6
    if layout == "detrex":
        sd, conv = detrex_to_idea(sd, n_dec, getattr(model, "num_feature_levels", 4))
        info["detrex_ignored"] = conv["ignored"]
        if getattr(model, "share_heads", True):
            info["note"] = _share_detrex_heads(sd, n_dec)
    elif layout != "idea":
        raise DataError(f"{weights}: layout {layout!r} is not a COCO-DINO detector checkpoint")
    report = init_from_coco(model, sd, info)
    path, rep = save_init(model, report, out, {"source": source, "sha256": digest, "seed": seed})
    return path, rep, report
