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


# ---- reward.subset_draw=stratified: one step per stratum, weighted by the stratum's length ------------------


def _strata(T: int, K: int) -> torch.Tensor:
    """The boundaries floor(i * S / ...) of an episode of T steps cut into S = min(K, T) strata."""
    S = min(K, T)
    return torch.tensor([i * T // S for i in range(S + 1)])


def test_stratified_draw_takes_one_step_in_each_stratum_weighted_by_its_length():
    from torchrl_sors.data._episode_layout import _stratified_steps

    gen = torch.Generator().manual_seed(0)
    for K in (1, 7, 100):
        length = torch.arange(1, 301)
        episode_id, step, weight = _stratified_steps(length, K, gen, "cpu")
        assert torch.equal(torch.bincount(episode_id, minlength=300), length.clamp(max=K))
        sums = torch.zeros(300, dtype=torch.float64).index_add_(0, episode_id, weight.double())
        assert torch.equal(sums, length.double())  # the weights sum to T, exactly, for every episode
        for e, T in enumerate(length.tolist()):
            bounds, s = _strata(T, K), step[episode_id == e]
            assert ((s >= bounds[:-1]) & (s < bounds[1:])).all()  # one step in each stratum, in time order
            torch.testing.assert_close(weight[episode_id == e], bounds.diff().float())
            if T <= K:  # an episode of at most K steps gives all its steps, weight 1 each
                assert torch.equal(s, torch.arange(T)) and (weight[episode_id == e] == 1).all()


def _estimates(draw, length, reward, K, gen, **kw):
    """Each episode's estimated return sum_t w_t r_t from one draw of ``draw``; ``reward(t, T)``: the
    known reward of step t of an episode of T steps."""
    from torchrl_sors.data._episode_layout import _subset_steps

    if draw is _subset_steps:
        episode_id, step, size = draw(length, K, gen, "cpu")
        weight = (length / size)[episode_id]
    else:
        episode_id, step, weight = draw(length, K, gen, "cpu", **kw)
    r = reward(step.double(), length[episode_id].double())
    return torch.zeros(len(length), dtype=torch.float64).index_add_(0, episode_id, weight.double() * r)


def _reward(t, T):  # a known per-step reward, not constant within any stratum
    return torch.sin(t * 0.37) + (t % 5) * 0.3 + t / T


def _true_return(reward, T: int) -> torch.Tensor:
    return reward(torch.arange(T, dtype=torch.float64), torch.tensor(float(T))).sum()


@pytest.mark.parametrize("common", [None, 2])
def test_the_stratified_estimate_is_unbiased(common):
    from torchrl_sors.data._episode_layout import _stratified_steps

    lengths, K, draws = [37, 1000, 23, 10, 6, 1], 10, 20_000  # T not divisible by K, T = K, T < K
    length = torch.tensor(lengths).repeat(draws)  # 20k independent draws of each episode (pairs: 3 per row)
    kw = {} if common is None else {"common": common}
    est = _estimates(_stratified_steps, length, _reward, K, torch.Generator().manual_seed(1), **kw).view(draws, -1)
    for e, T in enumerate(lengths):
        true = _true_return(_reward, T)
        if T <= K:
            torch.testing.assert_close(est[:, e], true.expand(draws))  # all steps: exact
            continue
        assert est[:, e].std() > 0.1  # the estimate varies with the draw
        se = est[:, e].std() / draws**0.5
        assert (est[:, e].mean() - true).abs() < 4 * se, (T, est[:, e].mean(), true, se)


def test_stratified_has_a_lower_variance_than_uniform_on_a_smooth_reward():
    from torchrl_sors.data._episode_layout import _stratified_steps, _subset_steps

    def smooth(t, T):  # monotone: stratification cannot do worse than uniform
        return (t / (T - 1)) ** 2

    length, gen = torch.full((5000,), 1000), torch.Generator().manual_seed(2)
    uniform = _estimates(_subset_steps, length, smooth, 10, gen)
    stratified = _estimates(_stratified_steps, length, smooth, 10, gen)
    true = _true_return(smooth, 1000)
    assert (uniform.mean() - true).abs() < 4 * uniform.std() / 5000**0.5  # both unbiased ...
    assert (stratified.mean() - true).abs() < 4 * stratified.std() / 5000**0.5
    assert stratified.var() < 0.05 * uniform.var()  # ... stratified with a small share of the variance


def _offsets_agree(steps_a, T_a, steps_b, T_b, K) -> bool:
    """Whether one u in [0, 1) per stratum gives both episodes' steps: start_i + floor(u * len_i)."""
    if T_a <= K or T_b <= K:
        return True  # an episode of at most K steps takes all of them, whatever u
    ba, bb = _strata(T_a, K), _strata(T_b, K)
    lo_a, len_a = (steps_a - ba[:-1]).double(), ba.diff().double()
    lo_b, len_b = (steps_b - bb[:-1]).double(), bb.diff().double()
    # u lies in [off / len, (off + 1) / len) for each: the two intervals must meet in every stratum
    low, high = torch.maximum(lo_a / len_a, lo_b / len_b), torch.minimum((lo_a + 1) / len_a, (lo_b + 1) / len_b)
    return bool((low < high).all())


@pytest.mark.parametrize("k", [2, 4])
@pytest.mark.parametrize("common", [True, False])
def test_common_offsets_share_the_in_stratum_fractions_within_a_pair_or_group(hopper_steps, k, common):
    K = 5
    kw = {"steps_per_episode": K, "subset_draw": "stratified", "common_offsets": common}
    gen = torch.Generator().manual_seed(5)
    if k == 2:
        sampler = TrajectoryPairSampler(num_pairs=30, num_members=2, generator=gen, **kw)
        draw = sampler.sample_pairs
    else:
        sampler = TrajectoryGroupSampler(num_groups=15, group_size=k, num_members=2, generator=gen, **kw)
        draw = sampler.sample_groups
    storage = _stored(hopper_steps, sampler)
    sample = draw(storage)
    lengths = dict(zip(*[t.tolist() for t in hopper_steps["collector", "traj_ids"].unique(return_counts=True)]))
    episodes = []
    for e in range(int(sample["episode_id"].max()) + 1):
        ep = sample[sample["episode_id"] == e]
        T = lengths[int(ep["collector", "traj_ids"][0])]
        steps = ep["step_count"].reshape(-1)
        torch.testing.assert_close(ep["return_scale"].sum(), torch.tensor(float(T)))  # weights sum to T
        episodes.append((steps, T))
    agree = [
        _offsets_agree(*episodes[g * k + a], *episodes[g * k + b], K)
        for g in range(len(episodes) // k)
        for a in range(k)
        for b in range(a + 1, k)
        if min(episodes[g * k + a][1], episodes[g * k + b][1]) > K
    ]
    assert len(agree) > 20
    assert all(agree) if common else not all(agree)


def test_common_offsets_give_episodes_of_one_length_the_same_steps():
    from torchrl_sors.data._episode_layout import _stratified_steps

    gen = torch.Generator().manual_seed(3)
    length = torch.tensor([1000, 1000, 1000, 1000, 999, 1000])
    _, step, _ = _stratified_steps(length, 100, gen, "cpu", common=2)
    step = step.view(6, 100)
    assert torch.equal(step[0], step[1]) and torch.equal(step[2], step[3])  # the same u within each pair
    assert not torch.equal(step[0], step[2])  # a new u for every pair
    assert not torch.equal(step[4], step[5])  # the same u, different strata: floor(u * len_i) can differ
    _, step, _ = _stratified_steps(length[:4], 100, gen, "cpu", common=4)
    assert (step.view(4, 100) == step.view(4, 100)[0]).all()  # and within a group of 4
    _, step, _ = _stratified_steps(length[:2], 100, gen, "cpu")
    assert not torch.equal(step[:100], step[100:])  # without common offsets: independent


def test_stratified_subsets_refuse_what_they_do_not_support():
    stratified = {"steps_per_episode": 8, "subset_draw": "stratified"}
    for make in (TrajectoryPairSampler, TrajectoryGroupSampler):
        with pytest.raises(ValueError, match="steps_per_episode=8 .* discount=0.99"):
            make(discount=0.99, **stratified)
        with pytest.raises(ValueError, match="steps_per_episode=0 must be a positive integer"):
            make(steps_per_episode=0, subset_draw="stratified")
        with pytest.raises(ValueError, match="steps_per_episode=-3 must be a positive integer"):
            make(steps_per_episode=-3, subset_draw="stratified")
        with pytest.raises(ValueError, match="common_offsets=True .* subset_draw='stratified'.*'uniform'"):
            make(steps_per_episode=8, common_offsets=True)
        with pytest.raises(ValueError, match="subset_draw='stratified' .* steps_per_episode=None"):
            make(subset_draw="stratified")
        with pytest.raises(ValueError, match="subset_draw='halton'.*'uniform' or 'stratified'"):
            make(steps_per_episode=8, subset_draw="halton")
        with pytest.raises(ValueError, match="common_offsets=1 must be True or False"):
            make(common_offsets=1, **stratified)


def test_the_config_validates_the_subset_draw():
    from torchrl_sors.config import RewardConfig

    with pytest.raises(ValueError, match=r"reward.subset_draw='halton'.*stratified or uniform"):
        RewardConfig(steps_per_episode=8, subset_draw="halton")
    with pytest.raises(ValueError, match=r"reward.common_offsets=true .* reward.subset_draw=uniform"):
        RewardConfig(steps_per_episode=8, subset_draw="uniform", common_offsets=True)
    with pytest.raises(ValueError, match=r"reward.common_offsets=true .* reward.steps_per_episode=null"):
        RewardConfig(steps_per_episode=None, common_offsets=True)
    for bad in (0, -3, 2.5, True, "all"):
        with pytest.raises(ValueError, match=rf"reward.steps_per_episode={bad!r}; expected null"):
            RewardConfig(steps_per_episode=bad)
    with pytest.raises(ValueError, match=r"reward.common_offsets='yes' must be true, false or null"):
        RewardConfig(steps_per_episode=8, subset_draw="stratified", common_offsets="yes")
    assert (RewardConfig().steps_per_episode, RewardConfig().subset_draw) == (None, "stratified")  # the defaults
    cfg = TrainConfig(env=tiny_config().env, preset=Preset.paper)
    cfg.reward.steps_per_episode, cfg.reward.subset_draw, cfg.reward.common_offsets = 8, "stratified", True
    with pytest.raises(ValueError, match=r"reward.steps_per_episode=8 .* reward.discount=0.99 \(preset=paper\)"):
        apply_preset(cfg)


def test_the_stratified_draw_reaches_the_samplers_and_the_offline_settings():
    from torchrl_sors.config import RewardConfig
    from torchrl_sors.envs import make_env
    from torchrl_sors.rewards.offline import SETTINGS
    from torchrl_sors.rewards.sors import SORSReward

    assert SETTINGS["k100"] == {"steps_per_episode": 100}  # uniform, as before
    for k in (50, 100, 200):
        assert SETTINGS[f"s{k}"] == {"steps_per_episode": k, "subset_draw": "stratified"}
        assert SETTINGS[f"s{k}c"] == {"steps_per_episode": k, "subset_draw": "stratified", "common_offsets": True}
    cfg = tiny_config()
    env = make_env(cfg.env, seed=0)
    for group_size, num_pairs in ((2, 10), (4, 5)):
        rc = RewardConfig(
            steps_per_episode=16,
            subset_draw="stratified",
            common_offsets=True,
            discount=1.0,
            group_size=group_size,
            num_pairs=num_pairs,
            per_member_pairs=True,
            arch=Preset.released,
            precision="fp32",
            kernel="autograd",
        )
        reward = SORSReward(env, LazyTensorStorage(100), rc, capacity=100)
        assert (reward.pairs.steps_per_episode, reward.pairs.subset_draw, reward.pairs.common_offsets) == (
            16,
            "stratified",
            True,
        )
        assert "subset_draw='stratified'" in repr(reward.pairs) and "common_offsets=True" in repr(reward.pairs)
    env.close()


def test_a_run_with_stratified_subsets_updates_the_reward_and_the_agent(tmp_path):
    cfg = tiny_config()
    cfg.reward.steps_per_episode, cfg.reward.subset_draw, cfg.reward.common_offsets = 16, "stratified", True
    trainer = Trainer(cfg, tmp_path)
    assert (trainer.reward.pairs.subset_draw, trainer.reward.pairs.common_offsets) == ("stratified", True)
    trainer.train()
    assert trainer.reward_updates > 0 and trainer.agent_updates > 0
    sample = trainer.reward.pairs.sample_pairs(trainer.storage)
    assert torch.bincount(sample["episode_id"]).max() <= 16


def test_whole_episodes_by_default_and_a_subset_of_k_steps_is_stratified_with_common_offsets(tmp_path):
    # issue 37: the offline benchmark's fastest winner (s50c) fell behind whole episodes on Hopper
    # 100k, so whole episodes stay the default; asking for K steps gives the winner's draw
    cases = {(None, Preset.released): (None, "uniform", False), (50, Preset.released): (50, "stratified", True)}
    cases[None, Preset.paper] = (None, "uniform", False)  # the sampler: whole episodes, no draw to choose
    from torchrl_sors.config import RewardConfig

    for (steps, preset), expected in cases.items():
        reward = RewardConfig(update_every=500, steps_per_update=2, steps_per_episode=steps)
        schedule = {"total_steps": 1000, "warmup_steps": 500, "num_threads": 1}
        cfg = apply_preset(TrainConfig(env=tiny_config().env, preset=preset, algo="sors", reward=reward, **schedule))
        pairs = Trainer(cfg, tmp_path / f"{preset.value}{steps}").reward.pairs
        assert (pairs.steps_per_episode, pairs.subset_draw, pairs.common_offsets) == expected
        assert cfg.reward.steps_per_episode == expected[0] and cfg.reward.common_offsets is expected[2]
