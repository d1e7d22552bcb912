import pytest
import torch

from tests.test_preference_loss import tiny_batch
from torchrl_sors import PreferenceLoss, RewardEnsemble
from torchrl_sors.modules.chunked_kernel import chunked_member_rewards


def _grads(net, rewards, weight):
    net.zero_grad()
    (rewards * weight).sum().backward()
    return [p.grad.clone() for p in net.parameters()]


def check_equals_autograd(kernel, preset, shape):
    """``kernel(net, x)``'s rewards and gradients equal autograd's up to float summation order."""
    torch.manual_seed(0)
    net = RewardEnsemble(14, preset=preset)
    x = torch.randn(shape)
    weight = torch.randn(4, shape[-2])  # an arbitrary upstream gradient per reward
    ref = net.member_rewards(x)
    got = kernel(net, x)
    torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-6)
    for g, r in zip(_grads(net, got, weight), _grads(net, ref, weight)):
        assert ((g - r).norm() / r.norm()).item() < 1e-5


PRESET_SHAPES = [("released", (4, 1000, 14)), ("paper", (700, 14))]  # per-member rows / rows shared by members


@pytest.mark.parametrize("preset, shape", PRESET_SHAPES)
def test_fp32_chunks_equal_autograd(preset, shape):
    # 96 does not divide the rows: a ragged last chunk
    check_equals_autograd(lambda net, x: chunked_member_rewards(net, x, chunk_size=96), preset, shape)


def check_bf16_close_to_fp32(kernel):
    """``kernel(net, x)`` in bf16: fp32 rewards and gradients within 1 % and 2 % of autograd's."""
    torch.manual_seed(0)
    net = RewardEnsemble(23)
    x = torch.randn(4, 2000, 23)
    weight = torch.randn(4, 2000)
    ref = net.member_rewards(x)
    got = kernel(net, x)
    assert got.dtype == torch.float32
    assert ((got - ref).norm() / ref.norm()).item() < 1e-2
    for g, r in zip(_grads(net, got, weight), _grads(net, ref, weight)):
        assert g.dtype == torch.float32
        assert ((g - r).norm() / r.norm()).item() < 2e-2


def test_bf16_chunks_close_to_fp32():
    check_bf16_close_to_fp32(lambda net, x: chunked_member_rewards(net, x, precision="bf16"))


@pytest.mark.parametrize("per_member", [False, True])
def test_preference_loss_same_chunked_and_autograd(per_member):
    torch.manual_seed(2)
    net = RewardEnsemble(5, num_members=3)
    td = tiny_batch(torch.tensor([0, 0, 0, 0, 0, 1, 1, 1, 2, 2, 2]) if per_member else None)
    results = []
    for kernel in ("autograd", "chunked"):
        out = PreferenceLoss(net, kernel=kernel, chunk_size=4)(td)
        results.append((out, _grads(net, out["loss_preference"], 1.0)))
    (ref, ref_grads), (got, got_grads) = results
    for key in ("loss_preference", "accuracy", "return_gap"):
        torch.testing.assert_close(got[key], ref[key])
    for g, r in zip(got_grads, ref_grads):
        torch.testing.assert_close(g, r, rtol=1e-4, atol=1e-7)


def test_bad_arguments_are_named():
    net = RewardEnsemble(5)
    with pytest.raises(ValueError, match="chunk_size=0"):
        chunked_member_rewards(net, torch.randn(3, 5), chunk_size=0)
    with pytest.raises(ValueError, match="precision='fp16'"):
        chunked_member_rewards(net, torch.randn(3, 5), precision="fp16")
    with pytest.raises(ValueError, match="6 features, expected 5"):
        chunked_member_rewards(net, torch.randn(3, 6))
    with pytest.raises(ValueError, match="chunk_size=-1"):
        PreferenceLoss(net, chunk_size=-1)
