"""Listwise ranking (issue 12.4): TrajectoryGroupSampler groups of k episodes and the Plackett-Luce loss."""

from __future__ import annotations

import itertools
import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from tests.random_episodes import random_hopper_batches
from tests.test_preference_loss import _pair_accuracy, _predicted_returns
from torchrl_sors import PreferenceLoss, RewardEnsemble, TrajectoryPairSampler, bradley_terry_loss
from torchrl_sors.data.group_sampler import TrajectoryGroupSampler
from torchrl_sors.objectives.ranking import plackett_luce_loss


def brute_force_nll(scores: torch.Tensor, true: torch.Tensor) -> torch.Tensor:
    """Mean over the orderings consistent with `true` (ties: every order) of the Plackett-Luce NLL."""
    k = scores.numel()
    orders = [p for p in itertools.permutations(range(k)) if all(true[p[i]] >= true[p[i + 1]] for i in range(k - 1))]
    nll = [sum(torch.logsumexp(scores[list(p[i:])], 0) - scores[p[i]] for i in range(k)) for p in orders]
    return torch.stack(nll).mean()


# ---- the loss ---------------------------------------------------------------------------------------


def test_k2_equals_bradley_terry_values_and_gradients_ties_included():
    torch.manual_seed(0)
    pred = torch.randn(3, 40, 2, dtype=torch.float64, requires_grad=True)  # 3 members, 40 pairs
    true = torch.randint(3, (40, 2)).double()  # many ties
    labels = torch.where(true[:, 0] == true[:, 1], 0.5, (true[:, 0] > true[:, 1]).double())
    assert (labels == 0.5).any() and (labels == 1).any() and (labels == 0).any()
    pl = plackett_luce_loss(pred, true, reduction="none")
    bt = bradley_terry_loss(pred.flatten(-2), labels)
    torch.testing.assert_close(pl, bt, rtol=1e-12, atol=1e-12)
    (g_pl,) = torch.autograd.grad(pl.mean(), pred)
    (g_bt,) = torch.autograd.grad(bt.mean(), pred)
    torch.testing.assert_close(g_pl, g_bt, rtol=1e-12, atol=1e-12)
    # a tie is BT's soft label 0.5, not log 2 (which averaging the likelihood itself would give)
    tie = plackett_luce_loss(torch.tensor([[3.0, 0.0]]), torch.tensor([[1.0, 1.0]]))
    assert tie.item() == pytest.approx(0.5 * (math.log1p(math.exp(-3.0)) + math.log1p(math.exp(3.0))))


def test_k3_hand_computed_value_and_a_tie():
    pred = torch.tensor([[2.0, 0.0, 1.0], [0.5, -1.0, 0.0]], dtype=torch.float64)
    true = torch.tensor([[3.0, 1.0, 2.0], [1.0, 1.0, 0.0]], dtype=torch.float64)
    e = math.exp
    # group 0: order 0 > 2 > 1
    g0 = -math.log(e(2) / (e(2) + e(0) + e(1)) * e(1) / (e(1) + e(0)))
    # group 1: episodes 0 and 1 tied above 2: the mean NLL of the orders (0, 1, 2) and (1, 0, 2)
    z = e(0.5) + e(-1) + e(0)
    g1 = -0.5 * (math.log(e(0.5) / z * e(-1) / (e(-1) + e(0))) + math.log(e(-1) / z * e(0.5) / (e(0.5) + e(0))))
    torch.testing.assert_close(
        plackett_luce_loss(pred, true, reduction="none"), torch.tensor([g0, g1], dtype=torch.float64)
    )
    assert plackett_luce_loss(pred, true).item() == pytest.approx((g0 + g1) / 2, rel=1e-12)
    assert plackett_luce_loss(pred, true, reduction="sum").item() == pytest.approx(g0 + g1, rel=1e-12)


@pytest.mark.parametrize("true", [[1, 1, 1, 1], [3, 1, 1, 2], [0, 0, 5, 5, 5], [2, 2, 0, 0, 1], [1, 2, 3, 4, 5]])
def test_ties_match_every_consistent_ordering_and_are_symmetric(true):
    torch.manual_seed(len(true))
    true = torch.tensor(true, dtype=torch.float64)
    scores = torch.randn(true.numel(), dtype=torch.float64)
    loss = plackett_luce_loss(scores[None], true[None])
    torch.testing.assert_close(loss, brute_force_nll(scores, true), rtol=1e-12, atol=1e-12)
    # relabelling the episodes (same permutation of scores and returns) changes nothing ...
    perm = torch.randperm(true.numel())
    torch.testing.assert_close(plackett_luce_loss(scores[perm][None], true[perm][None]), loss)
    # ... and neither does swapping the scores of two tied episodes
    tied = [(i, j) for i, j in itertools.combinations(range(true.numel()), 2) if true[i] == true[j]]
    for i, j in tied:
        swapped = scores.clone()
        swapped[[i, j]] = scores[[j, i]]
        torch.testing.assert_close(plackett_luce_loss(swapped[None], true[None]), loss)


def test_bad_inputs_get_clear_errors():
    with pytest.raises(ValueError, match=r"\[\.\.\., G, k\], k >= 2"):
        plackett_luce_loss(torch.zeros(4), torch.zeros(4))
    with pytest.raises(ValueError, match="do not match"):
        plackett_luce_loss(torch.zeros(2, 3), torch.zeros(2, 4))
    with pytest.raises(ValueError, match="finite"):
        plackett_luce_loss(torch.zeros(1, 3), torch.tensor([[0.0, float("nan"), 1.0]]))
    with pytest.raises(ValueError, match="reduction"):
        plackett_luce_loss(torch.zeros(1, 3), torch.zeros(1, 3), reduction="max")


def group_batch(member_id=None):
    # 2 groups of 3 episodes: returns (3, 1, 2) and (1, 1, 0): a tie in the second
    episode_id = torch.tensor([0, 0, 1, 2, 2, 2, 3, 4, 4, 5])
    episode_return = torch.tensor([3.0, 1.0, 2.0, 1.0, 1.0, 0.0])
    td = TensorDict(
        observation=torch.randn(10, 3),
        action=torch.randn(10, 2),
        episode_id=episode_id,
        episode_return=episode_return[episode_id],
        batch_size=[10],
    )
    if member_id is not None:
        td["member_id"] = member_id
    return td


@pytest.mark.parametrize("per_member", [False, True])
def test_preference_loss_groups_match_plackett_luce_by_hand(per_member):
    torch.manual_seed(0)
    net = RewardEnsemble(5, num_members=2, hidden_sizes=(16,))
    member_id = torch.tensor([0] * 6 + [1] * 4) if per_member else None  # group g belongs to member g
    td = group_batch(member_id)
    loss_fn = PreferenceLoss(net, group_size=3)
    assert loss_fn.in_keys == ["observation", "action", "episode_id", "episode_return"]
    out = loss_fn(td)
    r = net.member_rewards(torch.cat([td["observation"], td["action"]], -1)).detach()  # [K, T]
    R = torch.stack([torch.stack([r[m][td["episode_id"] == e].sum() for e in range(6)]) for m in range(2)]).double()
    true = torch.tensor([[3.0, 1.0, 2.0], [1.0, 1.0, 0.0]], dtype=torch.float64)
    if per_member:
        terms = [brute_force_nll(R[g, 3 * g : 3 * g + 3], true[g]) for g in range(2)]
        preds = [R[g, 3 * g : 3 * g + 3] for g in range(2)]
    else:
        terms = [brute_force_nll(R[m, 3 * g : 3 * g + 3], true[g]) for m in range(2) for g in range(2)]
        preds = [R[m, 3 * g : 3 * g + 3] for m in range(2) for g in range(2)]
    assert out["loss_preference"].item() == pytest.approx(float(torch.stack(terms).mean()), rel=1e-5)
    correct, decided, gaps = 0, 0, []
    for p, t in zip(preds, [true[g] for g in range(2)] * (1 if per_member else 2), strict=True):
        for i, j in itertools.combinations(range(3), 2):
            gaps.append(abs(float(p[i] - p[j])))
            if t[i] != t[j]:
                decided += 1
                correct += bool((p[i] > p[j]) == (t[i] > t[j]))
    assert out["accuracy"].item() == pytest.approx(correct / decided)
    assert out["return_gap"].item() == pytest.approx(sum(gaps) / len(gaps), rel=1e-5)
    out["loss_preference"].backward()
    assert (net.layers[0].weight.grad.flatten(1).abs().sum(1) > 0).all()  # every member trained


def test_preference_loss_group_size_validation():
    net = RewardEnsemble(5, num_members=2)
    for bad in (1, 0, 3.0, True, "4"):
        with pytest.raises(ValueError, match=f"group_size={bad!r} must be an integer >= 2"):
            PreferenceLoss(net, group_size=bad)
    with pytest.raises(ValueError, match="num_episodes=4 must be a positive multiple of group_size=3"):
        PreferenceLoss(net, group_size=3, num_episodes=4)
    with pytest.raises(ValueError, match="got 6 episodes; groups of group_size=4 need a multiple of 4"):
        PreferenceLoss(net, group_size=4)(group_batch())
    with pytest.raises(KeyError, match="no 'episode_return' entry.*TrajectoryGroupSampler"):
        PreferenceLoss(net, group_size=3)(group_batch().exclude("episode_return"))
    td = group_batch()
    td["episode_return"][0] = 7.0  # one step of episode 0 disagrees
    with pytest.raises(ValueError, match="differs between steps of one episode"):
        PreferenceLoss(net, group_size=3)(td)
    td = group_batch()
    td["episode_return"][3] = float("inf")
    with pytest.raises(ValueError, match="one finite value per step"):
        PreferenceLoss(net, group_size=3)(td)


# ---- the sampler -----------------------------------------------------------------------------------


def episodes_storage(sampler, *, max_size=40, num_episodes=14):
    """Episodes of 2-4 steps (return = 10 * episode number + length), then one still open, in `max_size` rows.

    The oldest ones are partly overwritten. Each step stores its episode number and time step.
    """
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(max_size), sampler=sampler, batch_size=sampler.num_groups)
    lengths = {}
    for ep in range(num_episodes + 1):
        n = 2 + ep % 3
        lengths[ep] = n
        done = torch.zeros(n, 1, dtype=torch.bool)
        done[-1] = ep < num_episodes  # the last one never ends
        reward = torch.zeros(n, 1)
        reward[-1] = 10.0 * ep + n
        rb.extend(
            TensorDict(
                {
                    "collector": {"traj_ids": torch.full((n,), ep)},
                    "step_count": torch.arange(n)[:, None],
                    "ep": torch.full((n,), ep),
                    "next": {"reward": reward, "done": done},
                },
                batch_size=[n],
            )
        )
    return rb, lengths


@pytest.mark.parametrize("num_members", [None, 3])
def test_group_sampler_layout(num_members):
    k, num_groups = 4, 6
    sampler = TrajectoryGroupSampler(
        num_groups=num_groups, group_size=k, num_members=num_members, generator=torch.Generator().manual_seed(0)
    )
    rb, lengths = episodes_storage(sampler)
    assert sampler.group_size == k and sampler.ready
    stored = {int(ep) for ep in rb.storage[: len(rb.storage)]["ep"].unique()}
    intact = {ep for ep in stored if ep < 14 and int((rb.storage[: len(rb.storage)]["ep"] == ep).sum()) == lengths[ep]}
    assert sampler.num_episodes == len(intact) < 14  # the oldest were overwritten, the last is open
    seen = set()
    for sample in (rb.sample(), sampler.sample_groups(rb.storage)):
        assert "group_size" not in sample and "pair_label" not in sample
        episode_id = sample["episode_id"]
        num_blocks = num_members or 1
        assert torch.equal(episode_id.unique_consecutive(), torch.arange(num_blocks * num_groups * k))
        ep = torch.stack([sample["ep"][episode_id == e][0] for e in range(num_blocks * num_groups * k)])
        for e in range(ep.numel()):  # each episode whole, in time order, with its sparse return
            steps = sample[episode_id == e]
            n = lengths[int(ep[e])]
            assert (steps["ep"] == ep[e]).all() and torch.equal(steps["step_count"].reshape(-1), torch.arange(n))
            assert (steps["episode_return"] == 10.0 * ep[e] + n).all()
        groups = ep.view(-1, k)
        assert all(len(set(g.tolist())) == k for g in groups)  # distinct within a group
        assert set(ep.tolist()) <= intact  # only complete, intact episodes
        seen |= set(ep.tolist())
        if num_members is None:
            assert "member_id" not in sample
        else:
            assert torch.equal(sample["member_id"], episode_id // (num_groups * k))
    assert len(seen) > k  # groups differ


def test_group_sampler_refuses_fewer_than_k_episodes_and_bad_arguments():
    sampler = TrajectoryGroupSampler(num_groups=2, group_size=5)
    rb, _ = episodes_storage(sampler, max_size=100, num_episodes=4)
    assert sampler.num_episodes == 4 and not sampler.ready
    with pytest.raises(RuntimeError, match="4 complete episode.*group_size=5 distinct episodes need at least 5"):
        rb.sample()
    with pytest.raises(RuntimeError, match="need at least 5"):
        sampler.sample_groups(rb.storage)
    ready = TrajectoryGroupSampler(num_groups=2, group_size=4)
    rb4, _ = episodes_storage(ready, max_size=100, num_episodes=4)
    assert ready.ready and rb4.sample()["episode_id"].max() == 7
    with pytest.raises(ValueError, match="batch_size=3.*num_groups=2"):
        ready.sample(rb4.storage, 3)
    for kwargs in ({"group_size": 1}, {"group_size": 2.0}, {"num_groups": 0}, {"num_members": 0}):
        with pytest.raises(ValueError, match="must be an integer >= "):
            TrajectoryGroupSampler(**kwargs)


def test_group_size_2_draws_the_pair_samplers_pairs():
    pairs = TrajectoryPairSampler(num_pairs=8, num_members=2, generator=torch.Generator().manual_seed(5))
    groups = TrajectoryGroupSampler(
        num_groups=8, group_size=2, num_members=2, generator=torch.Generator().manual_seed(5)
    )
    for sampler in (pairs, groups):
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), sampler=sampler)
        source = episodes_storage(TrajectoryGroupSampler(), max_size=100)[0].storage
        rb.extend(source[: len(source)])
    for _ in range(3):
        assert torch.equal(pairs.sample(None, 8)[0], groups.sample(None, 8)[0])


# ---- learning on real delayed Hopper-v5 episodes ---------------------------------------------------

FRAMES = 1500  # about 60-75 random-policy Hopper episodes
# As in test_preference_loss: the bar sits this far above length order and the untrained net.
# Measured with collection seeds (0, 1), (2, 3), (4, 5), (6, 7): length order 0.78-0.89, trained 0.95-0.98.
MARGIN = 0.08


def _group_buffer(seed, **sampler_kwargs):
    sampler = TrajectoryGroupSampler(**sampler_kwargs)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(FRAMES), sampler=sampler, batch_size=sampler.num_groups)
    for batch in random_hopper_batches(FRAMES, seed=seed, frames_per_batch=500):
        rb.extend(batch)
    return sampler, rb


def test_groups_of_4_learn_to_rank_held_out_hopper_episodes():
    """PreferenceLoss(group_size=4) + Adam on per-member groups ranks held-out episodes well above length order.

    A random-policy Hopper return is mostly its alive bonus, so a constant reward per step (return
    proportional to length) already orders most pairs; the trained net must beat that by MARGIN,
    and a constant-per-step copy of it does not.
    """
    torch.manual_seed(0)
    train_sampler, train_rb = _group_buffer(0, num_groups=5, group_size=4, num_members=4)
    test_sampler, test_rb = _group_buffer(1, num_groups=1, group_size=4)
    assert train_sampler.num_episodes >= 50 and test_sampler.num_episodes >= 50
    index, episode_id, returns = test_sampler.latest_episodes(test_sampler.num_episodes)
    steps, returns = test_rb.storage[index], returns.double()
    length_order = _pair_accuracy(torch.bincount(episode_id).double(), returns)

    net = RewardEnsemble(steps["observation"].shape[-1] + 3)
    before = _pair_accuracy(_predicted_returns(net, steps, episode_id), returns)
    loss_fn = PreferenceLoss(net, group_size=4)
    optim = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=1e-5)
    for _ in range(200):
        out = loss_fn(train_rb.sample())
        optim.zero_grad()
        out["loss_preference"].backward()
        optim.step()
    after = _pair_accuracy(_predicted_returns(net, steps, episode_id), returns)

    constant = RewardEnsemble(steps["observation"].shape[-1] + 3)
    constant.load_state_dict(net.state_dict())
    with torch.no_grad():
        constant.layers[0].weight.zero_()
    flat = _pair_accuracy(_predicted_returns(constant, steps, episode_id), returns)
    assert flat == pytest.approx(length_order) or flat == pytest.approx(1 - length_order)
    bar = max(length_order, 1 - length_order, before, 1 - before) + MARGIN
    assert flat < bar
    print(
        f"groups of 4: held-out pair accuracy: length order {length_order:.3f}, untrained {before:.3f}, "
        f"trained {after:.3f} (bar {bar:.3f}), constant per step {flat:.3f}; last train accuracy "
        f"{out['accuracy'].item():.3f}"
    )
    assert after >= bar, (length_order, before, after)


# ---- issue 19 ------------------------------------------------------------------------------------------


def test_issue19_item6_group_samples_with_gaps_mixed_members_or_interleaving_are_refused():
    net = RewardEnsemble(5, num_members=2)
    loss_fn = PreferenceLoss(net, group_size=3)
    gap = group_batch()[group_batch()["episode_id"] != 1]  # group 0 without its episode 1
    with pytest.raises(ValueError, match=r"episode\(s\) \[1\] of 0\.\.5 have no step.*each group"):
        loss_fn(gap)
    mixed = group_batch(member_id=torch.tensor([0, 0, 0, 0, 1, 0, 1, 1, 1, 1]))  # a step of group 0 -> member 1
    with pytest.raises(ValueError, match=r"'member_id' differs between the steps of group\(s\) \[0\]"):
        loss_fn(mixed)
    interleaved = group_batch()[torch.tensor([0, 2, 1, 3, 4, 5, 6, 7, 8, 9])]  # episode 0 around episode 1
    with pytest.raises(ValueError, match=r"episode\(s\) \[0\] of 'episode_id' are split"):
        PreferenceLoss(net, group_size=3, discount=0.9)(interleaved)
    loss_fn(interleaved)  # undiscounted: accepted


def test_issue19_item6_group_sampler_refuses_a_nan_return_naming_the_episode():
    sampler = TrajectoryGroupSampler(num_groups=2, group_size=3)
    rb, _ = episodes_storage(sampler, max_size=100, num_episodes=5)
    steps = rb.storage[: len(rb.storage)].clone()  # episodes 0..4 and an open one
    steps["next", "reward"][(steps["ep"] == 2).nonzero()[-1]] = float("nan")  # the last of episode 2's 4 steps
    bad = TensorDictReplayBuffer(
        storage=LazyTensorStorage(100), sampler=TrajectoryGroupSampler(num_groups=2, group_size=3)
    )
    bad.extend(steps)
    with pytest.raises(ValueError, match=r"trajectory id 2, 4 steps.*not finite at step\(s\) \[3\].*group's order"):
        bad.sample(2)
