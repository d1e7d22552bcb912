import pytest
import torch

from tests.test_preference_loss import tiny_batch
from torchrl_sors import PreferenceLoss, RewardEnsemble
from torchrl_sors.modules.onednn_kernel import onednn_available, onednn_member_rewards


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


pytestmark = pytest.mark.skipif(not onednn_available(), reason="this PyTorch build has no oneDNN linear + tanh")


@pytest.mark.parametrize("preset, shape", PRESET_SHAPES)
def test_fp32_equals_autograd(preset, shape):
    check_equals_autograd(onednn_member_rewards, preset, shape)


@pytest.mark.skipif(not onednn_available("bf16"), reason="no oneDNN bf16 on this CPU")
def test_bf16_close_to_fp32():
    check_bf16_close_to_fp32(lambda net, x: onednn_member_rewards(net, x, precision="bf16"))


@pytest.mark.parametrize(
    "member",
    # shared, in order, out of order (one member per pair: PreferenceLoss refuses a pair split between members)
    [None, [0, 0, 0, 0, 0, 1, 1, 1, 2, 2, 2], [2, 2, 2, 2, 2, 0, 0, 0, 1, 1, 1]],
)
def test_every_kernel_gives_the_same_preference_loss(member):
    torch.manual_seed(2)
    net = RewardEnsemble(5, num_members=3)
    td = tiny_batch(None if member is None else torch.tensor(member))
    results = {}
    for kernel in ("autograd", "onednn"):
        out = PreferenceLoss(net, kernel=kernel)(td)
        results[kernel] = (out, _grads(net, out["loss_preference"], 1.0))
    ref, ref_grads = results["autograd"]
    for kernel in ("onednn",):
        got, got_grads = results[kernel]
        for key in ("loss_preference", "accuracy", "return_gap"):
            torch.testing.assert_close(got[key], ref[key])
        for g, r in zip(got_grads, ref_grads):
            torch.testing.assert_close(g, r, rtol=1e-4, atol=1e-7)


CAPABILITIES = [("AVX512", "onednn"), ("AVX2", "autograd"), ("DEFAULT", "autograd")]


@pytest.mark.parametrize("capability, fp32_kernel", CAPABILITIES)
def test_auto_kernel_is_onednn_where_its_fused_tanh_is_fast_else_autograd(monkeypatch, capability, fp32_kernel):
    # oneDNN's fused tanh is fast with AVX-512 and slower than ATen's tanh on an AVX2-only CPU
    monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: capability)
    loss = PreferenceLoss(RewardEnsemble(5))
    assert loss.kernel == "auto"
    assert loss.resolved_kernel("cpu") == fp32_kernel
    assert loss.resolved_kernel("cuda") == "autograd"
    assert PreferenceLoss(RewardEnsemble(5), kernel="autograd").resolved_kernel("cpu") == "autograd"
    assert PreferenceLoss(RewardEnsemble(5), kernel="onednn").resolved_kernel("cpu") == "onednn"
    if onednn_available("bf16"):  # bf16 runs oneDNN wherever it runs at all
        assert PreferenceLoss(RewardEnsemble(5), precision="bf16").resolved_kernel("cpu") == "onednn"


def test_bad_arguments_are_named():
    net = RewardEnsemble(5)
    with pytest.raises(ValueError, match="precision='fp16'"):
        onednn_member_rewards(net, torch.randn(3, 5), precision="fp16")
    with pytest.raises(ValueError, match="6 features, expected 5"):
        onednn_member_rewards(net, torch.randn(3, 6))
    with pytest.raises(ValueError, match="kernel='triton'"):
        PreferenceLoss(net, kernel="triton")
    with pytest.raises(ValueError, match="meta; oneDNN runs on cpu only"):
        onednn_member_rewards(net, torch.randn(3, 5, device="meta"))


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_member_blocks_equal_the_dense_call_and_may_be_empty(precision):
    if not onednn_available(precision):
        pytest.skip(f"no oneDNN {precision}")
    torch.manual_seed(1)
    net = RewardEnsemble(6)
    x = torch.randn(4, 1300, 6)  # 1300 rows: more than one fp32 backward block, and a ragged one
    dense = onednn_member_rewards(net, x, precision=precision)
    weight = torch.randn(4, 1300)
    dense_grads = _grads(net, dense, weight)
    rows = [1300, 0, 1300, 1300]  # member 1 gets no rows: its gradients are zero
    blocks = torch.cat([x[0], x[2], x[3]])
    own = onednn_member_rewards(net, blocks, precision=precision, member_rows=rows)
    torch.testing.assert_close(own, torch.cat([dense[0], dense[2], dense[3]]))
    own_grads = _grads(net, own, torch.cat([weight[0], weight[2], weight[3]]))
    for g, d in zip(own_grads, dense_grads):
        torch.testing.assert_close(g[[0, 2, 3]], d[[0, 2, 3]], rtol=1e-4, atol=1e-6)
        assert (g[1] == 0).all()
    with pytest.raises(ValueError, match="member_rows=\\[1, 2\\] must give 4 non-negative counts"):
        onednn_member_rewards(net, blocks, member_rows=[1, 2])
