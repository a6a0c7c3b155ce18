"""``tvhil bench`` section "sweep": local pool and Ray interleaved, each keeping its best run (run_sweep faked)."""

from __future__ import annotations

import sys
import types
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from tvhil.lab.bench import sweep as bench_sweep


@dataclass
class _Stats:
    startup_s: float
    run_s: float
    workers: int = 2


@dataclass
class _Result:
    stats: _Stats

    @property
    def cases_per_s(self) -> float:
        return 40.0 / self.stats.run_s


def _fake_runs(monkeypatch: pytest.MonkeyPatch, walls: list[float], tables: list[bytes]) -> list[str]:
    """run_sweep replaced: the i-th call takes walls[i] s and writes tables[i]; returns the calls' order."""
    order: list[str] = []

    def fake(spec: Any, out_dir: Path, *, use_ray: bool = False, plots: bool = True, progress: bool = True) -> _Result:
        i = len(order)
        order.append("ray" if use_ray else "local")
        out_dir.mkdir(parents=True)
        (out_dir / "results.csv").write_bytes(tables[i])
        return _Result(_Stats(0.5 if not use_ray else 5.0, walls[i]))

    monkeypatch.setattr(bench_sweep, "run_sweep", fake)
    monkeypatch.setitem(sys.modules, "ray", types.ModuleType("ray"))
    return order


def test_local_and_ray_interleave_and_each_keeps_its_best(monkeypatch: pytest.MonkeyPatch) -> None:
    order = _fake_runs(monkeypatch, [5.0, 6.0, 4.0, 4.4], [b"t"] * 4)
    out = bench_sweep.benchmark(reps=2)
    assert order == ["local", "ray", "local", "ray"]
    assert out["local_wall_s_runs"] == [5.0, 4.0] and out["ray_wall_s_runs"] == [6.0, 4.4]
    assert out["local_wall_s"] == 4.0 and out["ray_wall_s"] == 4.4  # the best of each, not one pair's
    assert out["local_cases_per_s_per_core"] == pytest.approx(40.0 / 4.0 / 2)
    assert out["ray_cases_per_s_per_core"] / out["local_cases_per_s_per_core"] == pytest.approx(4.0 / 4.4)
    assert out["ray_results_identical"] is True and out["reps"] == 2


def test_any_table_that_differs_is_reported(monkeypatch: pytest.MonkeyPatch) -> None:
    _fake_runs(monkeypatch, [5.0, 5.0, 5.0, 5.0], [b"t", b"t", b"t", b"u"])
    assert bench_sweep.benchmark(reps=2)["ray_results_identical"] is False


def test_quick_runs_each_once(monkeypatch: pytest.MonkeyPatch) -> None:
    order = _fake_runs(monkeypatch, [2.0, 2.5], [b"t"] * 2)
    out = bench_sweep.benchmark(quick=True)
    assert order == ["local", "ray"] and out["cases"] == 10 and out["reps"] == 1
