"""Behaviour of RewardRelabel: fresh learned rewards in replay-buffer samples, read by SACLoss."""

from __future__ import annotations

import copy

import pytest
import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import DoubleToFloat, GymEnv, TransformedEnv
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate

from torchrl_sors import RewardEnsemble, RewardRelabel

pytestmark = pytest.mark.usefixtures("_seed")


@pytest.fixture(scope="module")
def transitions(hopper):
    torch.manual_seed(0)
    data = hopper.rollout(96, break_when_any_done=False)
    assert data["next", "done"].any()  # a few episode ends, as in a real buffer
    return data


@pytest.fixture
def net(hopper):
    return RewardEnsemble.from_env(hopper)


def make_buffer(net, transitions, batch_size=32, **relabel_kwargs):
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(200), batch_size=batch_size)
    rb.append_transform(RewardRelabel(net, **relabel_kwargs))
    rb.extend(transitions.clone())
    return rb


def root_inputs(batch):
    return torch.cat([batch["observation"], batch["action"]], dim=-1)


# ---- relabelled samples -------------------------------------------------------------------------


def test_sample_gets_the_current_learned_reward(net, transitions):
    rb = make_buffer(net, transitions)
    batch = rb.sample()
    learned = batch["next", "learned_reward"]
    assert learned.shape == batch["next", "reward"].shape == (32, 1)
    with torch.no_grad():
        torch.testing.assert_close(learned, net.reward(root_inputs(batch)))
        # the reward of (s_t, a_t), not of the next observation
        next_inputs = torch.cat([batch["next", "observation"], batch["action"]], dim=-1)
        assert not torch.allclose(learned, net.reward(next_inputs))

    # the env reward is untouched, in the sample and in the storage
    index = batch["index"]
    torch.testing.assert_close(batch["next", "reward"], transitions["next", "reward"][index])
    assert ("next", "learned_reward") not in rb.storage[:].keys(True)


def test_relabelling_has_no_grad(net, transitions):
    rb = make_buffer(net, transitions)
    assert all(p.requires_grad for p in net.parameters())
    learned = rb.sample()["next", "learned_reward"]
    assert learned.grad_fn is None
    assert not learned.requires_grad


def test_new_weights_give_new_labels(net, transitions):
    rb = make_buffer(net, transitions)
    first = rb.sample()
    old_net = copy.deepcopy(net)

    optim = torch.optim.Adam(net.parameters(), lr=0.05)
    loss = -net.reward(root_inputs(first)).mean()
    loss.backward()
    optim.step()

    second = rb.sample()
    with torch.no_grad():
        torch.testing.assert_close(second["next", "learned_reward"], net.reward(root_inputs(second)))
        assert not torch.allclose(second["next", "learned_reward"], old_net.reward(root_inputs(second)))

    # an in-place weight change is seen too (no cached labels, no copy of the model)
    with torch.no_grad():
        net.head.neg_()
    third = rb.sample()
    with torch.no_grad():
        torch.testing.assert_close(third["next", "learned_reward"], net.reward(root_inputs(third)))


def test_buffer_neither_evals_nor_copies_the_model(net, transitions):
    params = list(net.parameters())
    assert net.training
    rb = make_buffer(net, transitions)
    transform = rb._transform[0]
    assert isinstance(transform, RewardRelabel)
    assert transform.reward_network is net
    assert net.training and all(m.training for m in net.modules())
    rb.sample()
    assert net.training
    assert [id(p) for p in transform.reward_network.parameters()] == [id(p) for p in params]
    # the buffer's state does not carry the reward model's weights
    assert not any("head" in key for key in transform.state_dict())


def test_observation_only_model(hopper, transitions):
    net = RewardEnsemble.from_env(hopper, observation_only=True)
    batch = make_buffer(net, transitions).sample()
    with torch.no_grad():
        torch.testing.assert_close(batch["next", "learned_reward"], net.reward(batch["observation"]))


def test_custom_out_key(net, transitions):
    batch = make_buffer(net, transitions, out_key=("next", "r_theta")).sample()
    assert ("next", "learned_reward") not in batch.keys(True)
    with torch.no_grad():
        torch.testing.assert_close(batch["next", "r_theta"], net.reward(root_inputs(batch)))


# ---- SAC ----------------------------------------------------------------------------------------


def make_sac(env):
    obs_dim = env.observation_spec["observation"].shape[-1]
    act_dim = env.action_spec.shape[-1]
    actor_net = nn.Sequential(
        MLP(in_features=obs_dim, out_features=2 * act_dim, num_cells=[32, 32]), NormalParamExtractor()
    )
    actor = ProbabilisticActor(
        TensorDictModule(actor_net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=env.action_spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": env.action_spec.space.low, "high": env.action_spec.space.high},
        return_log_prob=True,
    )
    qvalue = ValueOperator(
        MLP(in_features=obs_dim + act_dim, out_features=1, num_cells=[32, 32]), in_keys=["observation", "action"]
    )
    loss = SACLoss(actor, qvalue, num_qvalue_nets=2, loss_function="l2")
    loss.set_keys(reward="learned_reward")
    loss.make_value_estimator(gamma=0.99)
    SoftUpdate(loss, eps=0.995)
    return loss


def test_sac_loss_reads_the_learned_reward(hopper, net, transitions):
    loss = make_sac(hopper)
    batch = make_buffer(net, transitions, batch_size=16).sample()

    def qvalue_loss(td):
        torch.manual_seed(1)  # SAC samples next actions: same seed, same samples
        return loss(td.clone())

    out = qvalue_loss(batch)
    for key in ("loss_actor", "loss_qvalue", "loss_alpha"):
        assert torch.isfinite(out[key]).all(), key
    sum(out[key] for key in ("loss_actor", "loss_qvalue", "loss_alpha")).backward()
    assert all(p.grad is not None for p in loss.qvalue_network_params.values(True, True))

    # the Q target uses ("next", "learned_reward"), not the env reward
    env_reward_changed = batch.clone()
    env_reward_changed["next", "reward"] = env_reward_changed["next", "reward"] + 100.0
    torch.testing.assert_close(qvalue_loss(env_reward_changed)["loss_qvalue"], out["loss_qvalue"])
    learned_changed = batch.clone()
    learned_changed["next", "learned_reward"] = learned_changed["next", "learned_reward"] + 100.0
    assert qvalue_loss(learned_changed)["loss_qvalue"] > out["loss_qvalue"] + 1.0


# ---- misuse -------------------------------------------------------------------------------------


@pytest.mark.parametrize("out_key", [("next", "reward"), "reward"])
def test_out_key_cannot_overwrite_the_env_reward(net, out_key):
    with pytest.raises(ValueError, match="overwrite the env reward"):
        RewardRelabel(net, out_key=out_key)


@pytest.mark.parametrize(
    "build",
    [
        lambda net: TransformedEnv(GymEnv("Hopper-v5"), RewardRelabel(net)),
        lambda net: GymEnv("Hopper-v5").append_transform(RewardRelabel(net)),
        lambda net: TransformedEnv(GymEnv("Hopper-v5"), DoubleToFloat()).append_transform(RewardRelabel(net)),
    ],
    ids=["TransformedEnv", "append_transform", "append_to_TransformedEnv"],
)
def test_in_an_env_raises(net, build):
    # Raised when the env is built or, at the latest, on its first reset.
    with pytest.raises(RuntimeError, match="replay-buffer transform"):
        env = build(net)
        env.reset()


def test_non_finite_reward_raises(net, transitions):
    rb = make_buffer(net, transitions)
    rb.sample()  # fine before the weight goes bad
    with torch.no_grad():
        net.layers[0].weight[1, 0, 0] = float("nan")
    with pytest.raises(FloatingPointError, match="not finite"):
        rb.sample()


def test_non_finite_check_can_be_disabled(net, transitions):
    rb = make_buffer(net, transitions, check_finite=False)
    with torch.no_grad():
        net.head[0, 0] = float("nan")
    assert torch.isnan(rb.sample()["next", "learned_reward"]).all()


# ---- any TensorDict reward module ---------------------------------------------------------------


class _Squeezed(nn.Module):  # writes [B] instead of [B, 1]
    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, *inputs):
        return self.net(*inputs).squeeze(-1)


def plain_reward(in_keys=("observation", "action"), in_features=14, *, squeeze=False, out_features=1):
    mlp = MLP(in_features=in_features, out_features=out_features, num_cells=[16])  # concatenates its inputs
    return TensorDictModule(_Squeezed(mlp) if squeeze else mlp, in_keys=list(in_keys), out_keys=["r"])


@pytest.mark.parametrize("squeeze", [False, True], ids=["B_by_1", "B"])
def test_plain_module_reward_is_written_as_b_by_1(transitions, squeeze):
    module = plain_reward(squeeze=squeeze)
    rb = make_buffer(module, transitions)
    batch = rb.sample()
    mlp = module.module.net if squeeze else module.module
    with torch.no_grad():
        expected = mlp(batch["observation"], batch["action"])  # [B, 1]
    learned = batch["next", "learned_reward"]
    assert learned.shape == (32, 1) and not learned.requires_grad
    assert torch.equal(learned, expected)
    assert "r" not in batch  # the module's own out key stays out of the batch
    torch.testing.assert_close(batch["next", "reward"], transitions["next", "reward"][batch["index"]])
    assert rb._transform[0].reward_network is module and module.training


def test_plain_state_only_module_and_new_weights(hopper, transitions):
    module = plain_reward(["observation"], hopper.observation_spec["observation"].shape[-1])
    rb = make_buffer(module, transitions, out_key=("next", "r_theta"))
    with torch.no_grad():
        module.module[0].weight.mul_(3.0)  # seen at the next sample: no copy, no cache
    batch = rb.sample()
    with torch.no_grad():
        assert torch.equal(batch["next", "r_theta"], module.module(batch["observation"]))


def test_plain_module_misuse_gets_clear_errors(transitions):
    with pytest.raises(TypeError, match="non-empty in_keys and out_keys.*got Linear"):
        RewardRelabel(nn.Linear(14, 1))
    with pytest.raises(ValueError, match="overwrite the env reward"):
        RewardRelabel(plain_reward(), out_key=("next", "reward"))
    with pytest.raises(ValueError, match=r"'r' has shape \(32, 2\); expected one reward per step"):
        make_buffer(plain_reward(out_features=2), transitions).sample()
    missing = TensorDictModule(nn.Linear(3, 1), in_keys=["pixels"], out_keys=["r"])
    with pytest.raises(KeyError, match="reads pixels, which the batch lacks. Entries present: .*observation"):
        make_buffer(missing, transitions).sample()
    module = plain_reward()
    rb = make_buffer(module, transitions)
    with torch.no_grad():
        module.module[0].weight[0, 0] = float("nan")
    with pytest.raises(FloatingPointError, match="not finite"):
        rb.sample()


def test_issue19_item12_ensemble_on_a_batch_without_action_names_the_missing_key(net, transitions):
    rb = make_buffer(net, transitions.exclude("action"))  # a Hopper batch without its actions
    with pytest.raises(KeyError, match=r"reads action, which the batch lacks\. Entries present: .*observation"):
        rb.sample()
