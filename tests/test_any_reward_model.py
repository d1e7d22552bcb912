"""Any TensorDict reward module, not only RewardEnsemble: trained by PreferenceLoss, relabelled by RewardRelabel.

On real delayed-reward Hopper-v5 episodes from the project's env builder, a TorchRL Collector with a
random policy and TrajectoryPairSampler pairs.
"""

from __future__ import annotations

import copy

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs.utils import RandomPolicy
from torchrl.modules import MLP

from tests.test_preference_loss import _pair_accuracy
from torchrl_sors import PreferenceLoss, RewardRelabel, TrajectoryPairSampler, episode_returns
from torchrl_sors.config import EnvConfig
from torchrl_sors.envs import make_env

FRAMES = 1500  # about 60-75 random-policy Hopper episodes


def _hopper_pairs(seed: int, *, num_pairs: int):
    """A pair buffer over FRAMES random-policy steps of the delayed Hopper-v5 of `make_env`."""
    env = make_env(EnvConfig(name="hopper", id="Hopper-v5"), seed=seed)
    torch.manual_seed(seed)
    sampler = TrajectoryPairSampler(num_pairs=num_pairs)
    pair_rb = TensorDictReplayBuffer(storage=LazyTensorStorage(FRAMES), sampler=sampler, batch_size=num_pairs)
    collector = Collector(env, RandomPolicy(env.action_spec), frames_per_batch=500, total_frames=FRAMES)
    try:
        for batch in collector:
            pair_rb.extend(batch.reshape(-1))
    finally:
        collector.shutdown()
        if not env.is_closed:
            env.close()
    return sampler, pair_rb


@pytest.fixture(scope="module")
def hopper_pairs():
    """(train sampler, train pair buffer, held-out steps, their episode ids, their true returns)."""
    train_sampler, train_rb = _hopper_pairs(0, num_pairs=10)
    test_sampler, test_rb = _hopper_pairs(1, num_pairs=1)
    assert train_sampler.num_episodes >= 50 and test_sampler.num_episodes >= 50
    index, episode_id, returns = test_sampler.latest_episodes(test_sampler.num_episodes)
    return train_sampler, train_rb, test_rb.storage[index], episode_id, returns.double()


def _mlp_reward(in_keys, in_features):
    mlp = MLP(in_features=in_features, out_features=1, num_cells=[64, 64])
    return TensorDictModule(mlp, in_keys=in_keys, out_keys=["learned_reward"])


def _predicted_returns(module, steps, episode_id):
    with torch.no_grad():
        rewards = module(steps.select(*module.in_keys))[module.out_keys[0]].reshape(-1)
    return episode_returns(rewards, episode_id, int(episode_id.max()) + 1).double()


# Measured over collection seeds 0-5: length order 0.75-0.85, trained 0.93-0.97 (both models).
MARGIN = 0.08


@pytest.mark.parametrize("in_keys", [["observation", "action"], ["observation"]], ids=["state_action", "state_only"])
def test_plain_module_learns_to_rank_held_out_hopper_episodes(hopper_pairs, in_keys):
    """PreferenceLoss + Adam on a plain TensorDictModule MLP beats episode-length order on held-out episodes.

    A random-policy Hopper return is mostly its alive bonus, so a constant reward per step (return
    proportional to length) already orders most pairs; the bar sits above that and above the
    untrained net (either way round), and a constant-per-step copy of the trained net fails it.
    """
    _, train_rb, steps, episode_id, returns = hopper_pairs
    torch.manual_seed(0)
    in_features = sum(steps[key].shape[-1] for key in in_keys)
    module = _mlp_reward(in_keys, in_features)
    length_order = _pair_accuracy(torch.bincount(episode_id).double(), returns)
    before = _pair_accuracy(_predicted_returns(module, steps, episode_id), returns)
    bar = max(length_order, 1 - length_order, before, 1 - before) + MARGIN

    loss_fn = PreferenceLoss(module)
    assert loss_fn.resolved_kernel() == "autograd"
    optim = torch.optim.Adam(module.parameters(), lr=1e-3)
    for _ in range(300):
        sample = train_rb.sample()
        out = loss_fn(sample)
        optim.zero_grad()
        out["loss_preference"].backward()
        optim.step()
    assert sorted(out.keys()) == ["accuracy", "loss_preference", "return_gap"]
    assert "learned_reward" not in sample  # the module wrote into a selection, not the sample
    after = _pair_accuracy(_predicted_returns(module, steps, episode_id), returns)

    constant = copy.deepcopy(module)  # the trained net with its input weights zeroed: constant per step
    with torch.no_grad():
        constant.module[0].weight.zero_()
    flat = _pair_accuracy(_predicted_returns(constant, steps, episode_id), returns)
    assert flat == pytest.approx(length_order) or flat == pytest.approx(1 - length_order)
    assert flat < bar

    print(
        f"{'+'.join(in_keys)}: held-out pair accuracy: length order {length_order:.3f}, untrained {before:.3f}, "
        f"trained {after:.3f} (bar {bar:.3f}), constant per step {flat:.3f}"
    )
    assert after >= bar, (length_order, before, after)


def test_relabel_writes_the_plain_modules_reward_for_the_sampled_rows(hopper_pairs):
    """RewardRelabel(module) in a SAC-style buffer: exactly `module`'s output on each sampled row, as [B, 1]."""
    _, train_rb, *_ = hopper_pairs
    torch.manual_seed(0)
    module = _mlp_reward(["observation", "action"], 14)
    loss_fn = PreferenceLoss(module)
    optim = torch.optim.Adam(module.parameters(), lr=1e-3)
    for _ in range(5):  # weights that are not the initial ones
        loss = loss_fn(train_rb.sample())["loss_preference"]
        optim.zero_grad()
        loss.backward()
        optim.step()

    storage = train_rb.storage
    sac_rb = TensorDictReplayBuffer(storage=LazyTensorStorage(len(storage)), batch_size=64)
    sac_rb.append_transform(RewardRelabel(module))
    sac_rb.extend(storage[: len(storage)])
    batch = sac_rb.sample()
    rows = sac_rb.storage[batch["index"]]
    with torch.no_grad():
        expected = module.module(torch.cat([rows["observation"], rows["action"]], -1))
    assert batch["next", "learned_reward"].shape == (64, 1)
    assert torch.equal(batch["next", "learned_reward"], expected)
    assert not batch["next", "learned_reward"].requires_grad
    # the env reward is untouched; the module's own out key stays out of the batch and the storage
    assert torch.equal(batch["next", "reward"], rows["next", "reward"])
    assert "learned_reward" not in batch
    assert ("next", "learned_reward") not in sac_rb.storage[:].keys(True)
    assert module.training


def test_per_member_pairs_of_real_episodes_are_refused_for_a_plain_module(hopper_pairs):
    """A sample with member_id (TrajectoryPairSampler(num_members=...)): a ValueError, not a silent union."""
    _, train_rb, *_ = hopper_pairs
    storage = train_rb.storage
    sampler = TrajectoryPairSampler(num_pairs=2, num_members=3)
    member_rb = TensorDictReplayBuffer(storage=LazyTensorStorage(len(storage)), sampler=sampler, batch_size=2)
    member_rb.extend(storage[: len(storage)])
    sample = member_rb.sample()
    assert "member_id" in sample
    loss_fn = PreferenceLoss(_mlp_reward(["observation"], 11))
    with pytest.raises(ValueError, match=r"'member_id' entry .* num_members=None"):
        loss_fn(sample)
    assert torch.isfinite(loss_fn(sample.exclude("member_id"))["loss_preference"])  # as one set of pairs
