"""Official key layouts, strict loading, detrex conversion, COCO -> YOPO init, download."""

import argparse
import io
import json
from pathlib import Path

import pytest
import torch

from yopo.io import DataError
from yopo.model import checkpoints as ck
from yopo.model.dino import DINO

KEYS_DIR = Path(__file__).resolve().parent / "dino_keys"  # copy of shared/reference/dino_keys

CONFIGS = {
    "keys_r50_4scale": dict(backbone="r50", num_feature_levels=4),
    "keys_r50_5scale": dict(backbone="r50", num_feature_levels=5),
    "keys_swinl_4scale": dict(backbone="swinl", num_feature_levels=4),
    "keys_swinl_5scale": dict(backbone="swinl", num_feature_levels=5),
}


def read_keys(name):
    path = KEYS_DIR / f"{name}.txt"
    if not path.is_file():
        pytest.skip(f"{path} not available")
    rows = []
    for line in path.read_text().splitlines():
        key, shape, dtype = line.split("\t")
        rows.append((key, tuple(int(s) for s in shape.strip("()").split(",") if s.strip()), dtype))
    return rows


def fake_state_dict(rows, device="cpu", fill=True):
    g = torch.Generator().manual_seed(0)
    sd = {}
    for key, shape, dtype in rows:
        dt = getattr(torch, dtype)
        if device == "meta":
            sd[key] = torch.empty(shape, dtype=dt, device="meta")
        elif dt == torch.int64:
            sd[key] = torch.randint(0, 10, shape, generator=g)
        else:
            sd[key] = torch.randn(shape, generator=g, dtype=dt) if fill else torch.zeros(shape, dtype=dt)
    # shared heads: the official file holds one tensor under every layer index and both names
    import re

    for key in list(sd):
        m = re.match(r"^(transformer\.decoder\.)?(class_embed|bbox_embed)\.(\d+)\.(.+)$", key)
        if m:
            sd[key] = sd[f"{m.group(2)}.0.{m.group(4)}"]
    return sd


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_state_dict_layout_equals_official(name):
    rows = read_keys(name)
    with torch.device("meta"):
        model = DINO(**CONFIGS[name])
    ours = [(k, tuple(v.shape), str(v.dtype).replace("torch.", "")) for k, v in model.state_dict().items()]
    assert ours == rows  # names, shapes, dtypes and order
    # strict load (meta tensors: names + shapes checked without allocating)
    model.load_state_dict(fake_state_dict(rows, "meta"), strict=True, assign=True)


def test_strict_load_r50_real_tensors_and_shared_heads():
    rows = read_keys("keys_r50_4scale")
    model = DINO(backbone="r50", num_feature_levels=4)
    sd = fake_state_dict(rows)
    model.load_state_dict(sd, strict=True)
    got = model.state_dict()
    for key, val in sd.items():
        assert torch.equal(got[key], val), key
    # one head for every layer and both names
    assert model.class_embed[0] is model.class_embed[5] is model.transformer.decoder.class_embed[3]
    assert model.transformer.enc_out_class_embed is not model.class_embed[0]


def _fake_official_file(tmp_path, rows):
    sd = fake_state_dict(rows)
    path = tmp_path / "checkpoint0011_4scale.pth"
    args = argparse.Namespace(num_classes=91, num_queries=900, backbone="resnet50")
    torch.save({"model": sd, "optimizer": {}, "lr_scheduler": {}, "epoch": 11, "args": args}, path)
    return path, sd


def test_official_file_loads_safely_and_init_consumes_every_key(tmp_path):
    rows = read_keys("keys_r50_4scale")
    path, sd = _fake_official_file(tmp_path, rows)
    loaded = ck.load_state_dict_file(path)
    assert set(loaded) == {k for k, _, _ in rows} and ck.detect_layout(loaded) == "idea"

    torch.manual_seed(0)
    model = DINO(backbone="r50", num_classes=6, num_queries=100)
    fresh_cls = model.class_embed[0].weight.detach().clone()
    src = ck.SOURCES["idea_r50_4scale"]
    out = tmp_path / "init" / "r50_init.pth"
    _, rep_path, report = ck.make_init(model, out, "idea_r50_4scale", path, verify_sha256=False)
    rep = json.loads(rep_path.read_text())
    assert rep_path == tmp_path / "init" / "r50_init.json"
    assert rep["source"]["filename"] == src.filename and len(rep["source"]["sha256"]) == 64
    official = {k for k, _, _ in rows}
    consumed = set(rep["loaded"]) | set(rep["reduced"]) | set(rep["reinitialised"])
    assert consumed == official and rep["ignored"] == [] and rep["new"] == []
    assert set(rep["reinitialised"]) == {k for k in official if "class_embed" in k or k == "label_enc.weight"}
    assert list(rep["reduced"]) == ["transformer.tgt_embed.weight"]
    state = model.state_dict()
    # transferable weights copied, tgt_embed = first 100 rows, class heads freshly initialised
    for key in rep["loaded"]:
        assert torch.equal(state[key], sd[key]), key
    assert torch.equal(state["transformer.tgt_embed.weight"], sd["transformer.tgt_embed.weight"][:100])
    assert state["class_embed.0.weight"].shape == (6, 256) and torch.equal(state["class_embed.0.weight"], fresh_cls)
    assert state["label_enc.weight"].shape == (7, 256)
    # the written checkpoint loads back strictly and safely
    saved = ck.load_state_dict_file(out)
    DINO(backbone="r50", num_classes=6, num_queries=100).load_state_dict(saved, strict=True)


def test_init_into_yopo_lists_pose_head_as_new(tmp_path):
    yopo = pytest.importorskip("yopo.model.yopo")
    rows = read_keys("keys_r50_4scale")
    sd = fake_state_dict(rows, fill=False)
    params = {"model": {"backbone": "r50", "num_queries": 100, "num_feature_levels": 4,
                        "pose_head": {"enabled": True}, "dn": {"enabled": True, "number": 100}}}
    model = yopo.build_model(params, num_classes=6)
    report = ck.init_from_coco(model, sd).to_json()
    assert report["ignored"] == []
    assert report["new"] and all(k.split(".")[0] in ("pose_head", "interm_pose_head") for k in report["new"])


def test_shape_mismatch_is_an_error_naming_the_key():
    rows = read_keys("keys_r50_4scale")
    sd = fake_state_dict(rows, fill=False)
    model = DINO(backbone="r50", num_classes=6, num_queries=100, dim_feedforward=1024)
    with pytest.raises(DataError, match="linear1.weight"):
        ck.init_from_coco(model, sd)


def test_scratch_init_writes_checkpoint_and_report(tmp_path):
    model = DINO(backbone="resnet_tiny", hidden_dim=64, nheads=4, enc_layers=1, dec_layers=2,
                 dim_feedforward=64, num_queries=20, num_classes=6)
    path, rep, _ = ck.make_init(model, tmp_path / "tiny_init.pth", "scratch", seed=3)
    data = json.loads(rep.read_text())
    assert data["source"] == {"name": "scratch", "seed": 3}
    assert set(data["new"]) == set(model.state_dict()) and data["counts"]["loaded"] == 0
    assert set(ck.load_state_dict_file(path)) == set(model.state_dict())


def _idea_to_detrex_name(key):
    """The IDEA -> detrex table of shared/reference/dino.md, written out independently."""
    import re

    rules = [
        (r"^backbone\.0\.body\.conv1\.weight$", "backbone.stem.conv1.weight"),
        (r"^backbone\.0\.body\.bn1\.", "backbone.stem.conv1.norm."),
        (r"^backbone\.0\.body\.layer(\d)\.(\d+)\.downsample\.0\.", lambda m: f"backbone.res{int(m.group(1)) + 1}.{m.group(2)}.shortcut."),
        (r"^backbone\.0\.body\.layer(\d)\.(\d+)\.downsample\.1\.", lambda m: f"backbone.res{int(m.group(1)) + 1}.{m.group(2)}.shortcut.norm."),
        (r"^backbone\.0\.body\.layer(\d)\.(\d+)\.conv(\d)\.", lambda m: f"backbone.res{int(m.group(1)) + 1}.{m.group(2)}.conv{m.group(3)}."),
        (r"^backbone\.0\.body\.layer(\d)\.(\d+)\.bn(\d)\.", lambda m: f"backbone.res{int(m.group(1)) + 1}.{m.group(2)}.conv{m.group(3)}.norm."),
        (r"^input_proj\.3\.0\.", "neck.extra_convs.0.conv."),
        (r"^input_proj\.3\.1\.", "neck.extra_convs.0.norm."),
        (r"^input_proj\.(\d)\.0\.", r"neck.convs.\1.conv."),
        (r"^input_proj\.(\d)\.1\.", r"neck.convs.\1.norm."),
        (r"^transformer\.level_embed$", "transformer.level_embeds"),
        (r"^(transformer\.encoder\.layers\.\d+\.)self_attn\.", r"\1attentions.0."),
        (r"^(transformer\.encoder\.layers\.\d+\.)norm1\.", r"\1norms.0."),
        (r"^(transformer\.encoder\.layers\.\d+\.)norm2\.", r"\1norms.1."),
        (r"^(transformer\.(?:en|de)coder\.layers\.\d+\.)linear1\.", r"\1ffns.0.layers.0.0."),
        (r"^(transformer\.(?:en|de)coder\.layers\.\d+\.)linear2\.", r"\1ffns.0.layers.1."),
        (r"^(transformer\.decoder\.layers\.\d+\.)self_attn\.", r"\1attentions.0.attn."),
        (r"^(transformer\.decoder\.layers\.\d+\.)cross_attn\.", r"\1attentions.1."),
        (r"^(transformer\.decoder\.layers\.\d+\.)norm2\.", r"\1norms.0."),
        (r"^(transformer\.decoder\.layers\.\d+\.)norm1\.", r"\1norms.1."),
        (r"^(transformer\.decoder\.layers\.\d+\.)norm3\.", r"\1norms.2."),
        (r"^transformer\.enc_out_class_embed\.", "class_embed.6."),
        (r"^transformer\.enc_out_bbox_embed\.", "bbox_embed.6."),
    ]
    for pat, rep in rules:
        if re.match(pat, key):
            return re.sub(pat, rep, key)
    return key


def test_detrex_conversion_roundtrip_loads_strictly_with_80_to_91_rows():
    torch.manual_seed(0)
    src = DINO(backbone="r50", share_heads=False, pe_temperature=10000.0, pe_offset=-0.5)
    idea_sd = src.state_dict()
    ids = torch.tensor(ck.COCO_IDS)
    detrex = {}
    for key, val in idea_sd.items():
        if key.startswith("transformer.decoder.class_embed") or key.startswith("transformer.decoder.bbox_embed"):
            continue
        new = _idea_to_detrex_name(key)
        if "class_embed" in new:
            val = val[ids]
        if key == "label_enc.weight":
            val = val[ids]
        detrex[new] = val
    detrex["transformer.decoder.class_embed.0.weight"] = detrex["class_embed.0.weight"]  # detrex aliases
    assert ck.detect_layout(detrex) == "detrex"
    conv, info = ck.detrex_to_idea(detrex)
    assert info["ignored"] == ["transformer.decoder.class_embed.0.weight"]
    dst = DINO(backbone="r50", **ck.detrex_model_kwargs())
    dst.load_state_dict(conv, strict=True)
    for key, val in dst.state_dict().items():
        if "class_embed" in key and key.endswith("weight"):
            assert torch.equal(val[ids], idea_sd[key][ids]) and val[0].abs().sum() == 0
        elif "class_embed" in key:
            assert torch.equal(val[ids], idea_sd[key][ids]) and val[0] == -100
        elif key == "label_enc.weight":
            assert torch.equal(val[ids], idea_sd[key][ids])
        else:
            assert torch.equal(val, idea_sd[key]), key


class _FakeResponse:
    """An HTTP reply of ``payload`` from byte ``start`` (206 with Content-Range when start > 0)."""

    def __init__(self, payload, start=0):
        self._buf = io.BytesIO(payload[start:])
        self.status = 206 if start else 200
        self.headers = {"Content-Length": str(len(payload) - start), "ETag": '"v1"'}
        if start:
            self.headers["Content-Range"] = f"bytes {start}-{len(payload) - 1}/{len(payload)}"

    def read(self, n=-1):
        return self._buf.read(n)

    def close(self):
        pass


def _server(payload, seen):
    """A urlopen stand-in serving ``payload`` with Range support; a range past the end is a 416."""
    import email.message
    import urllib.error

    def urlopen(req, timeout):
        rng = req.headers.get("Range")
        seen.append(rng)
        start = int(rng.split("=")[1].rstrip("-")) if rng else 0
        if start >= len(payload) and rng:
            hdrs = email.message.Message()
            hdrs["Content-Range"] = f"bytes */{len(payload)}"
            raise urllib.error.HTTPError(req.full_url, 416, "Range Not Satisfiable", hdrs, None)
        return _FakeResponse(payload, start)

    return urlopen


def test_download_resumes_and_checks_sha256(tmp_path, monkeypatch):
    import hashlib
    import urllib.request

    payload = bytes(range(256)) * 100
    digest = hashlib.sha256(payload).hexdigest()
    seen = []
    monkeypatch.setattr(urllib.request, "urlopen", _server(payload, seen))
    src = ck.WeightSource("t", "w.pth", "idea", "r50", 4, digest, ("http://example.invalid/w.pth",))
    dest = tmp_path / "w.pth"
    (tmp_path / "w.pth.part").write_bytes(payload[:1000])  # an interrupted earlier download
    ck.download(src, dest, log=lambda m: None, progress=False)
    assert dest.read_bytes() == payload and seen == ["bytes=1000-"]
    assert not (tmp_path / "w.pth.part").exists()
    # wrong checksum: nothing under the final name
    bad = ck.WeightSource("t", "x.pth", "idea", "r50", 4, "0" * 64, ("http://example.invalid/x.pth",))
    with pytest.raises(DataError, match="SHA-256 mismatch"):
        ck.download(bad, tmp_path / "x.pth", log=lambda m: None, progress=False)
    assert not (tmp_path / "x.pth").exists()
    # a malformed digest is refused before any request
    seen.clear()
    with pytest.raises(DataError, match="weight source 'y': sha256 'abc' is not a SHA-256 digest"):
        ck.download(ck.WeightSource("y", "y.pth", "idea", "r50", 4, "abc", ("http://example.invalid/y.pth",)),
                    tmp_path / "y.pth", log=lambda m: None, progress=False)
    assert seen == []
    # a source with no direct URL says where to get it
    with pytest.raises(DataError, match="drive.google.com"):
        ck.download("idea_r50_4scale", tmp_path / "c.pth", log=lambda m: None)


def test_download_finishes_a_part_that_is_already_complete(tmp_path, monkeypatch):
    # killed after the last byte but before the rename: the resume asks for bytes past the end,
    # which a server answers with 416; the part is then checked and renamed, not refused forever
    import hashlib
    import urllib.request

    payload = bytes(range(256)) * 40
    seen = []
    monkeypatch.setattr(urllib.request, "urlopen", _server(payload, seen))
    src = ck.WeightSource("t", "w.pth", "idea", "r50", 4, hashlib.sha256(payload).hexdigest(),
                          ("http://example.invalid/w.pth",))
    (tmp_path / "w.pth.part").write_bytes(payload)
    ck.download(src, tmp_path / "w.pth", log=lambda m: None, progress=False)
    assert (tmp_path / "w.pth").read_bytes() == payload and seen == [f"bytes={len(payload)}-"]
    assert not (tmp_path / "w.pth.part").exists()


def test_unsafe_pickle_is_refused(tmp_path):
    import os

    class Evil:
        def __reduce__(self):
            return (os.system, ("echo pwned",))

    path = tmp_path / "evil.pth"
    torch.save({"model": {}, "x": Evil()}, path)
    with pytest.raises(Exception, match="refused|Unsupported|global"):
        ck.load_state_dict_file(path)


def test_build_model_coco_dino_variant_is_plain_official_dino():
    yopo = pytest.importorskip("yopo.model.yopo")
    from yopo.config import load_params

    params = load_params(variant="coco_dino")
    rows = read_keys("keys_r50_4scale")
    with torch.device("meta"):
        model = yopo.build_model(params)
    assert [k for k in model.state_dict()] == [k for k, _, _ in rows]
    model.load_state_dict(fake_state_dict(rows, "meta"), strict=True, assign=True)


def test_cli_init_from_scratch_and_errors(tmp_path, capsys):
    from yopo.cli import main

    out = tmp_path / "init" / "tiny_init.pth"
    assert main(["init", "--from-scratch", "--variant", "tiny", "--out", str(out)]) == 0
    rep = json.loads(out.with_suffix(".json").read_text())
    assert rep["source"]["name"] == "scratch" and rep["counts"]["new"] == len(ck.load_state_dict_file(out))
    # a declared source without its file: exit code 2 and a message naming the file
    assert main(["init", "--source", "idea_r50_4scale", "--weights", str(tmp_path / "missing.pth"),
                 "--out", str(tmp_path / "x.pth")]) == 2
    assert "missing.pth" in capsys.readouterr().err
    assert main(["init", "--list"]) == 0 and "checkpoint0011_4scale.pth" in capsys.readouterr().out


def test_cli_init_takes_every_category_set_the_workflow_names(tmp_path):
    # the init rule passes workflow.suites.<s>.categories as --categories
    from yopo.cli import main
    from yopo.config import load_params

    named = {s.get("categories", "nocs") for s in load_params()["workflow"]["suites"].values()}  # as suite_categories
    assert named == {"nocs", "housecat"}
    for categories in sorted(named):
        out = tmp_path / f"tiny_{categories}_init.pth"
        assert main(["init", "--from-scratch", "--variant", "tiny", "--categories", categories, "--out", str(out)]) == 0
        logits = ck.load_state_dict_file(out)["transformer.decoder.class_embed.0.weight"]
        assert logits.shape[0] == {"nocs": 6, "housecat": 10}[categories]
