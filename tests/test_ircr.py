import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import GymEnv, TransformedEnv

from tests.random_episodes import dense_returns, random_hopper_batches
from torchrl_sors import GuidanceReward, TrajectoryPairSampler, TrajectoryStepSampler


def ircr_buffer(capacity, batch_size=64, **sampler_kwargs):
    sampler = TrajectoryStepSampler(**sampler_kwargs)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(capacity), sampler=sampler, batch_size=batch_size)
    rb.append_transform(GuidanceReward(sampler))
    return sampler, rb


def _episodes(lengths, returns, first_traj=0):
    """Hand-made flat steps of consecutive episodes; each episode's return sits on its last step."""
    traj, reward, done = [], [], []
    for k, (length, ret) in enumerate(zip(lengths, returns)):
        traj += [first_traj + k] * length
        reward += [0.0] * (length - 1) + [ret]
        done += [False] * (length - 1) + [True]
    n = len(traj)
    return TensorDict(
        {
            "collector": {"traj_ids": torch.tensor(traj)},
            "next": {"reward": torch.tensor(reward)[:, None], "done": torch.tensor(done)[:, None]},
        },
        batch_size=[n],
    )


def test_guidance_reward_is_the_min_max_normalised_episode_return():
    sampler, rb = ircr_buffer(100, batch_size=300)
    rb.extend(_episodes([2, 1, 3], [1.0, 3.0, 5.0]))  # rows 0-1, 2, 3-5
    episode_of_row = torch.tensor([0, 0, 1, 2, 2, 2])
    batch = rb.sample()
    episode = episode_of_row[batch["index"]]
    guidance = batch["next", "guidance_reward"]
    assert guidance.shape == (300, 1) and guidance.dtype == torch.float32
    assert torch.equal(guidance.squeeze(-1), torch.tensor([0.0, 0.5, 1.0])[episode])
    assert torch.equal(batch["episode_return"], torch.tensor([1.0, 3.0, 5.0])[episode])
    assert batch["episode_return"].dtype == torch.float32
    stored_reward = rb.storage[batch["index"]]["next", "reward"]
    assert torch.equal(batch["next", "reward"], stored_reward), "the env reward is never overwritten"
    assert set(episode.tolist()) == {0, 1, 2}


def test_steps_are_uniform_over_complete_episodes_and_open_ones_never_drawn():
    sampler, rb = ircr_buffer(100, batch_size=8000, generator=torch.Generator().manual_seed(0))
    rb.extend(_episodes([1, 3, 4], [1.0, 2.0, 7.0])[:7])  # rows 0 | 1-3 | 4-6 open (not done)
    assert sampler.num_episodes == 2
    batch = rb.sample()
    counts = torch.bincount(batch["index"], minlength=7).float()
    assert counts[4:].sum() == 0, "an open episode's steps are never drawn"
    share = counts[:4] / counts.sum()  # uniform over steps, not over episodes
    assert (share - 0.25).abs().max() < 0.02, share
    assert batch["next", "guidance_reward"].max() == 1.0  # range [1, 2] without the open episode
    rb.extend(_episodes([4], [7.0], first_traj=2)[3:])  # the episode ends: its 4 steps join
    batch = rb.sample()
    assert (batch["index"] >= 4).any()
    g = batch["next", "guidance_reward"].squeeze(-1)
    assert torch.equal(g[batch["index"] == 0], torch.zeros_like(g[batch["index"] == 0]))
    torch.testing.assert_close(g[batch["index"] == 1], torch.full_like(g[batch["index"] == 1], 1 / 6))
    assert (g[batch["index"] >= 4] == 1.0).all()


def test_circularly_overwritten_episodes_leave_the_draws_and_the_range():
    sampler, rb = ircr_buffer(10, batch_size=2000)
    rb.extend(_episodes([4, 4], [1.0, 2.0]))  # episode 0: rows 0-3, episode 1: rows 4-7
    rb.extend(_episodes([3], [10.0], first_traj=2))  # rows 8, 9, 0: episode 0 loses row 0
    assert sampler.num_episodes == 2
    batch = rb.sample()
    index, g = batch["index"], batch["next", "guidance_reward"].squeeze(-1)
    assert not torch.isin(index, torch.tensor([1, 2, 3])).any(), "the broken episode's rows are never drawn"
    assert set(index.tolist()) == {0, 4, 5, 6, 7, 8, 9}
    new_episode = torch.isin(index, torch.tensor([8, 9, 0]))
    assert (g[new_episode] == 1.0).all() and (g[~new_episode] == 0.0).all()  # range [2, 10]: 1.0 is gone
    # the bookkeeping survives a save and restore
    restored = TrajectoryStepSampler()
    restored.load_state_dict(sampler.state_dict())
    assert restored.complete_episodes().returns.tolist() == [2.0, 10.0]


def test_equal_returns_give_zero_guidance():
    for lengths, returns in (([3, 2], [2.0, 2.0]), ([5], [4.0])):
        sampler, rb = ircr_buffer(100)
        rb.extend(_episodes(lengths, returns))
        batch = rb.sample()
        assert (batch["next", "guidance_reward"] == 0.0).all()


def test_errors_name_the_problem():
    sampler, rb = ircr_buffer(100)
    rb.extend(_episodes([3], [1.0])[:2])  # open
    assert not sampler.ready
    with pytest.raises(RuntimeError, match="no complete episode.*ready"):
        rb.sample()
    with pytest.raises(ValueError, match="overwrite the env reward"):
        GuidanceReward(sampler, out_key=("next", "reward"))
    with pytest.raises(TypeError, match="EpisodeIndex"):
        GuidanceReward(object())
    with pytest.raises(RuntimeError, match="replay-buffer transform"):
        TransformedEnv(GymEnv("Hopper-v5"), GuidanceReward(sampler))
    rb.extend(_episodes([1, 1], [1.0, float("inf")], first_traj=5))
    with pytest.raises(FloatingPointError, match="non-finite"):
        rb.sample()
    with pytest.raises(KeyError, match="episode_return"):
        GuidanceReward(sampler)(TensorDict(batch_size=[2]))
    pairs = TrajectoryPairSampler(num_pairs=2)  # any EpisodeIndex gives the range
    TensorDictReplayBuffer(storage=LazyTensorStorage(10), sampler=pairs).extend(_episodes([1, 2], [0.0, 4.0]))
    out = GuidanceReward(pairs)(TensorDict(episode_return=torch.tensor([0.0, 1.0, 4.0]), batch_size=[3]))
    assert out["next", "guidance_reward"].squeeze(-1).tolist() == [0.0, 0.25, 1.0]


def test_guidance_reward_orders_real_hopper_steps_by_their_episode_dense_return():
    """On random-policy Hopper-v5 episodes (delayed reward), each sampled step's guidance reward is
    strictly increasing in its episode's true (dense) return: what IRCR's credit assignment is for,
    and what a constant per-step reward (or one that ignores the episode) fails."""
    batches = random_hopper_batches(800)
    data = torch.cat(batches)
    dense = dense_returns(data)
    assert len(dense) >= 30
    sampler, rb = ircr_buffer(10_000, batch_size=3000)
    for batch in batches:
        rb.extend(batch)
    assert sampler.num_episodes == len(dense)
    batch = rb.sample()
    traj = batch["collector", "traj_ids"].tolist()
    assert set(traj) <= set(dense), "only steps of complete episodes"
    true_return = torch.tensor([dense[t] for t in traj])
    torch.testing.assert_close(batch["episode_return"], true_return, rtol=1e-5, atol=1e-3)  # delayed sums = dense
    g = batch["next", "guidance_reward"].squeeze(-1)
    assert g.min() == 0.0 and g.max() == 1.0 and len(set(traj)) > 25
    lower = true_return[:, None] < true_return[None, :] - 1e-3  # pairs of steps of a worse and a better episode
    assert lower.sum() > 10**6
    assert (g[:, None] < g[None, :])[lower].all()
    assert (g[:, None] == g[None, :])[torch.tensor(traj)[:, None] == torch.tensor(traj)[None, :]].all()


def test_the_normalisation_range_comes_from_the_buffer_not_the_sampled_batch():
    """Issue 35, item 8: the range is that of every complete stored episode, so a batch that
    misses the best and the worst episode still gets ``(R - R_min) / (R_max - R_min)`` of the
    buffer; normalising over the batch's own returns would give 0 and 1 here instead."""
    # rows 0 | 1-40 | 41-80 | 81, returns -2 (min) | 0 | 4 | 6 (max), then an open episode (100)
    steps = torch.cat([_episodes([1, 40, 40, 1], [-2.0, 0.0, 4.0, 6.0]), _episodes([2], [100.0], first_traj=4)[:1]])
    steps["next", "reward"][-1] = 100.0  # an open episode's reward is outside the range
    sampler, rb = ircr_buffer(100, batch_size=16, generator=torch.Generator().manual_seed(0))
    rb.extend(steps)
    assert GuidanceReward(sampler).return_range() == (-2.0, 6.0)
    middle = []
    for _ in range(20):
        batch = rb.sample()
        index = batch["index"]
        if not ((index == 0) | (index == 81)).any():  # neither extreme episode drawn
            middle.append(batch)
    assert middle, "some batches of 16 of 82 steps miss both one-step extreme episodes"
    for batch in middle:
        ret = batch["episode_return"]
        assert set(ret.tolist()) == {0.0, 4.0}, "each of these batches holds both middle episodes"
        expected = (ret.double() + 2.0) / 8.0  # (R - R_min) / (R_max - R_min) of the buffer: 0.25 and 0.75
        assert torch.equal(batch["next", "guidance_reward"].squeeze(-1), expected.float())
    # a batch of one step, or of one episode's steps, still gets the buffer's range
    only_middle = TensorDict(episode_return=torch.tensor([4.0, 4.0, 4.0]), batch_size=[3])
    assert GuidanceReward(sampler)(only_middle)["next", "guidance_reward"].squeeze(-1).tolist() == [0.75] * 3
