import copy

import pytest
import torch
from tensordict import TensorDict

from torchrl_sors import PreferenceLoss, RewardEnsemble
from torchrl_sors.rewards.reward_learner import RewardLearner


def pair_samples(seed):
    gen = torch.Generator().manual_seed(seed)

    def sample():  # 4 episodes of 3 steps: pairs (0, 1) and (2, 3)
        obs = torch.randn(12, 4, generator=gen)
        return TensorDict(
            observation=obs,
            action=torch.randn(12, 2, generator=gen),
            episode_id=torch.arange(4).repeat_interleave(3),
            pair_label=torch.tensor([1.0, 0.0]).repeat_interleave(6),
            batch_size=[12],
        )

    return sample


def make_learner(net, *, concurrent, sample=None, steps=4):
    return RewardLearner(
        PreferenceLoss(net),
        torch.optim.Adam(net.parameters(), lr=1e-2),
        sample or pair_samples(0),
        steps=steps,
        concurrent=concurrent,
    )


def params(net):
    return [p.detach().clone() for p in net.parameters()]


def test_concurrent_round_trains_the_same_weights_and_publishes_only_on_collect():
    torch.manual_seed(0)
    net = RewardEnsemble(6)
    plain, background = make_learner(copy.deepcopy(net), concurrent=False), make_learner(net, concurrent=True)
    initial = params(background.reward_network)
    for learner in (plain, background):
        learner.submit()
    background.wait()  # finished but not collected: the relabelling copy is untouched
    for p, q in zip(params(background.reward_network), initial):
        torch.testing.assert_close(p, q, rtol=0, atol=0)
    done_plain, done_background = plain.collect(), background.collect()
    assert done_plain == done_background and done_plain["steps"] == 4
    for p, q, r in zip(
        params(plain.trained_network), params(background.trained_network), params(background.reward_network)
    ):
        torch.testing.assert_close(p, q, rtol=0, atol=0)  # same ops on the same samples
        torch.testing.assert_close(q, r, rtol=0, atol=0)  # published
    assert plain.reward_network is plain.trained_network and background.reward_network is not background.trained_network
    assert background.collect() is None  # nothing pending
    background.close()


def test_worker_errors_and_misuse_are_raised_in_the_caller():
    def bad_sample():
        td = pair_samples(0)()
        td["observation"][0, 0] = float("nan")
        return td

    learner = make_learner(RewardEnsemble(6), concurrent=True, sample=bad_sample)
    learner.submit()
    with pytest.raises(FloatingPointError, match="non-finite"):
        learner.collect()
    learner = make_learner(RewardEnsemble(6), concurrent=True)
    learner.submit()
    learner.wait()
    with pytest.raises(RuntimeError, match="collect"):
        learner.submit()
    learner.close()
    with pytest.raises(ValueError, match="steps=0"):
        make_learner(RewardEnsemble(6), concurrent=False, steps=0)


def test_state_keeps_a_finished_uncollected_round():
    torch.manual_seed(0)
    learner = make_learner(RewardEnsemble(6), concurrent=True)
    learner.submit()
    state = learner.state_dict()  # waits for the round
    restored = make_learner(RewardEnsemble(6), concurrent=True)
    restored.load_state_dict(state)
    assert restored.pending
    for p, q in zip(params(restored.trained_network), params(learner.trained_network)):
        torch.testing.assert_close(p, q, rtol=0, atol=0)
    assert restored.collect()["steps"] == 4
    for p, q in zip(params(restored.reward_network), params(learner.trained_network)):
        torch.testing.assert_close(p, q, rtol=0, atol=0)
    learner.close()
    restored.close()


@pytest.mark.parametrize("flush", [True, False])
def test_background_thread_gets_the_denormal_setting(flush):
    learner = make_learner(RewardEnsemble(6), concurrent=True)
    learner.close()
    learner = RewardLearner(
        learner.loss, learner.optimizer, pair_samples(0), steps=1, concurrent=True, flush_denormal=flush
    )
    learner.submit()  # starts the background thread
    learner.collect()
    tiny = learner._executor.submit(lambda: (torch.tensor([1e-39]) * 1.0).item()).result()
    assert (tiny == 0.0) == flush  # 1e-39 is an fp32 denormal: flushed to zero, or kept
    learner.close()
    learner.submit()  # a closed learner starts a new thread
    assert learner.collect()["steps"] == 1
    learner.close()


def test_concurrent_learner_in_a_user_pipeline_with_the_public_lock(hopper_batches):
    """The documented recipe, outside the trainer: sample_pairs on the learner's thread, writes
    under the sampler's lock (share_lock), a generator of the sampler's own (issue 10.2)."""

    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    from torchrl_sors import TrajectoryPairSampler

    storage = LazyTensorStorage(900)  # episodes are overwritten while the learner draws
    sampler = TrajectoryPairSampler(num_pairs=4, num_members=4, generator=torch.Generator().manual_seed(0))
    sac_rb = TensorDictReplayBuffer(storage=storage, batch_size=32)
    TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=4)
    sampler.share_lock(sac_rb)
    for batch in hopper_batches[:20]:
        sac_rb.extend(batch)
    drawn = []

    def sample():
        pairs = sampler.sample_pairs(storage, keys=["observation", "action", ("collector", "traj_ids")])
        drawn.append(pairs)
        return pairs

    net = RewardEnsemble(11 + 3)
    learner = make_learner(net, concurrent=True, sample=sample, steps=20)
    learner.submit()
    for batch in hopper_batches[20:]:
        sac_rb.extend(batch)  # beside the round
    assert learner.collect()["steps"] == 20
    learner.close()
    for pairs in drawn:  # every drawn episode is one trajectory
        ids, traj = pairs["episode_id"], pairs["collector", "traj_ids"]
        for e in range(int(ids.max()) + 1):
            assert (traj[ids == e] == traj[ids == e][0]).all()
