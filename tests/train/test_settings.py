"""Stage settings from params (the paper's and the variants' knobs) and the derived accumulation."""

from __future__ import annotations

import pytest

from yopo.config import load_params
from yopo.io import ConfigError
from yopo.train.settings import derive_accumulation, settings_from_params


def test_derive_accumulation():
    assert derive_accumulation(16, 4, 4) == 1   # the paper: 4 GPUs x 4
    assert derive_accumulation(16, 2, 4) == 2
    assert derive_accumulation(16, 4, 1) == 4
    with pytest.raises(ConfigError, match=r"global_batch_size=16 .*batch_size_per_gpu=3 x 2"):
        derive_accumulation(16, 3, 2)
    with pytest.raises(ConfigError):
        derive_accumulation(4, 4, 2)  # fewer images than one step of all processes

def test_settings_from_params_and_tiny_variant():
    p = load_params()
    s = settings_from_params(p)
    assert (s.lr, s.lr_backbone, s.weight_decay, s.clip_max_norm, s.epochs, list(s.lr_drop_epochs),
            s.global_batch_size) == (1e-4, 1e-5, 1e-4, 0.1, 12, [11], 16)
    ft = settings_from_params(load_params(overrides=["finetune.lr=5e-5", "finetune.epochs=3"]), finetune=True)
    assert ft.lr == 5e-5 and ft.epochs == 3
    hc = settings_from_params(load_params(variant="housecat6d"))
    assert hc.lr == 2e-4  # paper: twice the NOCS learning rate
    tiny = load_params(variant="tiny")
    st = settings_from_params(tiny)
    assert tiny["train"]["input_size"] == [320, 240] and st.max_minutes is not None and st.max_minutes <= 20
    assert st.num_workers == 0 and s.num_workers == 2  # 2 CPU cores: no loader workers beside the compute threads
    assert tiny["data"]["loader"]["cache_gb"] > 0 and p["data"]["loader"]["cache_gb"] == 0  # 275K CAMERA25 images


def test_ema_load_at_drop_needs_the_ema():
    assert settings_from_params(load_params(overrides=["train.ema.enabled=true",
                                                       "train.ema.load_at_drop=true"])).ema_load_at_drop
    assert not settings_from_params(load_params()).ema_load_at_drop  # the paper: no EMA at all
    with pytest.raises(ConfigError, match=r"train\.ema\.load_at_drop: true needs train\.ema\.enabled: true"):
        settings_from_params(load_params(overrides=["train.ema.load_at_drop=true"]))


def test_image_cache_needs_loading_in_the_training_process():
    ok = settings_from_params(load_params(overrides=["data.loader.cache_gb=2", "data.loader.num_workers=0"]))
    assert ok.num_workers == 0
    with pytest.raises(ConfigError, match=r"data\.loader\.cache_gb=2\.0 needs data\.loader\.num_workers: 0 \(it is 2\)"):
        settings_from_params(load_params(overrides=["data.loader.cache_gb=2"]))
    with pytest.raises(ConfigError, match=r"data\.loader\.cache_gb"):
        load_params(overrides=["data.loader.cache_gb=-1"])


@pytest.mark.parametrize("finetune, epochs, cached", [(True, 1, False), (True, 2, True), (False, 1, False), (False, 12, True)])
def test_one_epoch_stage_builds_its_dataset_without_the_cache(monkeypatch, tmp_path, finetune, epochs, cached):
    import yopo.data.dataset as dataset_mod
    from yopo.train.stage import run_training

    class Built(Exception):
        pass

    def record(names, params, train, cache=True):
        raise Built(cache)  # stop the stage here: only the dataset's arguments are under test

    monkeypatch.setattr(dataset_mod, "build_dataset", record)
    section = "finetune" if finetune else "train"
    # full pose weight: a one-epoch joint stage never reaches tiny's lr drop (its pose scale would be refused)
    p = load_params(variant="tiny", overrides=[f"{section}.epochs={epochs}", "train.pose_loss_scale_before_drop=1.0"])
    with pytest.raises(Built) as got:
        run_training(p, ["unused_index"], tmp_path / "run", init=tmp_path / "init.pt" if finetune else None,
                     finetune=finetune, device="cpu")
    assert got.value.args == (cached,)
