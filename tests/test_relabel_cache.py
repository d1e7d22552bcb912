import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from tests.random_episodes import random_hopper_batches
from tests.test_trainer import tiny_config
from torchrl_sors import RelabelCache, RewardEnsemble, RewardRelabel
from torchrl_sors.trainer import Trainer

KEY = ("next", "learned_reward")


def _fresh(net, batch):
    with torch.no_grad():
        return net.reward(torch.cat([batch["observation"], batch["action"]], -1))


def _hopper_buffer(capacity):
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(capacity))
    rb.extend(torch.cat(random_hopper_batches(600)))
    return rb


def test_cached_rewards_equal_relabelling_every_batch_and_are_computed_once():
    """On real Hopper steps: each batch's reward is what RewardRelabel writes into that batch (to
    float rounding of the product's size), and a row drawn again before the net changes is read."""
    torch.manual_seed(0)
    rb = _hopper_buffer(1000)
    net = RewardEnsemble(11 + 3)  # Hopper: 11 observations, 3 actions
    relabel = RewardRelabel(net)
    cache = RelabelCache(relabel, capacity=1000)
    draws = 0
    for _ in range(20):
        batch, info = rb.sample(batch_size=500, return_info=True)
        draws += 500
        got = cache(batch.clone(), info["index"])[KEY]
        expected = relabel(batch.clone())[KEY]
        torch.testing.assert_close(got, expected, rtol=0, atol=1e-6)
    assert cache.computed_rows <= 600 < draws  # at most one computation per stored row


def test_rows_are_recomputed_after_the_net_changes_or_the_row_is_rewritten():
    torch.manual_seed(1)
    rb = _hopper_buffer(400)  # 600 steps into 400 rows: the storage wrapped around
    net = RewardEnsemble(11 + 3)
    cache = RelabelCache(RewardRelabel(net), capacity=400)
    index = torch.arange(400)
    before = cache(rb.storage[index], index)[KEY].clone()
    with torch.no_grad():
        net.layers[0].weight.mul_(2.0)
    stale = cache(rb.storage[index], index)[KEY]
    assert torch.equal(stale, before)  # nobody said the weights changed: the cache is the owner's to invalidate
    cache.invalidate()
    torch.testing.assert_close(cache(rb.storage[index], index)[KEY], _fresh(net, rb.storage[index]), rtol=0, atol=1e-6)
    written = rb.extend(torch.cat(random_hopper_batches(200, seed=5)))  # replaces rows 200..399
    cache.invalidate(written)
    computed = cache.computed_rows
    torch.testing.assert_close(cache(rb.storage[index], index)[KEY], _fresh(net, rb.storage[index]), rtol=0, atol=1e-6)
    assert cache.computed_rows - computed == 200  # only the rewritten rows


def test_bad_input_is_refused_with_the_bad_value():
    net = RewardEnsemble(4)
    with pytest.raises(ValueError, match="capacity=0 must be a positive integer"):
        RelabelCache(RewardRelabel(net), capacity=0)
    with pytest.raises(TypeError, match="must be a RewardRelabel, got RewardEnsemble"):
        RelabelCache(net, capacity=4)
    cache = RelabelCache(RewardRelabel(net), capacity=4)
    rows = TensorDict(observation=torch.randn(3, 3), action=torch.randn(3, 1), batch_size=[3])
    with pytest.raises(IndexError, match="indices 2..7 outside the capacity 4"):
        cache(rows, torch.tensor([2, 7, 3]))
    with pytest.raises(ValueError, match="one row per index; got batch size \\(3,\\) for 2 indices"):
        cache(rows, torch.tensor([0, 1]))


@pytest.mark.parametrize("concurrent", [False, True])
def test_the_trainer_gives_the_agent_the_current_reward_of_every_row(tmp_path, concurrent):
    """After reward rounds and a wrapped-around storage, every agent batch carries r_theta of the
    relabelling net as it is now (as relabelling each batch afresh would), with less work."""
    cfg = tiny_config(buffer_size=700)  # 1000 steps into 700 rows: written rows replace old ones
    cfg.reward.concurrent = concurrent
    trainer = Trainer(cfg, tmp_path)
    trainer.train()
    assert trainer.reward_updates > 0 and trainer.reward.relabel_cache is not None
    for _ in range(3):
        batch = trainer._agent_sample(512)
        torch.testing.assert_close(batch[KEY], _fresh(trainer.reward.reward_network, batch), rtol=0, atol=1e-6)
    draws = trainer.agent_updates * cfg.agent.batch_size + 3 * 512
    assert trainer.reward.relabel_cache.computed_rows < draws
    trainer.reward.learner.close()
