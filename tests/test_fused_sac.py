"""`FusedSACLoss`, the losses the compiled update compiles, computes what TorchRL's SACLoss computes."""

import pytest
import torch
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_sors.agents.sac import make_sac
from torchrl_sors.config import EnvConfig, SACConfig
from torchrl_sors.envs import make_env

KEYS = ("loss_actor", "loss_qvalue", "loss_alpha", "alpha", "entropy")


@pytest.mark.parametrize("env_id", ["Hopper-v5", "Humanoid-v5"])  # Humanoid: actions in [-0.4, 0.4]
def test_fused_losses_and_gradients_equal_sacloss(env_id):
    torch.manual_seed(0)
    env = make_env(EnvConfig(name="x", id=env_id, max_episode_steps=100), seed=0)
    cfg = SACConfig(hidden_sizes=[64, 64], qvalue_lr=1e-3, impl="compiled")
    actor, loss, fused, optim, target = make_sac(env, cfg, reward_key="reward")
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(1000), batch_size=64)
    rb.extend(env.rollout(300, break_when_any_done=False).reshape(-1))
    batch = rb.sample()
    batch["next", "terminated"][:5] = True  # exercise the bootstrap mask
    params = [p for group in optim.param_groups for p in group["params"]]

    def losses_and_grads(fn):
        optim.zero_grad()
        torch.manual_seed(1)
        out = fn(batch.clone())
        (out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]).backward()
        return {k: out[k].detach().clone() for k in KEYS}, [p.grad.clone() for p in params]

    ref, ref_grads = losses_and_grads(loss)
    got, got_grads = losses_and_grads(fused)
    for k in KEYS:
        torch.testing.assert_close(got[k], ref[k], rtol=1e-5, atol=1e-6)
    for a, b in zip(got_grads, ref_grads):  # float summation order: on an AMD EPYC (AVX2) one of
        # Humanoid's 46,720 first-layer gradients differs by 3.2e-6 from SACLoss's; none by 1e-5
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


def test_fused_refuses_a_loss_it_does_not_reproduce():
    from torchrl.objectives import SACLoss

    from torchrl_sors.agents.sac_losses import FusedSACLoss

    env = make_env(EnvConfig(name="x", id="Hopper-v5"), seed=0)
    actor, loss, *_ = make_sac(env, SACConfig(hidden_sizes=[32], qvalue_lr=1e-3, impl="torchrl"), reward_key="reward")
    smooth = SACLoss(actor, loss.qvalue_network, action_spec=env.action_spec_unbatched, loss_function="smooth_l1")
    with pytest.raises(ValueError, match="smooth_l1"):
        FusedSACLoss(
            smooth, actor.module[0].module, reward_key="reward", gamma=0.99, action_spec=env.action_spec_unbatched
        )
