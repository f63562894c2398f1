"""Fixtures shared by every test folder."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType
from typing import Callable

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture(scope="session")
def load_benchmark() -> Callable[[str], ModuleType]:
    """``load_benchmark("bench_x")``: ``benchmarks/bench_x.py`` as a module (the scripts are no package)."""

    def load(name: str) -> ModuleType:
        spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module

    return load


class FakeClock:
    """A ``perf_counter`` that only the test moves forward (:func:`bench_clock`)."""

    def __init__(self) -> None:
        self.now = 0.0

    def perf_counter(self) -> float:
        return self.now

    def advance(self, seconds: float) -> None:
        self.now += seconds


@pytest.fixture
def bench_clock(monkeypatch) -> FakeClock:
    """:mod:`yopo.bench` timed on a :class:`FakeClock`: the breakdown's figures come out exact, with no
    sleeping and no timed bounds (a loaded machine made the sleep-based bounds fail)."""
    from types import SimpleNamespace

    import yopo.bench

    clock = FakeClock()
    monkeypatch.setattr(yopo.bench, "time", SimpleNamespace(perf_counter=clock.perf_counter))
    return clock
