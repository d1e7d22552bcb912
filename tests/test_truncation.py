"""Episodes cut by the time limit (``max_episode_steps``): truncated, not terminated, and complete."""

import pytest
import torch

from tests.test_trainer import tiny_config
from torchrl_sors.config import EnvConfig
from torchrl_sors.envs import make_env
from torchrl_sors.trainer import Trainer

MAX_STEPS, DELAY = 13, 5  # not a multiple: a truncated episode pays at steps 5, 10 and 13 (the last 3)


def _healthy(next_obs):
    """Hopper-v5's own termination test on the next observation: torso high and upright enough."""
    z, angle = next_obs[:, 0], next_obs[:, 1]
    return (z > 0.7) & (angle.abs() < 0.2) & (next_obs[:, 1:].abs() < 100).all(-1)


def _episodes(steps):
    """Row indices of each complete episode of flat, time-ordered steps (grouped by trajectory id)."""
    traj = steps["collector", "traj_ids"].reshape(-1)
    done = steps["next", "done"].reshape(-1)
    rows = [(traj == t).nonzero().squeeze(-1) for t in traj.unique()]
    return [r for r in rows if done[r[-1]]]


def _assert_pays_every_delay_and_at_the_end(episode, delay):
    """The delayed reward of one episode: the dense sum of each window, paid at its last step."""
    reward = episode["next", "reward"].reshape(-1).double()
    dense = episode["next", "dense_reward"].reshape(-1).double()
    length = reward.numel()
    paid_at = [t for t in range(1, length + 1) if t % delay == 0 or t == length]  # 1-based steps
    expected = torch.zeros(length, dtype=torch.float64)
    start = 0
    for t in paid_at:
        expected[t - 1] = dense[start:t].sum()
        start = t
    torch.testing.assert_close(reward, expected, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(reward.sum(), dense.sum(), rtol=1e-5, atol=1e-5)


def test_trainer_stores_truncated_episodes_as_complete_unterminated_and_fully_paid(tmp_path):
    env = EnvConfig(name="hopper", id="Hopper-v5", max_episode_steps=MAX_STEPS, delay=DELAY)
    trainer = Trainer(tiny_config(env=env, num_threads=1), tmp_path)  # conftest's 1 thread, for later tests
    trainer.train()
    steps = trainer.storage[: len(trainer.storage)]
    nxt = steps["next"]
    done, truncated, terminated = (nxt[k].reshape(-1) for k in ("done", "truncated", "terminated"))
    step_count = nxt["step_count"].reshape(-1)

    # (a) The time limit truncates: done, but terminated only where Hopper itself fell.
    assert torch.equal(done, truncated | terminated)
    assert torch.equal(truncated, step_count == MAX_STEPS)
    assert torch.equal(terminated, ~_healthy(nxt["observation"]))
    cut = truncated & ~terminated  # ended by the time limit only: SAC must bootstrap these
    assert cut.sum() >= 50, int(cut.sum())  # most random-policy episodes survive 13 steps

    # (b) Truncated episodes are complete episodes for the pair sampler, with all their steps.
    episodes = _episodes(steps)
    assert trainer.reward.pairs.num_episodes == len(episodes) == int(done.sum())
    lengths = torch.tensor([e.numel() for e in episodes])
    ends_cut = torch.stack([cut[e[-1]] for e in episodes])
    assert (lengths[ends_cut] == MAX_STEPS).all() and (lengths <= MAX_STEPS).all()
    pairs = trainer.reward.pair_rb.sample()
    episode_id = pairs["episode_id"]
    last = torch.cat([(episode_id == i).nonzero()[-1] for i in range(int(episode_id.max()) + 1)])  # end steps
    sampled_cut = pairs["next", "truncated"].reshape(-1)[last] & ~pairs["next", "terminated"].reshape(-1)[last]
    assert sampled_cut.any()
    assert (torch.bincount(episode_id)[sampled_cut] == MAX_STEPS).all()
    assert (pairs["next", "step_count"].reshape(-1)[last] == torch.bincount(episode_id)).all()

    # (c) The last, partial window (3 steps) is paid at the truncation: delayed return = dense return.
    for rows in episodes:
        _assert_pays_every_delay_and_at_the_end(steps[rows], DELAY)
    n = int(episode_id.max()) + 1
    label_return = pairs["episode_return"].reshape(-1)[last]  # what the pair labels compare
    dense_return = torch.zeros(n).index_add_(0, episode_id, pairs["next", "dense_reward"].reshape(-1))
    torch.testing.assert_close(label_return, dense_return, rtol=1e-5, atol=1e-4)

    # SAC bootstraps through truncations: both losses read ("next", "terminated"), not "done".
    loss = trainer.agent.loss
    assert loss.tensor_keys.terminated == loss.value_estimator.tensor_keys.terminated == "terminated"
    batch = steps[cut.nonzero().squeeze(-1)]
    with torch.no_grad():
        batch["next", "learned_reward"] = trainer.reward.reward_network.reward(
            trainer.reward.reward_network.inputs(batch)
        )
    for compute in (trainer.agent.update_loss, trainer.agent.loss):  # FusedSACLoss, TorchRL's SACLoss

        def q_loss(data, compute=compute):
            torch.manual_seed(0)
            with torch.no_grad():
                return compute(data.clone())["loss_qvalue"]

        as_stored = q_loss(batch)
        not_done = batch.clone()
        not_done["next", "done"] = torch.zeros_like(not_done["next", "done"])
        assert torch.equal(q_loss(not_done), as_stored)  # "done" plays no part in the target
        ended = batch.clone()
        ended["next", "terminated"] = torch.ones_like(ended["next", "terminated"])
        assert not torch.allclose(q_loss(ended), as_stored)  # terminated=True would drop the bootstrap


@pytest.mark.parametrize("delay", [DELAY, 20])  # 20 > MAX_STEPS: the whole episode is one window
def test_make_env_pays_the_partial_window_at_the_time_limit(delay):
    env = make_env(EnvConfig(name="hopper", id="Hopper-v5", max_episode_steps=MAX_STEPS, delay=delay), seed=0)
    torch.manual_seed(0)
    td = env.rollout(200, break_when_any_done=False)  # random actions; the env resets after each end
    nxt = td["next"]
    done = nxt["done"].reshape(-1)
    ends = done.nonzero().squeeze(-1).tolist()
    assert len(ends) >= 10
    truncated_ends = 0
    start = 0
    for end in ends:
        episode = td[start : end + 1]
        start = end + 1
        _assert_pays_every_delay_and_at_the_end(episode, delay)
        if nxt["truncated"][end].item():
            assert episode.numel() == MAX_STEPS
        fell = not _healthy(nxt["observation"][end : end + 1]).item()
        assert nxt["terminated"][end].item() == fell  # never set by the time limit
        truncated_ends += nxt["truncated"][end].item() and not fell
    assert truncated_ends >= 5
    # per-episode returns kept by RewardSum agree: delayed = dense at every end
    torch.testing.assert_close(nxt["episode_reward"][done], nxt["episode_dense_reward"][done])
