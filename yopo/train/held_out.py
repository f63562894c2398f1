"""The held-out evaluation run during training (``eval_fn`` of :class:`yopo.train.engine.Trainer`)."""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping

import torch
from torch import nn
from torch.utils.data import Dataset

from ..postprocess import PostprocessOptions

__all__ = ["HeldOutEvaluator", "held_out_evaluator"]


@contextlib.contextmanager
def _inference(model: nn.Module) -> Iterator[None]:
    """``model`` in eval mode without gradients for the block, then in its previous mode again
    (the trainer hands over the model it goes on training)."""
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            yield
    finally:
        model.train(was_training)


class HeldOutEvaluator:
    """``eval_fn`` for :class:`Trainer`: predictions on a held-out dataset -> the evaluation metrics.

    Runs the model in eval mode without gradients (its mode is restored afterwards) on the first
    ``max_images`` images (all when None) of ``dataset`` (a ``YopoDataset`` with ``train=False``),
    post-processes with ``yopo.postprocess`` (``options``:
    ``top_n``, ``score_threshold``, selection and NMS of ``params['evaluation']``, see
    :class:`yopo.postprocess.PostprocessOptions`), and evaluates with ``yopo.evaluation.evaluate``
    under ``protocol``. Returns the mean metrics in percent with lower-case keys (``iou25``,
    ``iou50``, ``iou75``, ``5deg2cm``, ..., ``10deg10cm``, ``10deg``, ``10cm``) and ``eval_images``.
    If ``predictions_dir`` is given, the records are also written there (``step_XXXXXXX.npz``).
    """

    def __init__(self, dataset: Dataset, collate_fn: Callable, device: torch.device | str, protocol: str = "nocs",
                 options: PostprocessOptions | None = None, max_images: int | None = None,
                 batch_size: int = 4, predictions_dir: str | Path | None = None) -> None:
        self.dataset = dataset
        self.collate_fn = collate_fn
        self.device = torch.device(device)
        self.protocol = protocol
        self.options = options if options is not None else PostprocessOptions()
        n = len(dataset)  # type: ignore[arg-type]
        self.indices = list(range(n if max_images is None else min(n, int(max_images))))
        self.batch_size = batch_size
        self.predictions_dir = Path(predictions_dir) if predictions_dir else None

    def predict_records(self, model: nn.Module) -> list[dict[str, Any]]:
        """The post-processed prediction records of the selected images (the model in eval mode
        without gradients, then in its previous mode again)."""
        from ..postprocess import postprocess, to_prediction_records

        records: list[dict[str, Any]] = []
        with _inference(model):
            for i in range(0, len(self.indices), self.batch_size):
                images, masks, targets = self.collate_fn([self.dataset[j] for j in self.indices[i:i + self.batch_size]])
                images, masks = images.to(self.device), masks.to(self.device)
                intrinsics = torch.stack([t["K"] for t in targets]).to(self.device, images.dtype)
                sizes = torch.stack([t["size_hw"] for t in targets]).to(self.device)
                outputs = model(images, masks, intrinsics, sizes)
                dets = postprocess(outputs, sizes.cpu(), **self.options.kwargs())
                records.extend(to_prediction_records(dets, targets))
        return records

    def __call__(self, model: nn.Module, step: int, epoch: int) -> dict[str, float]:
        """The metrics of ``model`` at ``step`` / ``epoch`` (see the class; eval mode and no
        gradients through :meth:`predict_records`)."""
        from ..evaluation import evaluate, write_predictions

        records = self.predict_records(model)
        if self.predictions_dir is not None:
            from ..evaluation import get_protocol

            write_predictions(self.predictions_dir / f"step_{step:07d}.npz", records, get_protocol(self.protocol).categories)
        result = evaluate(records, self.protocol)
        out = {k.lower(): (float(v) if v is not None else float("nan")) for k, v in result["mean"].items()}
        out["eval_images"] = len(records)
        return out


def held_out_evaluator(params: Mapping[str, Any], val_index: str | Path, device: torch.device | str,
                       batch_size: int = 4) -> HeldOutEvaluator:
    """The held-out evaluator of a training run: ``val_index`` read with the run's params (test-time
    transforms), post-processed and scored as ``params['evaluation']`` says, on the first
    ``train.eval_max_images`` images (all when null)."""
    from ..data.dataset import build_dataset, collate_fn

    ev = params.get("evaluation", {})
    val_set = build_dataset(str(val_index), dict(params), train=False)
    return HeldOutEvaluator(val_set, collate_fn, device, protocol=ev.get("protocol", "nocs"),
                            options=PostprocessOptions.from_params(ev),
                            max_images=params["train"].get("eval_max_images"), batch_size=batch_size)
