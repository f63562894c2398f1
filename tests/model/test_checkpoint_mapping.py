"""COCO-DINO checkpoint handling the other checkpoint tests leave open: the default source per
backbone / scale count, the download wrapper (kept file, URL list, overrides), what counts as a
state dict, the Swin-backbone layout, the 5-scale detrex extra level, the shared-tensor check
(one storage, every alias), make_init with a detrex file and a declared hash, and the report."""

from __future__ import annotations

import hashlib
import json
import math

import pytest
import torch

from yopo.io import DataError, YopoError, safe_torch_load
from yopo.model import checkpoints as ck

from model_builders import detrex_heads, tiny_dino

def _swin_backbone_sd() -> dict[str, torch.Tensor]:
    """The keys of an ImageNet Swin backbone file (no detector parts)."""
    return {"patch_embed.proj.weight": torch.zeros(8, 3, 4, 4), "layers.0.blocks.0.norm1.weight": torch.ones(8),
            "layers.0.blocks.0.attn.qkv.weight": torch.zeros(24, 8)}


def test_default_source_per_backbone_and_scale_count():
    assert ck.default_source("r50", 4) == "idea_r50_4scale"
    assert ck.default_source("r50", 5) == "idea_r50_5scale"
    assert ck.default_source("swinl", 5) == "idea_swinl_5scale"
    assert ck.default_source("tiny", 4) == ck.default_source("resnet_tiny", 5) == "scratch"
    with pytest.raises(YopoError, match="backbone='r50', num_feature_levels=3"):
        ck.default_source("r50", 3)


def test_download_keeps_a_file_with_the_right_hash_and_refuses_another(tmp_path, monkeypatch):
    def no_fetch(*a, **kw):
        raise AssertionError("nothing is fetched for an existing file")

    monkeypatch.setattr(ck, "fetch", no_fetch)
    dest = tmp_path / "w.pth"
    dest.write_bytes(b"weights")
    good = hashlib.sha256(b"weights").hexdigest()
    src = ck.WeightSource("t", "w.pth", "idea", "r50", 4, good, ("http://example.invalid/w.pth",))
    assert ck.download(src, dest, log=lambda m: None) == dest
    bad = ck.WeightSource("t", "w.pth", "idea", "r50", 4, "1" * 64, ("http://example.invalid/w.pth",))
    with pytest.raises(DataError, match=f"sha256 {good} differs from the declared {'1' * 64}; remove it"):
        ck.download(bad, dest, log=lambda m: None)
    assert dest.read_bytes() == b"weights"


def test_download_tries_every_url_and_takes_the_url_and_sha256_overrides(tmp_path, monkeypatch):
    calls = []

    def fake_fetch(url, dest, sha256, progress=True, log=None):
        calls.append((url, sha256))
        if "mirror" not in url:
            raise DataError(f"{url}: HTTP 503")
        dest.write_bytes(b"ok")
        return dest

    monkeypatch.setattr(ck, "fetch", fake_fetch)
    digest = "ab" * 32
    src = ck.WeightSource("t", "w.pth", "idea", "r50", 4, digest, ("http://a.invalid/w.pth", "http://mirror.invalid/w.pth"))
    assert ck.download(src, tmp_path / "w.pth", log=lambda m: None).read_bytes() == b"ok"
    assert calls == [("http://a.invalid/w.pth", digest), ("http://mirror.invalid/w.pth", digest)]
    # every URL failing: one error naming all of them
    calls.clear()
    only_bad = ck.WeightSource("t", "x.pth", "idea", "r50", 4, None, ("http://a.invalid/x", "http://b.invalid/x"))
    with pytest.raises(DataError, match=r"download failed from http://a.invalid/x, http://b.invalid/x: .*503; .*503"):
        ck.download(only_bad, tmp_path / "x.pth", log=lambda m: None)
    assert [u for u, _ in calls] == ["http://a.invalid/x", "http://b.invalid/x"]
    # a Drive-only source downloads from an explicit URL, checked against an explicit (upper-case) hash
    calls.clear()
    ck.download("idea_r50_4scale", tmp_path / "c.pth", url="http://mirror.invalid/c.pth", sha256="CD" * 32,
                log=lambda m: None)
    assert calls == [("http://mirror.invalid/c.pth", "cd" * 32)]


def test_a_dict_with_non_tensor_values_is_not_a_state_dict(tmp_path):
    path = tmp_path / "train_state.pth"
    torch.save({"model": {"a.weight": torch.zeros(2), "epoch": 3}}, path)
    with pytest.raises(DataError, match="no state dict found"):
        ck.load_state_dict_file(path)


def test_a_swin_backbone_file_is_recognised_and_refused_as_a_detector(tmp_path):
    sd = _swin_backbone_sd()
    assert ck.detect_layout(sd) == "swin_backbone"
    model = tiny_dino()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    with pytest.raises(DataError, match="layout 'swin_backbone' cannot be loaded into a detector"):
        ck.load_official_into(model, sd, strict=False)
    assert all(torch.equal(v, before[k]) for k, v in model.state_dict().items())
    # make_init likewise refuses it (instead of writing an init where every key is 'new')
    path = tmp_path / "swin.pth"
    torch.save(sd, path)
    out = tmp_path / "init.pth"
    with pytest.raises(DataError, match="layout 'swin_backbone' is not a COCO-DINO detector checkpoint"):
        ck.make_init(model, out, "idea_swinl_4scale", path)
    assert not out.exists()


def test_detrex_extra_level_goes_to_the_last_input_projection():
    # 4-scale: three backbone levels + input_proj.3; 5-scale: four + input_proj.4
    sd = {"neck.extra_convs.0.conv.weight": torch.zeros(1), "neck.extra_convs.0.norm.bias": torch.zeros(1)}
    four, _ = ck.detrex_to_idea(sd, 6, 4)
    five, _ = ck.detrex_to_idea(sd, 6, 5)
    assert sorted(four) == ["input_proj.3.0.weight", "input_proj.3.1.bias"]
    assert sorted(five) == ["input_proj.4.0.weight", "input_proj.4.1.bias"]


def test_aliases_of_one_storage_load_even_with_a_nan():
    """The official file stores a shared head once: its aliases are views of one storage, equal
    even where a value is NaN (torch.equal would call them different)."""
    src = tiny_dino()
    with torch.no_grad():
        src.class_embed[0].bias[3] = float("nan")
    sd = src.state_dict()  # distinct tensors per alias, one storage
    assert sd["class_embed.0.bias"] is not sd["class_embed.1.bias"]
    dst = tiny_dino()
    info = ck.load_official_into(dst, sd)
    assert info["missing"] == [] and math.isnan(dst.transformer.decoder.class_embed[1].bias[3].item())


def test_every_alias_of_a_shared_tensor_is_compared():
    model = tiny_dino()
    sd = {k: v.clone() for k, v in model.state_dict().items()}
    odd = "transformer.decoder.bbox_embed.1.layers.2.bias"  # the second alias in state-dict order
    sd[odd] = sd[odd] + 1.0
    with pytest.raises(DataError, match=r"bbox_embed\.0\.layers\.2\.bias differs from transformer\.decoder\.bbox_embed\.1\.layers\.2\.bias"):
        ck.load_official_into(model, sd)


def _detrex_file(tmp_path, num_dec_layers=2, dim=64):
    """A detrex-layout file with distinct per-layer heads and a level embedding of 0.5."""
    path = tmp_path / "dino_r50_4scale_12ep_49_2AP.pth"
    torch.save({"model": detrex_heads(num_dec_layers, dim, level_embed=0.5)}, path)
    return path


def test_make_init_from_a_detrex_file_uses_the_models_layer_count_and_shares_the_last_head(tmp_path):
    model = tiny_dino(num_classes=5)
    _, rep_path, report = ck.make_init(model, tmp_path / "init.pth", "detrex_r50_4scale", _detrex_file(tmp_path))
    rep = json.loads(rep_path.read_text())
    assert rep["source"]["note"] == "detrex per-layer heads: layer 1's box head used for all layers (shared-head model)"
    assert rep["source"]["layout"] == "detrex"
    # the shared decoder box head is layer 1's, the encoder head is index 2 (= dec_layers)
    assert model.bbox_embed[0].layers[2].bias.tolist() == [1.0] * 4
    assert model.transformer.enc_out_bbox_embed.layers[2].bias.tolist() == [2.0] * 4
    assert torch.equal(model.transformer.level_embed, torch.full((4, 64), 0.5))
    assert "transformer.enc_out_bbox_embed.layers.2.bias" in report.loaded
    assert "transformer.enc_out_class_embed.bias" in report.reinitialised


def test_make_init_checks_the_declared_sha256(tmp_path):
    model = tiny_dino(num_classes=5)
    path = tmp_path / "checkpoint0011_4scale.pth"
    torch.save({"model": model.state_dict()}, path)
    declared = ck.SOURCES["idea_r50_4scale"].sha256
    out = tmp_path / "init.pth"
    with pytest.raises(DataError, match=f"differs from the declared {declared} of checkpoint0011_4scale.pth"):
        ck.make_init(model, out, "idea_r50_4scale", path)
    assert not out.exists()
    ck.make_init(model, out, "idea_r50_4scale", path, verify_sha256=False)  # the escape hatch
    assert out.is_file()


def test_a_declared_source_without_weights_is_named():
    with pytest.raises(YopoError, match=r"init source 'idea_r50_4scale' needs the weight file \(checkpoint0011_4scale.pth\): pass --weights"):
        ck.require_weights("idea_r50_4scale", None)
    with pytest.raises(YopoError, match="unknown init source 'nope'"):
        ck.require_weights("nope", None)


def test_tgt_embed_of_another_width_is_an_error_naming_the_key():
    model = tiny_dino(num_classes=5)
    sd = dict(model.state_dict())
    sd["transformer.tgt_embed.weight"] = torch.zeros(900, 32)  # 900 queries of width 32, model: (20, 64)
    with pytest.raises(DataError, match=r"transformer\.tgt_embed\.weight: shape \(900, 32\) in the COCO checkpoint, \(20, 64\)"):
        ck.init_from_coco(model, sd)


def test_report_lists_ignored_and_new_keys_and_the_checkpoint_keeps_its_meta(tmp_path):
    model = tiny_dino(num_classes=5)
    sd = dict(model.state_dict())
    del sd["transformer.level_embed"]
    sd["extra.weight"] = torch.zeros(3)
    report = ck.init_from_coco(model, sd)
    rep = report.to_json()
    assert rep["ignored"] == ["extra.weight"] and rep["new"] == ["transformer.level_embed"]
    assert rep["counts"]["ignored"] == 1 and rep["counts"]["new"] == 1
    out, _ = ck.save_init(model, report, tmp_path / "init.pth", {"source": "x", "seed": 7})
    assert safe_torch_load(out)["meta"] == {"source": "x", "seed": 7}
    path, _, _ = ck.make_init(model, tmp_path / "scratch.pth", "scratch", seed=3)
    assert safe_torch_load(path)["meta"] == {"source": "scratch", "seed": 3}
