"""Which reward kernel and precision a run gets on this machine: resolved at start, refused where a
pair cannot run, and re-checked on resume (issue 35 items 2-4 and 8). The capability probes are
faked, so every branch runs on every CPU."""

import re

import pytest
import torch

from tests.test_trainer import tiny_config
from torchrl_sors.config import apply_preset
from torchrl_sors.modules import onednn_kernel
from torchrl_sors.modules.step_rewards import kernel_problem, resolve_kernel, resolve_precision
from torchrl_sors.trainer.resume import implementation_here


def fake_cpu(monkeypatch, *, bf16_units: bool, onednn_bf16: bool, capability: str = "AVX2", onednn: bool = True):
    """This CPU as one with (or without) bf16 matrix units and oneDNN's fp32 / bf16 kernels."""
    monkeypatch.setattr(onednn_kernel, "native_bf16_matmul", lambda: bf16_units)
    monkeypatch.setattr(
        onednn_kernel, "onednn_available", lambda precision="fp32": onednn and (precision == "fp32" or onednn_bf16)
    )
    monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: capability)


def test_auto_takes_bf16_and_onednn_on_a_cpu_with_bf16_units_even_without_avx512_fp32_speed(monkeypatch):
    # the bf16 branch of resolve_kernel: bf16 takes oneDNN whatever the fp32 rule (fused_tanh_is_fast) says
    fake_cpu(monkeypatch, bf16_units=True, onednn_bf16=True, capability="AVX2")
    cfg = tiny_config()
    assert (cfg.reward.precision, cfg.reward.kernel) == ("bf16", "onednn")
    assert resolve_kernel("auto", "fp32") == "autograd"  # fp32 on an AVX2 CPU: autograd
    assert resolve_kernel("auto", "bf16", "cuda") == "autograd"
    fake_cpu(monkeypatch, bf16_units=True, onednn_bf16=False)  # bf16 units, a build without oneDNN bf16
    assert (tiny_config().reward.precision, tiny_config().reward.kernel) == ("fp32", "autograd")
    fake_cpu(monkeypatch, bf16_units=False, onednn_bf16=True)  # oneDNN emulates bf16 here: slower than fp32
    assert tiny_config().reward.precision == "fp32"
    assert resolve_precision("auto", "cuda") == "fp32" and resolve_precision("bf16", "cuda") == "bf16"


PAIRS_THAT_CANNOT_RUN = [
    ({"device": "cuda"}, "fp32", True, "reward.kernel=onednn runs on the CPU only (device='cuda')"),
    ({}, "bf16", False, "reward.kernel=onednn at reward.precision=bf16 needs oneDNN's bf16 kernels"),
]


@pytest.mark.parametrize(("where", "precision", "onednn_bf16", "rule"), PAIRS_THAT_CANNOT_RUN)
def test_a_kernel_that_cannot_run_here_is_refused_at_start_up_naming_the_rule(
    monkeypatch, where, precision, onednn_bf16, rule
):
    fake_cpu(monkeypatch, bf16_units=onednn_bf16, onednn_bf16=onednn_bf16)
    cfg = tiny_config(**where)
    cfg.reward.kernel, cfg.reward.precision = "onednn", precision
    with pytest.raises(ValueError, match=re.escape(rule) + ".*use reward.kernel=auto"):
        apply_preset(cfg)
    assert kernel_problem("autograd", precision, where.get("device", "cpu")) is None
    cfg.reward.kernel = "autograd"  # the override the message names runs
    assert apply_preset(cfg).reward.kernel == "autograd"


def test_a_resumed_onednn_bf16_run_goes_on_with_a_kernel_this_cpu_has(monkeypatch):
    """A run started on a CPU with oneDNN bf16 (its config.yaml says onednn, bf16) resumed on one without."""
    fake_cpu(monkeypatch, bf16_units=True, onednn_bf16=True)
    saved = tiny_config()
    assert (saved.reward.kernel, saved.reward.precision) == ("onednn", "bf16")
    fake_cpu(monkeypatch, bf16_units=False, onednn_bf16=False)
    assert implementation_here(saved, given=[]) == [("reward.kernel", "onednn")]
    assert apply_preset(saved).reward.kernel == "autograd"
    assert saved.reward.precision == "bf16"  # what the run learned with: bf16 products, emulated here
    # asked for on the command line: not replaced, but refused with the rule (and the fix)
    cfg = tiny_config()
    cfg.reward.kernel, cfg.reward.precision = "onednn", "bf16"
    assert implementation_here(cfg, given=["reward.kernel"]) == []
    with pytest.raises(ValueError, match="needs oneDNN's bf16 kernels.*use reward.kernel=auto"):
        apply_preset(cfg)
    # where the kernel exists, the saved choice is kept
    fake_cpu(monkeypatch, bf16_units=True, onednn_bf16=True)
    cfg.reward.kernel = "onednn"
    assert implementation_here(cfg, given=[]) == [] and cfg.reward.kernel == "onednn"
