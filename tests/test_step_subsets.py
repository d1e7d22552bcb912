"""reward.steps_per_episode=K: each episode's return from K random steps of it, scaled by T/K."""

import pytest
import torch
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from tests.random_episodes import random_hopper_batches
from tests.test_trainer import tiny_config
from torchrl_sors import PreferenceLoss, RewardEnsemble, TrajectoryGroupSampler, TrajectoryPairSampler
from torchrl_sors.config import Preset, TrainConfig, apply_preset
from torchrl_sors.trainer import Trainer


@pytest.fixture(scope="module")
def hopper_steps():
    return torch.cat(random_hopper_batches(3000, seed=4))  # ~130 random-action episodes of 8-60 steps


def _stored(steps, sampler):
    storage = LazyTensorStorage(10_000)
    rb = TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=getattr(sampler, "num_pairs", 10))
    rb.extend(steps)
    return storage


@pytest.mark.parametrize("make", [TrajectoryPairSampler, lambda **kw: TrajectoryGroupSampler(group_size=4, **kw)])
def test_each_episode_gives_k_distinct_steps_in_time_order_with_its_scale(hopper_steps, make):
    sampler = make(num_members=2, steps_per_episode=5, generator=torch.Generator().manual_seed(0))
    storage = _stored(hopper_steps, sampler)
    draw = sampler.sample_pairs if isinstance(sampler, TrajectoryPairSampler) else sampler.sample_groups
    sample = draw(storage)
    lengths = dict(zip(*[t.tolist() for t in hopper_steps["collector", "traj_ids"].unique(return_counts=True)]))
    for e in range(int(sample["episode_id"].max()) + 1):
        ep = sample[sample["episode_id"] == e]
        T = lengths[int(ep["collector", "traj_ids"][0])]
        steps = ep["step_count"].reshape(-1)
        assert len(steps) == min(5, T) and (steps.diff() > 0).all()  # distinct, in time order
        assert (ep["collector", "traj_ids"] == ep["collector", "traj_ids"][0]).all()  # one episode
        torch.testing.assert_close(ep["return_scale"], torch.full((len(steps),), T / min(5, T)))
    assert (sample["episode_return"] > 0).all()  # labels still from the whole episode's sparse return


def test_every_step_of_an_episode_is_drawn_equally_often():
    from torchrl_sors.data._episode_layout import _subset_steps

    length = torch.tensor([7, 3, 12, 1])  # K=4: the 3- and 1-step episodes give all their steps
    gen, draws = torch.Generator().manual_seed(0), 4000
    counts = torch.zeros(4, 12)
    for _ in range(draws):
        episode_id, step, size = _subset_steps(length, 4, gen, "cpu")
        assert torch.equal(size, torch.tensor([4, 3, 4, 1]))
        assert torch.equal(torch.bincount(episode_id, minlength=4), size)
        assert (step < length[episode_id]).all()
        counts.index_put_((episode_id, step), torch.ones(len(step)), accumulate=True)
    for e, T in enumerate(length.tolist()):
        p = min(4, T) / T  # each step's chance to be in the subset
        sd = (draws * p * (1 - p)) ** 0.5
        assert ((counts[e, :T] - draws * p).abs() <= 4 * sd + 1e-9).all(), (e, counts[e, :T])
        assert (counts[e, T:] == 0).all()


def test_a_k_above_every_length_gives_the_whole_episodes_and_the_same_loss(hopper_steps):
    net = RewardEnsemble(11 + 3, num_members=2)
    samples = []
    for k in (None, 10_000):
        sampler = TrajectoryPairSampler(num_pairs=6, num_members=2, steps_per_episode=k)
        sampler.generator = torch.Generator().manual_seed(3)  # the same pairs for both
        samples.append(sampler.sample_pairs(_stored(hopper_steps, sampler)))
    whole, subset = samples
    assert torch.equal(whole["step_count"], subset["step_count"]) and (subset["return_scale"] == 1).all()
    loss = PreferenceLoss(net)
    torch.testing.assert_close(loss(subset)["loss_preference"], loss(whole)["loss_preference"])


def test_the_scaled_subset_sum_is_an_unbiased_estimate_of_the_return(hopper_steps):
    net = RewardEnsemble(11 + 3, num_members=1)
    sampler = TrajectoryPairSampler(num_pairs=20, steps_per_episode=4, generator=torch.Generator().manual_seed(1))
    storage = _stored(hopper_steps, sampler)
    traj = hopper_steps["collector", "traj_ids"]
    with torch.no_grad():
        exact = {int(t): net.reward(net.inputs(hopper_steps[traj == t])).sum() for t in traj.unique()}
        errors = []
        for _ in range(100):
            sample = sampler.sample_pairs(storage)
            r = net.reward(net.inputs(sample)).reshape(-1) * sample["return_scale"]
            estimate = torch.zeros(40).index_add_(0, sample["episode_id"], r)
            first = sample["episode_id"].diff(prepend=torch.tensor([-1])) != 0
            errors.append(estimate - torch.stack([exact[int(t)] for t in sample["collector", "traj_ids"][first]]))
    err = torch.cat(errors)
    assert err.abs().max() > 1e-3  # episodes longer than K: the estimate varies with the subset
    assert err.mean().abs() < 3 * err.std() / len(err) ** 0.5  # and is right on average


def test_subsets_need_undiscounted_returns():
    with pytest.raises(ValueError, match="steps_per_episode=8 .* discount=0.99"):
        TrajectoryPairSampler(steps_per_episode=8, discount=0.99)
    with pytest.raises(ValueError, match="steps_per_episode=0 must be a positive integer"):
        TrajectoryGroupSampler(steps_per_episode=0)
    cfg = TrainConfig(env=tiny_config().env, preset=Preset.paper)
    cfg.reward.steps_per_episode = 8
    with pytest.raises(ValueError, match=r"reward.steps_per_episode=8 .* reward.discount=0.99 \(preset=paper\)"):
        apply_preset(cfg)


def test_a_run_with_step_subsets_updates_the_reward_and_the_agent(tmp_path):
    cfg = tiny_config()
    cfg.reward.steps_per_episode = 16
    trainer = Trainer(cfg, tmp_path)
    assert trainer.reward.pairs.steps_per_episode == 16
    trainer.train()
    assert trainer.reward_updates > 0 and trainer.agent_updates > 0
    sample = trainer.reward.pairs.sample_pairs(trainer.storage)
    assert torch.bincount(sample["episode_id"]).max() <= 16
