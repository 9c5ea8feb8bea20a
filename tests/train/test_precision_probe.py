"""Training ``auto`` precision: fp32 unless the interleaved probe (>= 3 pairs of steps) finds bf16 >= 1.2x faster;
both timings logged and kept in the run; the probe leaves the module, the run's batches and the random state as
they were; a resumed run keeps its precision."""

from __future__ import annotations

import json

import pytest
import torch
from torch import nn

from model.runtime import TRAIN_BF16_MIN_SPEEDUP, probe_training
from model.train.config import Stage2Config
from model.train.loop import decide_precision, train_loop


def fake(times: dict[str, float]):
    """A step function and clock: each step advances the clock by its precision's time; calls are recorded."""
    now, calls = [0.0], []

    def step(p):
        calls.append(p)
        now[0] += times[p]

    return step, (lambda: now[0]), calls


BF16_KERNELS = bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


@pytest.mark.skipif(not BF16_KERNELS, reason="this CPU has no bf16 kernels: the probe is skipped (next test)")
@pytest.mark.parametrize("bf16_s, want", [(0.5, "bf16"), (1.0 / TRAIN_BF16_MIN_SPEEDUP, "bf16"), (0.9, "fp32"),
                                          (2.0, "fp32")])
def test_probe_decides_by_the_threshold(bf16_s, want):
    step, clock, calls = fake({"fp32": 1.0, "bf16": bf16_s})
    r = probe_training(step, pairs=3, clock=clock)
    assert r["precision"] == want and r["speedup"] == pytest.approx(1.0 / bf16_s)
    assert r["fp32_s"] == [1.0] * 3 and r["bf16_s"] == pytest.approx([bf16_s] * 3)
    # warm-up of each, then pairs whose order alternates
    assert calls == ["fp32", "bf16", "fp32", "bf16", "bf16", "fp32", "fp32", "bf16"]


def test_probe_needs_three_pairs_and_skips_cpus_without_bf16(monkeypatch):
    step, clock, calls = fake({"fp32": 1.0, "bf16": 0.1})
    with pytest.raises(ValueError, match="at least 3 pairs"):
        probe_training(step, pairs=2, clock=clock)
    monkeypatch.setattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", lambda: False)
    r = probe_training(step, pairs=3, clock=clock)
    assert r["precision"] == "fp32" and "not probed" in r["reason"] and calls == []


def test_probe_median_resists_one_slow_step():
    """One bf16 step slowed 10x by another job does not flip a 2x decision (median of 3)."""
    seq = iter([1.0, 0.5] + [1.0, 0.5, 5.0, 1.0, 1.0, 0.5])  # warm-ups, then pairs: (f, b), (b, f), (f, b)
    now, calls = [0.0], []

    def step(p):
        calls.append(p)
        now[0] += next(seq)

    if BF16_KERNELS:
        r = probe_training(step, pairs=3, clock=lambda: now[0])
        assert r["bf16_s"] == [0.5, 5.0, 0.5] and r["precision"] == "bf16"


class Toy(nn.Module):
    """A linear model with a BatchNorm (its running statistics must survive the probe)."""

    def __init__(self):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(8, 16), nn.BatchNorm1d(16), nn.ReLU(), nn.Linear(16, 1))

    def forward(self, x, y):
        return {"total": ((self.net(x) - y) ** 2).mean()}


def batch_fn(g):
    x = torch.randn(32, 8, generator=g)
    return x, x.sum(1, keepdim=True)


def cfg(steps=3, precision="auto"):
    return Stage2Config(steps=steps, batch=32, log_every=1, ckpt_minutes=60.0, precision=precision, seed=3)


@pytest.mark.precision("auto")
def test_decide_precision_restores_the_module():
    torch.manual_seed(0)
    m = Toy()
    before = {k: v.clone() for k, v in m.state_dict().items()}
    rng = torch.random.get_rng_state()
    p, info = decide_precision("auto", m, batch_fn, seed=3)
    assert p in ("fp32", "bf16") and info["precision"] == p
    after = m.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)  # BN running stats too
    assert all(q.grad is None for q in m.parameters())
    assert torch.equal(torch.random.get_rng_state(), rng)
    if BF16_KERNELS:
        assert info["probed"] and len(info["fp32_s"]) == len(info["bf16_s"]) == 3
        assert (p == "bf16") == (info["speedup"] >= TRAIN_BF16_MIN_SPEEDUP)


@pytest.mark.precision("auto")
def test_train_loop_logs_and_keeps_the_probe(tmp_path):
    torch.manual_seed(0)
    m = Toy()
    s = train_loop("toy", m, [{"params": list(m.parameters())}], batch_fn, cfg(), tmp_path, progress=False)
    kept = json.loads((tmp_path / "toy.precision.json").read_text())
    assert s["precision"] == kept["precision"] == s["precision_probe"]["precision"]
    if BF16_KERNELS:
        assert kept["probed"] and len(kept["fp32_s"]) == 3 and len(kept["bf16_s"]) == 3 and kept["reason"]
    st = torch.load(tmp_path / "toy.state.pt", weights_only=True)
    assert st["precision"] == s["precision"]
    # resumed with more steps: no new probe, the same precision
    m2 = Toy()
    s2 = train_loop("toy", m2, [{"params": list(m2.parameters())}], batch_fn, cfg(steps=5), tmp_path, progress=False)
    assert s2["steps"] == 5 and s2["precision"] == s["precision"] and s2["precision_probe"].get("resumed")


def test_pinned_runs_do_not_probe(tmp_path):
    """Under the tests' pin (URBANLIGHT_PRECISION=fp32) and for an explicit precision no step is spent probing."""
    m = Toy()
    s = train_loop("toy", m, [{"params": list(m.parameters())}], batch_fn, cfg(), tmp_path, progress=False)
    assert s["precision"] == "fp32" and not s["precision_probe"]["probed"]
    p, info = decide_precision("bf16", m, batch_fn, seed=0)
    assert p == "bf16" and not info["probed"]
