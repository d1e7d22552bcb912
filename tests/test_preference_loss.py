import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.modules import MLP

from tests.conftest import collect
from torchrl_sors import PreferenceLoss, RewardEnsemble, TrajectoryPairSampler, bradley_terry_loss, episode_returns


def tiny_batch(member_id=None):
    # 3 pairs: (ep0 3 steps, ep1 2 steps) label 1, (ep2, ep3) label 0, (ep4, ep5) tie
    episode_id = torch.tensor([0, 0, 0, 1, 1, 2, 3, 3, 4, 4, 5])
    label_of_pair = torch.tensor([1.0, 0.0, 0.5])
    td = TensorDict(
        observation=torch.randn(11, 3),
        action=torch.randn(11, 2),
        episode_id=episode_id,
        pair_label=label_of_pair[episode_id // 2],
        batch_size=[11],
    )
    if member_id is not None:
        td["member_id"] = member_id
    return td


def bce(logit, label):  # by hand: -[y log s(d) + (1 - y) log(1 - s(d))]
    s = 1 / (1 + math.exp(-logit))
    return -(label * math.log(s) + (1 - label) * math.log(1 - s))


def test_functional_pieces_by_hand():
    rewards = torch.tensor([1.0, 2.0, 0.5, -1.0, 3.0])
    episode_id = torch.tensor([0, 0, 0, 1, 1])
    assert episode_returns(rewards, episode_id, 2).tolist() == [3.5, 2.0]
    discounted = episode_returns(rewards, episode_id, 2, discount=0.5)
    torch.testing.assert_close(discounted, torch.tensor([1 + 1 + 0.125, -1 + 1.5]))
    loss = bradley_terry_loss(torch.tensor([3.5, 2.0, 0.0, 1.0]), torch.tensor([1.0, 0.5]))
    torch.testing.assert_close(loss, torch.tensor([bce(1.5, 1.0), bce(-1.0, 0.5)]))


def test_loss_equals_hand_computed_value_shared_pairs():
    torch.manual_seed(0)
    net = RewardEnsemble(5, num_members=3)
    td = tiny_batch()
    out = PreferenceLoss(net)(td)
    r = net.member_rewards(torch.cat([td["observation"], td["action"]], -1)).detach()  # [K, T]
    expected, correct, decided = 0.0, 0, 0
    for k in range(3):
        R = [float(r[k][td["episode_id"] == e].sum()) for e in range(6)]
        for p, label in enumerate([1.0, 0.0, 0.5]):
            d = R[2 * p] - R[2 * p + 1]
            expected += bce(d, label) / 9
            if label != 0.5:
                decided += 1
                correct += (d > 0) == (label > 0.5)
    assert out["loss_preference"].item() == pytest.approx(expected, rel=1e-5)
    assert out["accuracy"].item() == pytest.approx(correct / decided)
    assert not out["accuracy"].requires_grad and not out["return_gap"].requires_grad


def test_per_member_pairs_match_a_loop_over_members_and_grads_reach_all():
    torch.manual_seed(1)
    net = RewardEnsemble(5, num_members=3, hidden_sizes=(16,))
    member_id = torch.tensor([0, 0, 0, 0, 0, 1, 1, 1, 2, 2, 2])  # pair p belongs to member p
    td = tiny_batch(member_id)
    out = PreferenceLoss(net)(td)
    x = torch.cat([td["observation"], td["action"]], -1)
    r_all = net.member_rewards(x).detach()
    losses = []
    for k, label in enumerate([1.0, 0.0, 0.5]):  # reference: member k on its own pair only
        own = r_all[k]
        R = [own[td["episode_id"] == e].sum() for e in (2 * k, 2 * k + 1)]
        losses.append(bce(float(R[0] - R[1]), label))
    assert out["loss_preference"].item() == pytest.approx(sum(losses) / 3, rel=1e-5)
    out["loss_preference"].backward()
    for layer in net.layers:
        grad_per_member = layer.weight.grad.flatten(1).abs().sum(1)
        assert (grad_per_member > 0).all()
    assert (net.head.grad.abs().sum(1) > 0).all()


def test_shared_pairs_gradients_reach_every_member():
    net = RewardEnsemble(5, num_members=4)
    PreferenceLoss(net)(tiny_batch())["loss_preference"].backward()
    assert (net.layers[0].weight.grad.flatten(1).abs().sum(1) > 0).all()


def test_keys_validation_and_non_finite():
    net = RewardEnsemble(5, num_members=2)
    loss = PreferenceLoss(net)
    td = tiny_batch().rename_key_("pair_label", "label")
    loss.set_keys(pair_label="label")
    assert "label" in loss.in_keys
    loss(td)
    with pytest.raises(ValueError):
        loss.set_keys(not_a_key="x")
    with pytest.raises(ValueError, match="member_id"):
        PreferenceLoss(net)(tiny_batch(torch.full((11,), 3)))
    with pytest.raises(ValueError, match="discount"):
        PreferenceLoss(net, discount=0.0)
    with pytest.raises(ValueError, match="reduction"):
        PreferenceLoss(net, reduction="max")
    with torch.no_grad():
        net.layers[0].weight[0, 0, 0] = float("nan")
    with pytest.raises(FloatingPointError, match="non-finite"):
        PreferenceLoss(net)(tiny_batch())


def _pair_buffer(frames, seed, *, num_pairs, num_members=None):
    storage = LazyTensorStorage(frames)
    sampler = TrajectoryPairSampler(num_pairs=num_pairs, num_members=num_members)
    pair_rb = TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=num_pairs)
    for batch in collect(1, frames, frames_per_batch=200, seed=seed):
        pair_rb.extend(batch)
    return sampler, pair_rb


def _pair_accuracy(predicted, returns):
    """Share of all pairs of distinct-return episodes that `predicted` orders like `returns` (a tie: half)."""
    i, j = torch.triu_indices(returns.numel(), returns.numel(), 1)
    agree = torch.sign(predicted[i] - predicted[j]) * torch.sign(returns[i] - returns[j])
    decided = returns[i] != returns[j]
    return float(((agree > 0).double() + 0.5 * (agree == 0).double())[decided].mean())


def _predicted_returns(net, steps, episode_id):
    with torch.no_grad():
        rewards = net.reward(net.inputs(steps)).reshape(-1)
    return episode_returns(rewards, episode_id, int(episode_id.max()) + 1).double()


# Held-out accuracy must beat every constant-per-step reward (whose return c * length orders
# the episodes by length or against it) and the untrained net by this much. Measured over seeds
# 0-8 on random-policy Hopper: length order 0.79-0.85, trained 0.955-0.975 (fp32 and bf16).
MARGIN = 0.08


@pytest.fixture(scope="module")
def ranking_buffers():
    """Train pairs (6000 random-policy Hopper steps, 4 members) and held-out episodes (3000 steps),
    collected once for both precisions (about 13 s of collection)."""
    return _pair_buffer(6000, 0, num_pairs=10, num_members=4), _pair_buffer(3000, 1, num_pairs=1)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_learns_to_rank_held_out_hopper_episodes(precision, ranking_buffers):
    """300 SGD steps on random-policy Hopper pairs order held-out episodes better than their length.

    The return of a random-policy Hopper episode is mostly its alive bonus, so ordering by length
    already gets ~85 % of the pairs right here; the net must learn what the steps contain.
    """
    (train_sampler, train_rb), (test_sampler, test_rb) = ranking_buffers
    torch.manual_seed(0)
    assert train_sampler.num_episodes > 50 and test_sampler.num_episodes > 50
    # every pair of the held-out episodes (~9000), not a random draw of them
    index, episode_id, returns = test_sampler.latest_episodes(test_sampler.num_episodes)
    steps, returns = test_rb.storage[index], returns.double()
    length_order = _pair_accuracy(torch.bincount(episode_id).double(), returns)

    obs_dim = steps["observation"].shape[-1]
    net = RewardEnsemble(obs_dim + 3)
    before = _pair_accuracy(_predicted_returns(net, steps, episode_id), returns)
    loss_fn = PreferenceLoss(net, precision=precision)
    optim = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=1e-5)
    for _ in range(300):
        loss = loss_fn(train_rb.sample())["loss_preference"]
        optim.zero_grad()
        loss.backward()
        optim.step()
    after = _pair_accuracy(_predicted_returns(net, steps, episode_id), returns)

    # the bar rejects a constant reward per step: the trained net with its input weights zeroed
    constant = RewardEnsemble(obs_dim + 3)
    constant.load_state_dict(net.state_dict())
    with torch.no_grad():
        constant.layers[0].weight.zero_()
    flat = _pair_accuracy(_predicted_returns(constant, steps, episode_id), returns)
    assert flat == pytest.approx(length_order) or flat == pytest.approx(1 - length_order)
    bar = max(length_order, 1 - length_order, before) + MARGIN
    assert flat < bar

    print(
        f"{precision}: held-out pair accuracy: length order {length_order:.3f}, untrained {before:.3f}, "
        f"trained {after:.3f} (bar {bar:.3f}), constant per step {flat:.3f}"
    )
    assert after >= bar, (length_order, before, after)


def test_bf16_matches_fp32_within_tolerance():
    torch.manual_seed(0)
    net = RewardEnsemble(5, num_members=3)
    member_id = torch.tensor([0, 0, 0, 0, 0, 1, 1, 1, 2, 2, 2])
    for td in (tiny_batch(), tiny_batch(member_id)):
        ref = PreferenceLoss(net)(td)
        got = PreferenceLoss(net, precision="bf16")(td)
        assert got["loss_preference"].dtype == torch.float32
        torch.testing.assert_close(got["loss_preference"], ref["loss_preference"], rtol=2e-2, atol=2e-2)
    with pytest.raises(ValueError, match="precision"):
        PreferenceLoss(net, precision="fp16")


def test_missing_entries_and_bad_labels_get_clear_errors():
    """A sample without episode_id raised AttributeError on None; labels outside [0, 1] passed (issue 10.7)."""
    loss = PreferenceLoss(RewardEnsemble(5, num_members=2))
    with pytest.raises(KeyError, match="no 'episode_id' entry.*TrajectoryPairSampler writes"):
        loss(tiny_batch().exclude("episode_id"))
    with pytest.raises(KeyError, match="no 'pair_label' entry"):
        loss(tiny_batch().exclude("pair_label"))
    for bad in (2.0, -1.0, float("nan")):
        td = tiny_batch()
        td["pair_label"][:3] = bad
        with pytest.raises(ValueError, match=r"'pair_label' must lie in \[0, 1\]"):
            loss(td)
    td = tiny_batch()
    td["episode_id"] = td["episode_id"].float()
    with pytest.raises(TypeError, match="integer"):
        loss(td)
    renamed = tiny_batch().rename_key_("episode_id", "traj")
    loss.set_keys(episode_id="traj")
    with pytest.raises(KeyError, match="no 'episode_id' entry"):
        PreferenceLoss(RewardEnsemble(5, num_members=2))(renamed)
    assert torch.isfinite(loss(renamed)["loss_preference"])


# ---- any TensorDict reward module (not a RewardEnsemble): plain autograd --------------------------


class _Squeezed(nn.Module):  # writes [T] instead of [T, 1]
    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, *inputs):
        return self.net(*inputs).squeeze(-1)


def plain_reward(in_keys=("observation", "action"), in_features=5, *, squeeze=False, out_features=1):
    mlp = MLP(in_features=in_features, out_features=out_features, num_cells=[8])  # concatenates its inputs
    return TensorDictModule(_Squeezed(mlp) if squeeze else mlp, in_keys=list(in_keys), out_keys=["learned_reward"])


@pytest.mark.parametrize("squeeze", [False, True], ids=["T_by_1", "T"])
@pytest.mark.parametrize("discount", [1.0, 0.9])
def test_plain_module_loss_equals_hand_computed_value(squeeze, discount):
    """A TensorDictModule writing [T, 1] or [T]: Eq. (1) by hand on its rewards, gradients, untouched sample."""
    torch.manual_seed(0)
    module = plain_reward(squeeze=squeeze)
    td = tiny_batch()
    before = td.clone()
    loss_fn = PreferenceLoss(module, discount=discount)
    assert loss_fn.in_keys == ["observation", "action", "episode_id", "pair_label"]
    out = loss_fn(td)
    assert sorted(out.keys()) == ["accuracy", "loss_preference", "return_gap"]
    with torch.no_grad():
        r = module.module(td["observation"], td["action"]).reshape(-1)
    R, expected, correct = [], 0.0, 0
    for e in range(6):
        own = r[td["episode_id"] == e]
        R.append(float((own * discount ** torch.arange(own.numel())).sum()))
    for p, label in enumerate([1.0, 0.0, 0.5]):
        d = R[2 * p] - R[2 * p + 1]
        expected += bce(d, label) / 3
        correct += label != 0.5 and (d > 0) == (label > 0.5)
    assert out["loss_preference"].item() == pytest.approx(expected, rel=1e-5)
    assert out["accuracy"].item() == pytest.approx(correct / 2)
    assert out["return_gap"].item() == pytest.approx(sum(abs(R[2 * p] - R[2 * p + 1]) for p in range(3)) / 3)
    assert not out["accuracy"].requires_grad and not out["return_gap"].requires_grad
    out["loss_preference"].backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in module.parameters())
    assert td.keys() == before.keys() and (td == before).all()  # the module wrote into a selection only


def test_plain_state_only_module_reads_only_its_in_keys():
    torch.manual_seed(0)
    module = plain_reward(["observation"], 3)
    td = tiny_batch()
    ref = PreferenceLoss(module)(td)["loss_preference"]
    td["action"] = td["action"] + 100.0  # not an input of this module
    torch.testing.assert_close(PreferenceLoss(module)(td)["loss_preference"], ref)
    assert torch.isfinite(PreferenceLoss(module)(td.exclude("action"))["loss_preference"])


def test_plain_module_rejects_ensemble_only_options_and_member_pairs():
    module = plain_reward()
    for kernel in ("auto", "autograd"):
        assert PreferenceLoss(module, kernel=kernel).resolved_kernel() == "autograd"
    for kernel in ("onednn",):
        with pytest.raises(ValueError, match=rf"kernel='{kernel}' needs a RewardEnsemble.*'auto' or 'autograd'"):
            PreferenceLoss(module, kernel=kernel)
    with pytest.raises(ValueError, match=r"precision='bf16' needs a RewardEnsemble.*precision='fp32'"):
        PreferenceLoss(module, precision="bf16")
    with pytest.raises(ValueError, match="kernel='triton'; expected one of"):  # unknown values: as before
        PreferenceLoss(module, kernel="triton")
    member_id = torch.tensor([0, 0, 0, 0, 0, 1, 1, 1, 2, 2, 2])
    with pytest.raises(ValueError, match=r"'member_id' entry.*no members.*num_members=None"):
        PreferenceLoss(module)(tiny_batch(member_id))


class _NoKeys(nn.Module):
    in_keys = ["observation"]

    def forward(self, td):
        return td


def test_plain_module_bad_outputs_get_clear_errors():
    with pytest.raises(TypeError, match="non-empty in_keys and out_keys.*got Linear"):
        PreferenceLoss(nn.Linear(5, 1))
    with pytest.raises(TypeError, match=r"got _NoKeys with in_keys=\['observation'\], out_keys=None"):
        PreferenceLoss(_NoKeys())
    with pytest.raises(ValueError, match=r"'learned_reward' has shape \(11, 2\); expected one reward per step"):
        PreferenceLoss(plain_reward(out_features=2))(tiny_batch())
    seq = TensorDictSequential(
        TensorDictModule(
            MLP(in_features=5, out_features=4, depth=0), in_keys=["observation", "action"], out_keys=["hidden"]
        ),
        TensorDictModule(nn.Linear(4, 1), in_keys=["hidden"], out_keys=["learned_reward"]),
    )
    with pytest.raises(ValueError, match="'hidden' has shape.*selected_out_keys"):
        PreferenceLoss(seq)(tiny_batch())
    with pytest.raises(KeyError, match="reads action, which the batch lacks"):
        PreferenceLoss(plain_reward())(tiny_batch().exclude("action"))
    module = plain_reward()
    with torch.no_grad():
        module.module[0].weight[0, 0] = float("nan")
    with pytest.raises(FloatingPointError, match="non-finite"):
        PreferenceLoss(module)(tiny_batch())


def test_issue19_item12_bradley_terry_loss_takes_integer_and_bool_labels():
    returns = torch.tensor([2.0, 0.0, 0.0, 1.0, 1.0, 1.0])
    expected = bradley_terry_loss(returns, torch.tensor([1.0, 0.0, 1.0]))
    for labels in (torch.tensor([1, 0, 1]), torch.tensor([True, False, True])):
        torch.testing.assert_close(bradley_terry_loss(returns, labels), expected)
    with pytest.raises(ValueError, match=r"labels must lie in \[0, 1\].*got \[2.0\]"):
        bradley_terry_loss(returns, torch.tensor([2, 0, 1]))
    with pytest.raises(ValueError, match=r"labels of shape \(2,\) do not match the 3 pairs"):
        bradley_terry_loss(returns, torch.tensor([1, 0]))


@pytest.fixture(scope="module")
def hopper_pairs():
    """A real per-member pair sample (3 pairs x 2 members of random-policy Hopper episodes)."""
    torch.manual_seed(0)
    _, pair_rb = _pair_buffer(600, 0, num_pairs=3, num_members=2)
    return pair_rb.sample().exclude("index")


def _first_row(sample, episode):
    return int((sample["episode_id"] == episode).nonzero()[0])


def test_issue19_item6_inconsistent_pair_samples_are_refused(hopper_pairs):
    net = RewardEnsemble(hopper_pairs["observation"].shape[-1] + 3, num_members=2)
    loss_fn = PreferenceLoss(net)
    loss_fn(hopper_pairs)  # the sampler's own sample passes
    ids = hopper_pairs["episode_id"]

    other = hopper_pairs.clone()  # the two episodes of pair 1 carry different labels
    row = _first_row(other, 3)
    other["pair_label"][row] = 1.0 - other["pair_label"][row] if other["pair_label"][row] != 0.5 else 1.0
    with pytest.raises(ValueError, match=r"'pair_label' differs between the steps of pair\(s\) \[1\]"):
        loss_fn(other)
    inside = hopper_pairs.clone()  # the steps of one episode disagree
    row = _first_row(inside, 4) + 1
    inside["pair_label"][row] = 0.5 if inside["pair_label"][row] != 0.5 else 0.0
    with pytest.raises(ValueError, match=r"'pair_label' differs between the steps of pair\(s\) \[2\]"):
        loss_fn(inside)
    member = hopper_pairs.clone()  # a step of pair 0 tagged with the other member
    member["member_id"][_first_row(member, 1)] = 1
    with pytest.raises(ValueError, match=r"'member_id' differs between the steps of pair\(s\) \[0\]"):
        loss_fn(member)
    member["member_id"] = member["member_id"] - 1
    with pytest.raises(ValueError, match=r"'member_id' holds negative ids \(-1\)"):
        loss_fn(member)
    gap = hopper_pairs[ids != 3]  # episode 3 has no step: pair 1 would compare against nothing
    with pytest.raises(ValueError, match=r"episode\(s\) \[3\] of 0\.\.11 have no step"):
        loss_fn(gap)
    for wrong in (10, 14):  # ids are 0..11
        with pytest.raises(ValueError, match=f"num_episodes={wrong}, but 'episode_id' goes up to 11"):
            PreferenceLoss(net, num_episodes=wrong)(hopper_pairs)
    PreferenceLoss(net, num_episodes=12)(hopper_pairs)


def test_issue19_item6_interleaved_episodes_are_refused_only_with_a_discount(hopper_pairs):
    net = RewardEnsemble(hopper_pairs["observation"].shape[-1] + 3, num_members=2)
    ids = hopper_pairs["episode_id"]
    a, b = _first_row(hopper_pairs, 0) + 1, _first_row(hopper_pairs, 1)  # swap a step of episodes 0 and 1
    order = torch.arange(ids.numel())
    order[a], order[b] = b, a
    interleaved = hopper_pairs[order]
    with pytest.raises(ValueError, match=r"discount=0\.99.*episode\(s\) \[0, 1\] of 'episode_id' are split"):
        PreferenceLoss(net, discount=0.99)(interleaved)
    # undiscounted, the order of the steps does not change a return: accepted, and the same loss
    torch.testing.assert_close(
        PreferenceLoss(net)(interleaved)["loss_preference"], PreferenceLoss(net)(hopper_pairs)["loss_preference"]
    )


def test_issue19_item6_check_inputs_false_skips_the_checks(hopper_pairs):
    net = RewardEnsemble(hopper_pairs["observation"].shape[-1] + 3, num_members=2)
    inside = hopper_pairs.clone()
    inside["pair_label"][_first_row(inside, 4) + 1] = 0.25
    assert torch.isfinite(PreferenceLoss(net, check_inputs=False)(inside)["loss_preference"])
