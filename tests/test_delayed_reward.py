"""Behaviour of the DelayedReward env transform on real Hopper-v5 envs (single, batched, collected)."""

from __future__ import annotations

import functools

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs import (
    Compose,
    DoubleToFloat,
    GymEnv,
    ParallelEnv,
    RewardSum,
    SerialEnv,
    StepCounter,
    TransformedEnv,
)
from torchrl.envs.utils import check_env_specs, step_mdp

from torchrl_sors import DelayedReward

ENV_NAME = "Hopper-v5"


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


def make_env(delay, max_steps=53, **kwargs) -> TransformedEnv:
    env = TransformedEnv(
        GymEnv(ENV_NAME),
        Compose(StepCounter(max_steps=max_steps), DoubleToFloat(), DelayedReward(delay, **kwargs), RewardSum()),
    )
    env.set_seed(0)
    return env


def make_batched_env(batched_cls, delay, max_steps=25) -> TransformedEnv:
    # The transform sits outside the batched env: its state lives in the [2]-shaped tensordict.
    env = TransformedEnv(
        batched_cls(2, functools.partial(GymEnv, ENV_NAME)),
        Compose(StepCounter(max_steps=max_steps), DoubleToFloat(), DelayedReward(delay)),
    )
    env.set_seed(0)
    return env


def split_episodes(td):
    """Complete episodes of a 1-D trajectory whose first step follows a reset; the unfinished tail is dropped."""
    ends = td["next", "done"].reshape(-1).nonzero().reshape(-1).tolist()
    start = 0
    for end in ends:
        yield td[start : end + 1]
        start = end + 1


def expected_delayed(dense: torch.Tensor, delay: int | None) -> torch.Tensor:
    """Reference: pay the running sum at every delay-th step of the episode and at its last step."""
    out = torch.zeros_like(dense)
    acc = 0.0
    for t in range(len(dense)):
        acc = acc + dense[t]
        if t == len(dense) - 1 or (delay is not None and (t + 1) % delay == 0):
            out[t] = acc
            acc = 0.0
    return out


def check_episodes(td, delay: int | None) -> dict:
    """Asserts the delayed-reward contract on every complete episode of the 1-D trajectory ``td``."""
    stats = {"episodes": 0, "mid_episode_payments": 0, "truncated": 0}
    for ep in split_episodes(td):
        length = ep.shape[0]
        dense = ep["next", "dense_reward"].reshape(-1).double()
        delayed = ep["next", "reward"].reshape(-1).double()
        t = torch.arange(length)

        # the episode really starts at a reset and its step count is t + 1
        assert ep[0]["delayed_reward_steps"].item() == 0
        assert ep[0]["delayed_reward_sum"].item() == 0
        assert ep["next", "delayed_reward_steps"].reshape(-1).tolist() == list(range(1, length + 1))

        # the delayed rewards of a complete episode sum to its dense return
        torch.testing.assert_close(delayed.sum(), dense.sum(), atol=1e-4, rtol=1e-5)

        # non-zero payments only on delay-th steps and on the last step
        may_pay = t == length - 1
        if delay is not None:
            may_pay = may_pay | ((t + 1) % delay == 0)
        assert (delayed[~may_pay] == 0).all(), f"payment off schedule in an episode of length {length}"

        # each payment is the sum of its window; the last step empties the accumulator
        torch.testing.assert_close(delayed, expected_delayed(dense, delay), atol=1e-4, rtol=1e-5)
        assert ep["next", "delayed_reward_sum"][-1].item() == 0

        stats["episodes"] += 1
        stats["mid_episode_payments"] += int((delayed[:-1] != 0).sum())
        stats["truncated"] += int(ep["next", "truncated"][-1].item())
    return stats


# ---- single env ------------------------------------------------------------------------------


@pytest.mark.parametrize("delay", [1, 5, 20, None])
def test_rollout_pays_window_sums_and_keeps_return(delay):
    env = make_env(delay)
    td = env.rollout(700, break_when_any_done=False)
    stats = check_episodes(td, delay)

    assert stats["episodes"] >= 10
    assert stats["truncated"] >= 1  # some episodes were cut by StepCounter mid-window
    if delay == 1:
        assert torch.equal(td["next", "reward"], td["next", "dense_reward"])
    elif delay is None:
        assert stats["mid_episode_payments"] == 0
    else:
        assert stats["mid_episode_payments"] >= 1  # the periodic payment was exercised

    # A following RewardSum sums both rewards: at every episode end the two returns agree.
    done = td["next", "done"].reshape(-1)
    torch.testing.assert_close(
        td["next", "episode_reward"][done], td["next", "episode_dense_reward"][done], atol=1e-4, rtol=1e-5
    )


@pytest.mark.parametrize("source", ["step_counter", "gym_time_limit"])
def test_truncation_pays_the_last_partial_window(source):
    # Episodes of 7 steps with delay 5: payments at t=4 and at the truncation step t=6 (window of 2).
    if source == "step_counter":
        env = TransformedEnv(GymEnv(ENV_NAME), Compose(StepCounter(max_steps=7), DoubleToFloat(), DelayedReward(5)))
    else:  # gymnasium's TimeLimit inside the base env
        env = TransformedEnv(GymEnv(ENV_NAME, max_episode_steps=7), Compose(DoubleToFloat(), DelayedReward(5)))
    env.set_seed(0)
    td = env.rollout(70, break_when_any_done=False)
    stats = check_episodes(td, 5)
    assert stats["truncated"] >= 5

    truncated = td["next", "truncated"].reshape(-1)
    for end in truncated.nonzero().reshape(-1).tolist():
        window = td["next", "dense_reward"][end - 1 : end + 1].sum()
        paid = td["next", "reward"][end]
        assert paid.item() != 0
        torch.testing.assert_close(paid.sum(), window, atol=1e-5, rtol=1e-5)


def test_dense_reward_kept_under_custom_key():
    env = make_env(5, dense_reward_key="env_reward")
    check_env_specs(env)
    assert set(env.reward_keys) == {"reward", "env_reward"}
    td = env.rollout(100, break_when_any_done=False)
    assert ("next", "dense_reward") not in td.keys(True)
    assert td["next", "env_reward"].shape == td["next", "reward"].shape
    assert not torch.equal(td["next", "env_reward"], td["next", "reward"])
    # the kept reward is the env's own dense reward: it is non-zero on every step of a Hopper episode
    assert (td["next", "env_reward"] != 0).all()
    done = td["next", "done"].reshape(-1)
    torch.testing.assert_close(
        td["next", "episode_reward"][done], td["next", "episode_env_reward"][done], atol=1e-4, rtol=1e-5
    )


def test_default_dense_key_matches_undelayed_env_reward():
    # Same seed, same actions: the kept dense reward equals the reward of the env without the transform.
    plain = TransformedEnv(GymEnv(ENV_NAME), Compose(StepCounter(max_steps=53), DoubleToFloat()))
    plain.set_seed(0)
    torch.manual_seed(1)
    ref = plain.rollout(120, break_when_any_done=False)

    env = make_env(5)
    policy = _replay_actions(ref["action"])
    td = env.rollout(120, policy=policy, break_when_any_done=False)
    assert torch.equal(td["action"], ref["action"])
    torch.testing.assert_close(td["next", "dense_reward"], ref["next", "reward"])


def _replay_actions(actions):
    it = iter(actions)

    def policy(td):
        return td.set("action", next(it))

    return policy


@pytest.mark.parametrize("delay", [1, 5, None])
def test_check_env_specs_single(delay):
    check_env_specs(make_env(delay))


# ---- batched envs, collector, partial resets -----------------------------------------------


def _check_batched_rollout(env, delay, steps):
    td = env.rollout(steps, break_when_any_done=False)
    assert td.shape == torch.Size([2, steps])
    done = td["next", "done"].squeeze(-1)
    assert not torch.equal(done[0], done[1]), "precondition: the two envs' episodes end at different times"
    for i in range(2):
        assert check_episodes(td[i], delay)["episodes"] >= 3


def _check_partial_reset(env, delay):
    """Reset env 0 only, passing the carried state: env 0's state goes to 0, env 1's is kept and paid later."""
    assert delay > 5
    td = env.reset()
    dense = []
    for _ in range(3):
        td = env.rand_step(td)
        dense.append(td["next", "dense_reward"].clone())
        td = step_mdp(td)
    assert not td["done"].any(), "precondition: no episode ended in 3 random steps"
    acc_before = td["delayed_reward_sum"].clone()
    assert (acc_before != 0).all()
    assert td["delayed_reward_steps"].reshape(-1).tolist() == [3, 3]

    td["_reset"] = torch.tensor([[True], [False]])
    td = env.reset(td)
    assert td["delayed_reward_steps"].reshape(-1).tolist() == [0, 3]
    assert td["delayed_reward_sum"][0].item() == 0
    assert td["delayed_reward_sum"][1].item() == acc_before[1].item()

    # Env 1 keeps counting its episode and pays, at its delay-th step, all its rewards from before
    # and after env 0's reset; env 0 only accumulates its post-reset rewards.
    for _ in range(delay - 3):
        td = env.rand_step(td)
        assert not td["next", "done"].any(), "precondition: no episode ended before the first payment"
        dense.append(td["next", "dense_reward"].clone())
        paid = td["next", "reward"].clone()
        if len(dense) < delay:
            assert (paid == 0).all()
        td = step_mdp(td)
    dense = torch.stack(dense).squeeze(-1)  # [delay, 2]
    assert td["delayed_reward_steps"].reshape(-1).tolist() == [delay - 3, delay]
    assert paid[0].item() == 0
    torch.testing.assert_close(paid[1, 0], dense[:, 1].sum(), atol=1e-5, rtol=1e-5)
    assert td["delayed_reward_sum"][1].item() == 0
    torch.testing.assert_close(td["delayed_reward_sum"][0, 0], dense[3:, 0].sum(), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("batched_env", [SerialEnv, ParallelEnv])
def test_batched_env_rollout_specs_and_partial_reset(batched_env):
    env = make_batched_env(batched_env, 7)
    try:
        check_env_specs(env)
        _check_batched_rollout(env, 7, 150)
        _check_partial_reset(env, 7)
    finally:
        env.close()


@pytest.mark.parametrize("batched", [False, True])
def test_collector_auto_reset(batched):
    delay, frames_per_batch = 7, 64
    env = make_batched_env(SerialEnv, delay, max_steps=30) if batched else make_env(delay, max_steps=30)
    collector = Collector(env, policy=None, frames_per_batch=frames_per_batch, total_frames=4 * frames_per_batch)
    try:
        batches = [batch.clone() for batch in collector]
    finally:
        collector.shutdown()
    data = torch.cat(batches, dim=-1)  # time is the last batch dim in both cases
    rows = [data] if not batched else [data[0], data[1]]
    straddling = 0
    for row in rows:
        stats = check_episodes(row, delay)
        assert stats["episodes"] >= 3
        # some episode runs across a collector batch boundary (the state is carried between batches)
        per_batch = row.shape[0] // len(batches)
        done = row["next", "done"].reshape(-1)
        straddling += sum(not done[b * per_batch - 1] for b in range(1, len(batches)))
    assert straddling >= 1


# ---- arguments ------------------------------------------------------------------------------


@pytest.mark.parametrize("delay", [0, -3, 2.5, "20", True])
def test_invalid_delay_raises_naming_the_value(delay):
    with pytest.raises(ValueError, match=f"delay={delay!r}".replace(".", r"\.")):
        DelayedReward(delay)


@pytest.mark.parametrize("delay", [1, 20, None])
def test_valid_delay_is_stored(delay):
    assert DelayedReward(delay).delay == delay


def test_forward_outside_an_env_raises():
    # A replay-buffer batch has no episode history: applying the transform offline is refused.
    td = TensorDict(next=TensorDict(reward=torch.ones(4, 1), batch_size=[4]), batch_size=[4])
    with pytest.raises(RuntimeError, match="env transform"):
        DelayedReward(5)(td)


# ---- misuse: applied twice, keys that collide or do not exist (issue 19) --------------------


@pytest.mark.parametrize(
    ("second", "key"),
    [
        (DelayedReward(20), "(dense_reward|delayed_reward_sum)"),
        (DelayedReward(20, dense_reward_key="d2"), "delayed_reward_sum"),
    ],
    ids=["same-keys", "other-dense-key"],
)
def test_issue19_item3_applied_twice_in_a_compose_is_refused(second, key):
    # A second DelayedReward would delay the delayed reward and overwrite dense_reward (or the first
    # one's running sum) with it: refused before any step is taken, naming the key.
    env = TransformedEnv(GymEnv(ENV_NAME), Compose(DoubleToFloat(), DelayedReward(20), second))
    with pytest.raises(ValueError, match=rf"already holds \w+='{key}'.*applied twice"):
        env.rollout(3)


def test_issue19_item3_applied_inside_and_outside_a_batched_env_is_refused():
    def per_env():
        return TransformedEnv(GymEnv(ENV_NAME), DelayedReward(20))

    env = TransformedEnv(SerialEnv(2, per_env), DelayedReward(20))
    try:
        with pytest.raises(ValueError, match=r"already holds \w+='(dense_reward|delayed_reward_sum)'.*applied twice"):
            env.rollout(3)
    finally:
        env.close()


@pytest.mark.parametrize("dense_key", ["reward", ("reward",)])
def test_issue19_item3_dense_key_equal_to_the_reward_key_is_refused(dense_key):
    # The delayed payments would overwrite the env's own reward: refused at construction.
    with pytest.raises(ValueError, match=r"dense_reward_key=.*reward.* equals reward_key='reward'"):
        DelayedReward(20, dense_reward_key=dense_key)


def test_issue19_item3_state_key_equal_to_a_reward_key_is_refused():
    with pytest.raises(ValueError, match=r"accumulator_key='dense_reward' equals dense_reward_key='dense_reward'"):
        DelayedReward(20, accumulator_key="dense_reward")


def test_issue19_item12_missing_reward_key_names_it_and_the_env_reward_keys():
    env = TransformedEnv(GymEnv(ENV_NAME), DelayedReward(20, reward_key="foo"))
    with pytest.raises(KeyError, match=r"reward_key='foo' is not .* reward keys are \['reward'\]"):
        env.rollout(3)
