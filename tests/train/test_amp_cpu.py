"""bf16 autocast on CPU (``train.amp_cpu``): the step runs under it where asked and in float32
otherwise, the weights and the optimizer stay float32, ``auto`` follows the CPU's native bf16,
``true`` on a CPU without it warns, and float16 or an unknown value is refused with the key named."""

from __future__ import annotations

import io

import pytest
import torch

import yopo.train.engine as engine

from yopo.config import load_params
from yopo.io import ConfigError
from yopo.train.engine import cpu_has_native_bf16
from yopo.train.settings import settings_from_params

from .toy import ToyStep, flat_params, make_trainer, toy_settings


class DtypeRecorder(ToyStep):
    """Records the dtype the model's linear head returns inside the step."""

    def __init__(self) -> None:
        super().__init__()
        self.dtypes: list[torch.dtype] = []

    def __call__(self, model, batch):
        total, terms = super().__call__(model, batch)
        x, _ = batch
        self.dtypes.append(model(x)[0].dtype)
        return total, terms


@pytest.mark.parametrize("amp_cpu, expected", [(False, torch.float32), (True, torch.bfloat16)])
def test_the_step_runs_in_bf16_only_where_amp_cpu_asks(tmp_path, amp_cpu, expected):
    rec = DtypeRecorder()
    # train.amp alone (the paper's CUDA autocast) must not switch the CPU step to bf16
    tr = make_trainer(tmp_path, toy_settings(epochs=1, amp=True, amp_cpu=amp_cpu), step_fn=rec)
    assert tr.use_amp is amp_cpu
    tr.fit()
    assert rec.dtypes and set(rec.dtypes) == {expected}
    # autocast changes the arithmetic, never what is stored: weights and Adam moments stay float32
    assert {p.dtype for p in tr.raw_model.parameters()} == {torch.float32}
    moments = [v for s in tr.optimizer.state.values() for v in s.values() if torch.is_tensor(v) and v.is_floating_point()]
    assert moments and {v.dtype for v in moments} == {torch.float32}


def test_bf16_steps_follow_the_float32_run_closely_and_differ_from_it(tmp_path):
    """The same run in both precisions: bf16 rounding makes the parameters differ (the knob does
    something), by far less than the training moved them (it trains the same model)."""
    runs = {}
    for amp_cpu in (False, True):
        tr = make_trainer(tmp_path / str(amp_cpu), toy_settings(epochs=2, amp_cpu=amp_cpu), noise=0.0)
        start = flat_params(tr.raw_model).clone()
        tr.fit()
        runs[amp_cpu] = flat_params(tr.raw_model)
    moved = (runs[False] - start).norm()
    gap = (runs[True] - runs[False]).norm()
    assert 0 < gap < 0.1 * moved


@pytest.mark.parametrize("native", [True, False])
def test_auto_follows_the_cpus_native_bf16(tmp_path, monkeypatch, native):
    monkeypatch.setattr(engine, "cpu_has_native_bf16", lambda: native)
    stream = io.StringIO()
    tr = make_trainer(tmp_path, toy_settings(amp_cpu="auto"), stream=stream)
    assert tr.use_amp is native and "warning" not in stream.getvalue()


def test_true_without_native_bf16_runs_bf16_and_warns_that_it_is_emulated(tmp_path, monkeypatch):
    monkeypatch.setattr(engine, "cpu_has_native_bf16", lambda: False)
    stream = io.StringIO()
    tr = make_trainer(tmp_path, toy_settings(amp_cpu=True), stream=stream)
    assert tr.use_amp is True
    assert "warning: train.amp_cpu: true on a CPU without native bf16" in stream.getvalue()
    assert "train.amp_cpu: auto" in stream.getvalue()


def test_native_bf16_detection_answers_a_bool():
    assert isinstance(cpu_has_native_bf16(), bool)


@pytest.mark.parametrize("value", [True, "auto"])
def test_amp_cpu_with_float16_is_refused_naming_the_keys(tmp_path, value):
    with pytest.raises(ConfigError, match=r"train\.amp_cpu.*needs train\.amp_dtype: bfloat16, got 'float16'"):
        make_trainer(tmp_path, toy_settings(amp_cpu=value, amp_dtype="float16"))


def test_an_unknown_amp_cpu_value_is_refused_by_the_trainer(tmp_path):
    with pytest.raises(ConfigError, match=r"train\.amp_cpu: 'yes' is not allowed"):
        make_trainer(tmp_path, toy_settings(amp_cpu="yes"))


def test_amp_cpu_is_a_validated_params_key():
    assert settings_from_params(load_params()).amp_cpu is False
    assert settings_from_params(load_params(overrides=["train.amp_cpu=true"])).amp_cpu is True
    assert settings_from_params(load_params(overrides=["train.amp_cpu=auto"])).amp_cpu == "auto"
    with pytest.raises(ConfigError, match=r"train\.amp_cpu"):
        load_params(overrides=["train.amp_cpu=3"])
