"""Init files and the ablations: one `yopo init` file per backbone serves every variant of the
pose head (its tensors of other shapes keep the model's own initialisation); everything else
loads strictly."""

from __future__ import annotations

import pytest
import torch

from yopo.config import load_params, variant_names
from yopo.model import build_model
from yopo.model.checkpoints import make_init
from yopo.train.checkpoint import CheckpointError
from yopo.train.stage import POSE_HEAD_MODULES, init_fit, load_init_weights

ABLATION_TABLES = ("t3_", "t4_", "t5_", "t6_")


def _tiny(*overrides):
    torch.manual_seed(0)
    return build_model(load_params(variant="tiny", overrides=list(overrides)), num_classes=6)


def test_a_pose_head_ablation_loads_the_base_init_and_keeps_its_own_pose_head(tmp_path):
    init = tmp_path / "tiny_init.pth"
    base = _tiny()
    make_init(base, init, "scratch", seed=0)
    torch.manual_seed(1)
    ablation = build_model(load_params(variant="tiny", overrides=["model.pose_head.class_wise=false",
                                                                  "model.pose_head.box_conditioning=[]"]), 6)
    before = {k: v.clone() for k, v in ablation.state_dict().items()}
    kept = load_init_weights(ablation, init)
    assert kept and all(k.split(".", 1)[0] in POSE_HEAD_MODULES for k in kept)
    assert "pose_head.rot.layers.2.weight" in kept and "pose_head.depth.layers.0.weight" in kept
    after, source = ablation.state_dict(), base.state_dict()
    for k, v in after.items():
        assert torch.equal(v, before[k] if k in kept else source[k]), k
    # the base variant takes every tensor from its init file
    assert load_init_weights(_tiny(), init) == []


def test_a_trained_model_must_fit_exactly(tmp_path):
    # a joint model.pt (RFT's init) holds trained pose heads: a mismatch there is an error
    path = tmp_path / "model.pt"
    torch.save({"format": "yopo-model", "model": _tiny().state_dict()}, path)
    with pytest.raises(CheckpointError, match="shape mismatch 12: pose_head"):
        load_init_weights(_tiny("model.pose_head.class_wise=false", "model.pose_head.box_conditioning=[]"), path)


def test_init_files_fit_only_where_the_detector_matches():
    own = {"backbone.w": (4, 4), "pose_head.depth.w": (8, 12), "interm_pose_head.rot.b": (36,)}
    init = {"backbone.w": (4, 4), "pose_head.depth.w": (8, 8), "interm_pose_head.rot.b": (6,), "pose_head.extra": (2,)}
    assert init_fit(own, init, True) == (["pose_head.depth.w", "interm_pose_head.rot.b"], [], [], [])
    kept, missing, unexpected, reshaped = init_fit(own, init, False)
    assert kept == [] and unexpected == ["pose_head.extra"] and len(reshaped) == 2
    assert init_fit({"backbone.w": (4, 8)}, {"backbone.w": (4, 4)}, True)[3] == ["backbone.w (4, 4) vs (4, 8)"]


def _shapes(variant):
    params = load_params(variant=variant)
    with torch.device("meta"):  # shapes only: no memory, no initialisation work
        model = build_model(params, num_classes=6)
    return params, {k: tuple(v.shape) for k, v in model.state_dict().items()}


def test_every_ablation_run_fits_the_init_of_its_backbone():
    # the workflow builds one init per backbone from the backbone's variant (init_variant)
    wf = load_params()["workflow"]["backbones"]
    inits = {b: _shapes(wf[b]["variant"])[1] for b in ("r50", "swinl")}
    ablations = [v for v in variant_names(load_params()) if v.startswith(ABLATION_TABLES)]
    assert len(ablations) >= 27
    for variant in ablations:
        params, own = _shapes(variant)
        kept, missing, unexpected, reshaped = init_fit(own, inits[params["model"]["backbone"]], True)
        assert not (missing or unexpected or reshaped), (variant, missing[:3], unexpected[:3], reshaped[:3])
