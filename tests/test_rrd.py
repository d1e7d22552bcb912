import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.modules import MLP

from tests.random_episodes import random_hopper_batches
from torchrl_sors import EpisodeIndex, ReturnDecompositionLoss, TrajectorySubsetSampler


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
            "observation": torch.arange(n, dtype=torch.float32)[:, None],
            "collector": {"traj_ids": torch.tensor(traj)},
            "next": {"reward": torch.tensor(reward)[:, None], "done": torch.tensor(done)[:, None]},
        },
        batch_size=[n],
    )


def test_sampler_layout_subset_rules_and_uniform_episodes(tmp_path):
    sampler = TrajectorySubsetSampler(subset_size=4, generator=torch.Generator().manual_seed(0))
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), sampler=sampler, batch_size=3000)
    rb.extend(_episodes([2, 5, 9, 6], [1.0, 2.0, 3.0, 9.0])[:-1])  # rows 0-1 | 2-6 | 7-15 | 16-20 open
    length_of_row = torch.tensor([2] * 2 + [5] * 5 + [9] * 9)
    first_row = torch.tensor([0] * 2 + [2] * 5 + [7] * 9)
    batch = rb.sample()
    eid, rows = batch["episode_id"], batch["index"]
    assert (eid.diff() >= 0).all() and eid.max() == 2999, "episodes are contiguous blocks 0..batch_size-1"
    assert (rows < 16).all(), "an open episode is never drawn"
    assert batch["episode_length"].dtype == batch["subset_size"].dtype == torch.int64
    assert batch["episode_return"].dtype == torch.float32
    sizes = torch.bincount(eid)
    assert batch.numel() == int(sizes.sum())  # no padding
    for e in range(0, 3000, 7):
        ep = batch[eid == e]
        length = int(length_of_row[ep["index"][0]])
        assert (first_row[ep["index"]] == first_row[ep["index"][0]]).all(), "one stored episode"
        assert (ep["index"].diff() > 0).all(), "distinct steps, in time order"
        assert (ep["episode_length"] == length).all() and (ep["subset_size"] == min(4, length)).all()
        assert ep.numel() == min(4, length), "a shorter episode comes whole"
        assert (ep["episode_return"] == {2: 1.0, 5: 2.0, 9: 3.0}[length]).all()
    # episodes uniformly (not in proportion to their length), each step of a long one with chance 4/9
    per_episode = torch.bincount(length_of_row[rows[eid.diff(prepend=torch.tensor([-1])) != 0]], minlength=10)
    share = per_episode[[2, 5, 9]] / 3000
    assert (share - 1 / 3).abs().max() < 0.03, share
    long_steps = torch.bincount(rows[length_of_row[rows] == 9] - 7, minlength=9) / per_episode[9]
    assert (long_steps - 4 / 9).abs().max() < 0.06, long_steps
    # saved and restored with the generator: the same draws
    sampler.dumps(tmp_path)
    restored = TrajectorySubsetSampler(subset_size=4)
    restored.loads(tmp_path)
    assert torch.equal(restored.sample(rb.storage, 50)[0], sampler.sample(rb.storage, 50)[0])


def _identity_reward():
    return TensorDictModule(torch.nn.Identity(), in_keys=["observation"], out_keys=["reward_hat"])


def test_loss_value_on_a_hand_computed_case():
    td = TensorDict(  # episode 0: R=3, T=4, steps r=1, 2; episode 1: R=1, T=1, r=1; episode 2: R=-2, T=10, r=0.5
        observation=torch.tensor([[1.0], [2.0], [1.0], [0.5]]),
        episode_id=torch.tensor([0, 0, 1, 2]),
        episode_return=torch.tensor([3.0, 3.0, 1.0, -2.0]),
        episode_length=torch.tensor([4, 4, 1, 10]),
        batch_size=[4],
    )
    # predicted returns: 4/2 * 3 = 6, 1/1 * 1 = 1, 10/1 * 0.5 = 5
    per_episode = torch.tensor([(3.0 - 6.0) ** 2, 0.0, (-2.0 - 5.0) ** 2])
    out = ReturnDecompositionLoss(_identity_reward())(td)
    torch.testing.assert_close(out["loss_rrd"], per_episode.mean())
    torch.testing.assert_close(out["predicted_return"], torch.tensor(4.0))
    torch.testing.assert_close(out["episode_return"], torch.tensor(2.0 / 3))
    flat = td.clone()
    flat["observation"] = flat["observation"].squeeze(-1)  # a [T] reward works as well as [T, 1]
    unreduced = ReturnDecompositionLoss(_identity_reward(), reduction="none")(flat)["loss_rrd"]
    torch.testing.assert_close(unreduced, per_episode)
    assert "reward_hat" not in td, "the input tensordict is left as it was"


def test_errors_name_the_problem():
    for bad in (0, -1, 2.5, True):
        with pytest.raises(ValueError, match=f"subset_size={bad!r}"):
            TrajectorySubsetSampler(subset_size=bad)
    with pytest.raises(ValueError, match="reduction='avg'"):
        ReturnDecompositionLoss(_identity_reward(), reduction="avg")
    with pytest.raises(TypeError, match="in_keys and out_keys"):
        ReturnDecompositionLoss(torch.nn.Linear(2, 1))
    sampler = TrajectorySubsetSampler()
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10), sampler=sampler, batch_size=2)
    rb.extend(_episodes([3], [1.0])[:2])
    assert not sampler.ready
    with pytest.raises(RuntimeError, match="no complete episode.*ready"):
        rb.sample()
    td = TensorDict(observation=torch.ones(3, 1), episode_id=torch.tensor([0, 0, 1]), batch_size=[3])
    with pytest.raises(KeyError, match="episode_return"):
        ReturnDecompositionLoss(_identity_reward())(td)
    td.update({"episode_return": torch.tensor([1.0, 1.0, float("nan")]), "episode_length": torch.tensor([2, 2, 1])})
    with pytest.raises(FloatingPointError, match="non-finite"):
        ReturnDecompositionLoss(_identity_reward())(td)
    td["observation"] = torch.ones(3, 2)
    with pytest.raises(ValueError, match=r"expected \[3\] or \[3, 1\]"):
        ReturnDecompositionLoss(_identity_reward())(td)


def _spearman(a, b):
    ra, rb = a.argsort().argsort().float(), b.argsort().argsort().float()
    return float(torch.corrcoef(torch.stack([ra, rb]))[0, 1])


def test_learned_reward_predicts_held_out_hopper_returns_far_better_than_a_constant():
    """RRD on random-policy Hopper-v5 episodes with the delayed env reward (paid every 20 steps and
    at the end: its episode sums are the dense returns), from random subsets of 8 steps (shorter
    than nearly every episode). The learned per-step reward, summed over held-out episodes, must
    rank and predict their returns far better than a constant per-step reward (T * c ranks like the
    episode length), and correlate with the true per-step (dense) reward."""
    torch.manual_seed(0)
    train, held_out = random_hopper_batches(2000, seed=0, frames_per_batch=500), random_hopper_batches(1000, seed=1)
    sampler = TrajectorySubsetSampler(subset_size=8, generator=torch.Generator().manual_seed(0))
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10_000), sampler=sampler, batch_size=32)
    for batch in train:
        rb.extend(batch)
    index = EpisodeIndex()
    held_rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10_000), sampler=index)
    for batch in held_out:
        held_rb.extend(batch)
    assert sampler.num_episodes > 60 and index.num_episodes > 30

    keys = ["observation", "action", ("next", "observation")]
    torch.manual_seed(0)
    net = TensorDictModule(MLP(in_features=11 + 3 + 11, out_features=1, num_cells=[64, 64]), keys, ["learned_reward"])
    loss_fn = ReturnDecompositionLoss(net)
    optim = torch.optim.Adam(loss_fn.parameters(), lr=3e-3)
    for _ in range(400):
        sample = rb.sample()
        steps = sample["step_count"].squeeze(-1)
        assert (steps < sample["episode_length"]).all() and (sample["subset_size"] <= 8).all()
        loss = loss_fn(sample)["loss_rrd"]
        optim.zero_grad()
        loss.backward()
        optim.step()

    lengths, returns = index.complete_episodes()
    rows, episode_id = index.episode_steps(torch.arange(lengths.numel()))
    steps = held_rb.storage[rows]
    with torch.no_grad():
        step_reward = net(steps.select(*keys))["learned_reward"].squeeze(-1)
    predicted = torch.zeros(lengths.numel()).index_add_(0, episode_id, step_reward)
    returns = returns.float()
    train_lengths, train_returns = sampler.complete_episodes()
    c = float((train_returns * train_lengths).sum() / (train_lengths**2).sum())  # the best constant, fitted
    constant_error = float(((c * lengths - returns) ** 2).mean())
    learned_error = float(((predicted - returns) ** 2).mean())
    assert _spearman(predicted, returns) > _spearman(lengths.float(), returns) + 0.1
    assert learned_error < 0.2 * constant_error, (learned_error, constant_error)
    dense = steps["next", "dense_reward"].squeeze(-1)
    assert torch.corrcoef(torch.stack([step_reward, dense]))[0, 1] > 0.5
