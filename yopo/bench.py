"""Inference time of YOPO and where it goes (paper, "Inference Time & Bottleneck Analysis").

Two measurements on the same network and synthetic input batch:

1. **End to end** (no hooks): forward pass + post-processing (top-N selection), timed over
   ``images`` images after ``warmup`` untimed passes; gives ms per image and FPS.
2. **Breakdown** (forward hooks): time spent inside the backbone (``model.backbone``), the
   transformer (``model.transformer``: encoder, query selection, decoder with its box
   refinement) and the pose heads (``model.pose_head`` on every decoder layer's queries plus
   ``model.interm_pose_head`` on the proposals); ``other`` is the rest of the forward (input
   projections, positional encodings, class/box heads of the output). On CUDA every hook
   synchronises the device so the intervals are the kernels' and not their launches; that
   costs a little, which is why the end-to-end figure comes from the un-hooked run.

Timings do not depend on the weight values, so a randomly initialised network of the same
configuration is timed. Paper (one RTX A6000): R50 49.7 ms/img (~20 FPS): backbone 7.4,
transformer 33.1, pose head 9.1; Swin-L 124.5 ms/img (~8 FPS): 49.1, 66.1, 9.1 (the pose
head ~9.1 ms regardless of the backbone).
"""

from __future__ import annotations

import platform
import statistics
import time
from contextlib import contextmanager
from typing import Any, Callable, Iterator, Mapping, Sequence

import torch
from torch import nn

from .evaluation.paper_numbers import INFERENCE_MS as _PAPER
from .io import ConfigError

__all__ = ["PAPER_MS", "PARTS", "benchmark_model", "part_timer", "time_breakdown"]

#: The paper's figures (ms per image on one RTX A6000), by backbone (from yopo.evaluation.paper_numbers).
PAPER_MS: dict[str, dict[str, float]] = {
    key: {part: float(_PAPER[label][f"{part}_ms"]) for part in ("backbone", "transformer", "pose_head", "total")}
    for key, label in (("r50", "R50"), ("swinl", "Swin-L"))
}
#: The parts of the breakdown, with the attribute names of the modules they time.
PARTS: dict[str, tuple[str, ...]] = {
    "backbone": ("backbone",),
    "transformer": ("transformer",),
    "pose_head": ("pose_head", "interm_pose_head"),
}


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _submodule(model: nn.Module, name: str) -> nn.Module | None:
    """``model``'s submodule at the dotted path ``name`` (``transformer.encoder``, ``backbone.0``); None if absent."""
    try:
        return model.get_submodule(name)
    except AttributeError:
        return None


class _PartTimer:
    """Accumulates wall time between pre- and post-forward hooks of the modules of each part.

    ``parts`` maps a part name to the dotted module paths it times (default :data:`PARTS`).
    """

    def __init__(self, model: nn.Module, device: torch.device, parts: Mapping[str, Sequence[str]] = PARTS) -> None:
        self.device = device
        self.parts = {p: tuple(names) for p, names in parts.items()}
        self.totals: dict[str, float] = dict.fromkeys(self.parts, 0.0)
        self.calls: dict[str, int] = dict.fromkeys(self.parts, 0)
        self._start: dict[int, float] = {}
        self._handles = []
        for part, names in self.parts.items():
            for name in names:
                module = _submodule(model, name)
                if module is None:
                    continue
                # A ModuleList (DINO keeps the backbone in one) is never called itself: time its members.
                members = list(module) if isinstance(module, nn.ModuleList) else [module]
                for m in members:
                    self._handles.append(m.register_forward_pre_hook(self._pre(m)))
                    self._handles.append(m.register_forward_hook(self._post(m, part)))
        self.missing = [p for p, names in self.parts.items() if not any(_submodule(model, n) is not None for n in names)]

    def _pre(self, module: nn.Module) -> Callable:
        def hook(mod: nn.Module, args: Any) -> None:
            _sync(self.device)
            self._start[id(module)] = time.perf_counter()

        return hook

    def _post(self, module: nn.Module, part: str) -> Callable:
        def hook(mod: nn.Module, args: Any, out: Any) -> None:
            _sync(self.device)
            self.totals[part] += time.perf_counter() - self._start.pop(id(module))
            self.calls[part] += 1

        return hook

    def reset(self) -> None:
        self.totals = dict.fromkeys(self.parts, 0.0)
        self.calls = dict.fromkeys(self.parts, 0)

    def remove(self) -> None:
        for h in self._handles:
            h.remove()


@contextmanager
def part_timer(model: nn.Module, device: torch.device,
               parts: Mapping[str, Sequence[str]] = PARTS) -> Iterator[_PartTimer]:
    """Hooks that time ``parts`` (part name -> dotted module paths) of ``model`` while the block runs.

    The timer's ``totals`` (seconds) and ``calls`` accumulate per part until ``reset()``; on
    CUDA every hook synchronises ``device``. Parts none of whose modules exist are listed in
    ``missing``. The hooks are removed on exit.
    """
    timer = _PartTimer(model, device, parts)
    try:
        yield timer
    finally:
        timer.remove()


def _inputs(batch_size: int, width: int, height: int, device: torch.device) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    images = torch.randn((batch_size, 3, height, width), generator=g)
    K = torch.tensor([[591.0, 0.0, width / 2 - 0.5], [0.0, 590.0, height / 2 - 0.5], [0.0, 0.0, 1.0]])
    return {
        "images": images.to(device),
        "masks": torch.zeros((batch_size, height, width), dtype=torch.bool, device=device),
        "intrinsics": K.expand(batch_size, 3, 3).contiguous().to(device),
        "image_sizes": torch.tensor([[height, width]] * batch_size, device=device),
    }


def time_breakdown(
    model: nn.Module,
    forward: Callable[[], Any],
    postprocess: Callable[[Any], Any],
    iterations: int,
    warmup: int,
    device: torch.device,
    batch_size: int = 1,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Time ``postprocess(forward())`` end to end, then the parts of :data:`PARTS` with hooks.

    Returns ms **per image**, medians over the iterations (``total``, ``forward`` and
    ``postprocess`` of the un-hooked run, each part and ``forward_hooked`` of the hooked run,
    ``other`` = ``forward_hooked`` less the parts), the mean end-to-end time (``total_mean``),
    ``fps`` (from the median total) and ``share`` (percent of the hooked forward per part).
    Each figure is its own median, so ``forward + postprocess`` need not equal ``total``.
    """
    if iterations < 1:
        raise ConfigError(f"bench: images must be at least the batch size ({batch_size}); got {iterations} iterations")
    with torch.inference_mode():
        for _ in range(warmup):
            postprocess(forward())
        _sync(device)
        totals, fwds, posts = [], [], []
        for i in range(iterations):
            t0 = time.perf_counter()
            out = forward()
            _sync(device)
            t1 = time.perf_counter()
            postprocess(out)
            _sync(device)
            t2 = time.perf_counter()
            totals.append(t2 - t0)
            fwds.append(t1 - t0)
            posts.append(t2 - t1)
            if log and (i + 1) % max(1, iterations // 5) == 0:
                log(f"bench: end to end {i + 1}/{iterations}, {1000 * statistics.median(totals) / batch_size:.1f} ms/img")
        with part_timer(model, device) as timer:
            forward()  # one hooked pass untimed (hook overheads warm up)
            hooked, per_part = [], {p: [] for p in PARTS}
            for _ in range(iterations):
                timer.reset()
                _sync(device)
                t0 = time.perf_counter()
                forward()
                _sync(device)
                hooked.append(time.perf_counter() - t0)
                for p in PARTS:
                    per_part[p].append(timer.totals[p])
            calls = dict(timer.calls)
            missing = timer.missing
    # Medians: robust to the odd slow iteration (shared machines, clock changes).
    per_img = 1000 / batch_size
    parts = {p: per_img * statistics.median(v) for p, v in per_part.items()}
    total = per_img * statistics.median(totals)
    fwd = per_img * statistics.median(fwds)
    hooked_ms = per_img * statistics.median(hooked)
    res: dict[str, Any] = {
        "total": total,
        "total_mean": per_img * statistics.mean(totals),
        "forward": fwd,
        "postprocess": per_img * statistics.median(posts),
        **parts,
        "other": max(0.0, hooked_ms - sum(parts.values())),
        "forward_hooked": hooked_ms,
        "fps": 1000.0 / total if total > 0 else float("inf"),
        "share": {p: 100.0 * parts[p] / hooked_ms if hooked_ms > 0 else 0.0 for p in PARTS},
        "calls_per_forward": calls,
    }
    if missing:
        res["missing_parts"] = missing
    return res


def benchmark_model(
    params: Mapping[str, Any],
    images: int = 100,
    warmup: int = 10,
    input_size: Sequence[int] = (640, 480),
    batch_size: int = 1,
    device: str = "auto",
    num_classes: int = 6,
    amp: bool = False,
    label: str | None = None,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Build the network of ``params`` (random weights) and time it on ``images`` images.

    Returns a JSON-ready dict: configuration (label, backbone, device name, input size,
    batch size, parameter count, torch version, AMP) and the ms per image of
    :func:`time_breakdown`, with the paper's figures for the backbone when it has them.
    """
    from .model import build_model
    from .postprocess import PostprocessOptions, postprocess
    from .io import resolve_device

    if batch_size < 1 or images < batch_size:
        raise ConfigError(f"bench: need images >= batch_size >= 1 (images={images}, batch_size={batch_size})")
    dev = resolve_device(device)  # a ConfigError naming --device for "gpu" or CUDA without CUDA
    torch.manual_seed(0)
    model = build_model(params, num_classes=num_classes).to(dev).eval()
    width, height = int(input_size[0]), int(input_size[1])
    inp = _inputs(batch_size, width, height, dev)
    options = PostprocessOptions.from_params(params.get("evaluation"))
    use_amp = bool(amp and dev.type == "cuda")

    def forward() -> Any:
        with torch.autocast(device_type=dev.type, dtype=torch.bfloat16, enabled=use_amp):
            return model(inp["images"], inp["masks"], intrinsics=inp["intrinsics"], image_sizes=inp["image_sizes"])

    def post(out: Any) -> Any:
        return postprocess(out, inp["image_sizes"], **options.kwargs())

    try:  # one untimed pass: an input the network cannot take fails here with a clear message
        with torch.inference_mode():
            post(forward())
    except torch.cuda.OutOfMemoryError:
        raise  # the input is fine; the device is too small (say so as torch does, not as a bad --input-size)
    except (RuntimeError, ValueError) as exc:
        raise ConfigError(f"bench: the {params['model']['backbone']} network fails on a {width}x{height} input "
                          f"(--input-size) at batch size {batch_size}: {exc}") from exc
    iterations = images // batch_size
    timing = time_breakdown(model, forward, post, iterations, warmup, dev, batch_size, log)
    backbone = params["model"]["backbone"]
    key = {"resnet_tiny": "tiny"}.get(backbone, backbone)
    ms = timing
    return {
        # flat keys read by yopo.evaluation.tables (inference_time table)
        "total_ms": round(ms["total"], 3),
        "fps": round(ms["fps"], 3),
        "backbone_ms": round(ms["backbone"], 3),
        "transformer_ms": round(ms["transformer"], 3),
        "pose_head_ms": round(ms["pose_head"], 3),
        "label": label or key,
        "backbone": backbone,
        "device": torch.cuda.get_device_name(dev) if dev.type == "cuda" else f"cpu ({platform.processor() or platform.machine()}, {torch.get_num_threads()} threads)",
        "input_size": [width, height],
        "batch_size": batch_size,
        "images": iterations * batch_size,
        "warmup": warmup,
        "amp_bf16": use_amp,
        "parameters_M": round(sum(p.numel() for p in model.parameters()) / 1e6, 3),
        "num_queries": int(params["model"]["num_queries"]),
        "torch": torch.__version__,
        # ms per image only: fps (not a time) is the flat key above
        "ms_per_image": {k: round(v, 3) for k, v in timing.items() if isinstance(v, float) and k != "fps"},
        "share_percent": {k: round(v, 1) for k, v in timing["share"].items()},
        "calls_per_forward": timing["calls_per_forward"],
        "paper_ms_per_image_a6000": PAPER_MS.get(key),
        **({"missing_parts": timing["missing_parts"]} if "missing_parts" in timing else {}),
    }
