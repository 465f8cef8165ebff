"""benchmarks/cuda_check.py, the prepared GPU run: its comparison code runs here on the CPU
(device cpu against cpu must agree exactly), a perturbed device copy is caught, and asking for
CUDA where there is none is a clear error rather than a silent CPU run."""
from __future__ import annotations

import json

import pytest
import torch

from benchmark_script import load_benchmark


@pytest.fixture(scope="module")
def cc():
    return load_benchmark("cuda_check")


def test_equality_part_on_the_cpu_writes_every_config(cc, tmp_path):
    out = tmp_path / "cc.json"
    assert cc.main(["--device", "cpu", "--quick", "--parts", "equality", "--json", str(out)]) == 0
    eq = json.loads(out.read_text())["equality"]
    assert eq["configs"] == len(eq["rows"]) == 5 and eq["failed"] == []
    for row in eq["rows"]:
        assert row["ok"] and row["output_rel"]["boxes"] == 0.0 and row["grad_rel"] == 0.0
        assert row["params_with_grad"][0] == row["params_with_grad"][1] > 100


def test_a_device_copy_that_differs_is_reported(cc, monkeypatch):
    """A 'device' whose forward differs: the comparison must see it (here: the copy's first
    linear layer is nudged when the model is moved)."""
    name, cfg, kw = cc.configs(quick=True)[0]
    real_to = torch.nn.Module.to

    def nudging_to(self, *a, **k):
        m = real_to(self, *a, **k)
        if getattr(m, "decoder", None) is not None and not getattr(m, "_nudged", False):
            with torch.no_grad():
                next(m.decoder.parameters()).add_(0.1)
            m._nudged = True
        return m
    monkeypatch.setattr(torch.nn.Module, "to", nudging_to)
    row = cc.compare_one(name, cfg, kw, "cpu", 1e-3, 1e-2)
    assert not row["ok"] and max(row["output_rel"].values()) > 1e-3


def test_cuda_without_a_gpu_is_a_clear_error(cc, capsys):
    if torch.cuda.is_available():
        pytest.skip("a CUDA device is present")
    assert cc.main(["--device", "cuda", "--json", "unused.json"]) == 2
    assert "no CUDA device" in capsys.readouterr().err
