"""A collection loop over the trainer's env without a TensorDict per step (``collection=lean``)."""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, DoubleToFloat, GymEnv, RewardSum, StepCounter, TransformedEnv

from torchrl_sors.envs.delayed_reward import DelayedReward

__all__ = ["LeanCollector"]

LAYOUT = "TransformedEnv(GymEnv(id), StepCounter(max_steps), DoubleToFloat(), DelayedReward(delay), RewardSum())"


def _flat(transform) -> list:
    if isinstance(transform, Compose):
        return [t for child in transform for t in _flat(child)]
    return [transform]


def unsupported(env) -> str | None:
    """Why :class:`LeanCollector` cannot step ``env`` (``None`` if it can)."""
    if not isinstance(env, TransformedEnv) or not isinstance(env.base_env, GymEnv):
        return f"the env is a {type(env).__name__} over {type(getattr(env, 'base_env', env)).__name__}, not {LAYOUT}"
    base = env.base_env
    if base.batch_size != torch.Size([]) or base.device not in (None, torch.device("cpu")):
        return f"the GymEnv has batch size {list(base.batch_size)} on {base.device}; one env on the CPU is needed"
    if base.wrapper_frame_skip != 1 or base.info_dict_reader or base.from_pixels:
        return "the GymEnv skips frames, reads infos or renders pixels"
    if list(base.observation_spec.keys()) != ["observation"] or base.action_keys != ["action"]:
        return f"the GymEnv's observations {list(base.observation_spec.keys())} are not one 'observation' entry"
    kinds = [type(t) for t in _flat(env.transform)]
    if kinds != [StepCounter, DoubleToFloat, DelayedReward, RewardSum]:
        return f"its transforms are {[k.__name__ for k in kinds]}, not those of {LAYOUT}"
    counter, to_float, delayed, sums = _flat(env.transform)
    if (counter.step_count_keys, counter.truncated_keys, counter.update_done) != (["step_count"], ["truncated"], True):
        return "its StepCounter has other keys than step_count / truncated"
    if to_float.in_keys not in (None, []) and not {"observation"} <= set(to_float.in_keys):
        return f"its DoubleToFloat converts {to_float.in_keys} only"
    if delayed.in_keys != ["reward"] or sorted(sums.in_keys) != sorted(["reward", delayed.dense_reward_key]):
        return f"its RewardSum sums {sums.in_keys}, not reward and {delayed.dense_reward_key!r}"
    return None


class LeanCollector:
    """Yields the batches TorchRL's ``Collector`` would over the trainer's env, about 4x cheaper per step.

    Why it exists (TorchRL has no TensorDict-free collector): through TorchRL's ``Collector``,
    an env step of the trainer's env costs ~0.9 ms on one core here, most of it TensorDict
    bookkeeping of the env and its four transforms, against ~0.2 ms for the same gymnasium step,
    policy call and reward arithmetic on plain arrays (``benchmarks/collection_floor.py``). This
    loop steps the gymnasium env inside the ``GymEnv`` directly and computes the transforms' step
    in plain Python, written again here from ``StepCounter`` (count, truncation at ``max_steps``),
    ``DoubleToFloat``, :class:`~torchrl_sors.envs.delayed_reward.DelayedReward` (the payment every
    ``delay`` steps and at episode end, the dense reward kept) and ``RewardSum`` (both returns),
    in float32 as the transforms compute them. Resets go through the TorchRL env (``env.reset()``),
    so every episode starts exactly as there. Rows are written into arrays; each batch becomes one
    TensorDict with the Collector's keys, shapes and dtypes, trajectory ids
    (``("collector", "traj_ids")``, counted from 0) included.

    With the same env, seed and policy its batches equal the Collector's bit for bit, the random
    warm-up frames included (drawn from the env's action spec, as ``Collector`` draws them;
    ``tests/test_lean_collector.py``). Only the layout of :func:`torchrl_sors.envs.make_env` with
    one env on the CPU is supported; any other env is refused naming what differs (use TorchRL's
    ``Collector`` there).

    Args:
        env (TransformedEnv): ``make_env(cfg, seed=...)`` with ``num_envs=1``.
        policy (TanhNormalSampler or GaussianExploration): the collection policy, called as
            ``policy.act(observation)`` (an exploring action, as the Collector's RANDOM exploration).

    Keyword Args:
        frames_per_batch (int): env steps per batch.
        total_frames (int): steps in all; the last batch is whole, as with ``Collector``.
        init_random_frames (int, optional): the first batches, until this many steps, take uniform
            random actions from the env's action spec.

    Examples:
        >>> from torchrl_sors.agents.sac import make_sac, TanhNormalSampler
        >>> from torchrl_sors.config import EnvConfig, SACConfig
        >>> from torchrl_sors.envs import make_env
        >>> env = make_env(EnvConfig(name="hopper", id="Hopper-v5", delay=5), seed=0)
        >>> actor, *_ = make_sac(env, SACConfig(hidden_sizes=[32, 32], qvalue_lr=1e-3), reward_key="reward")
        >>> spec = env.action_spec_unbatched
        >>> policy = TanhNormalSampler(actor.module[0].module, spec.space.low, spec.space.high)
        >>> collector = LeanCollector(env, policy, frames_per_batch=50, total_frames=100, init_random_frames=50)
        >>> batches = list(collector)
        >>> [batch.batch_size for batch in batches]
        [torch.Size([50]), torch.Size([50])]
        >>> batch = batches[-1]
        >>> batch["next", "reward"].shape, batch["collector", "traj_ids"].dtype
        (torch.Size([50, 1]), torch.int64)
    """

    def __init__(
        self,
        env: TransformedEnv,
        policy,
        *,
        frames_per_batch: int,
        total_frames: int,
        init_random_frames: int | None = None,
    ):
        why = unsupported(env)
        if why is not None:
            raise ValueError(f"LeanCollector: {why}. Use TorchRL's Collector (collection=torchrl) for this env.")
        if not callable(getattr(policy, "act", None)):
            raise TypeError(
                f"LeanCollector: the policy needs an act(observation) -> action method (TanhNormalSampler, "
                f"GaussianExploration); got {type(policy).__name__}."
            )
        if frames_per_batch < 1 or total_frames < 0:
            raise ValueError(
                f"LeanCollector: frames_per_batch={frames_per_batch} must be > 0, total_frames={total_frames} >= 0."
            )
        self.env, self.policy = env, policy
        self.frames_per_batch, self.total_frames = frames_per_batch, total_frames
        self.init_random_frames = init_random_frames or 0
        counter, _, delayed, sums = _flat(env.transform)
        self._max_steps, self._delay = counter.max_steps, delayed.delay
        summed = dict(zip(sums.in_keys, sums.out_keys))
        self._keys = {  # the transforms' entries, by role
            "dense": delayed.dense_reward_key,
            "acc": delayed.accumulator_key,
            "count": delayed.count_key,
            "return": summed["reward"],
            "dense_return": summed[delayed.dense_reward_key],
        }
        self._gym = env.base_env._env  # the gymnasium env inside TorchRL's GymEnv (no public accessor)
        self._obs_dim = env.observation_spec["observation"].shape[-1]
        self._act_dim = env.action_spec.shape[-1]
        self._frames, self._next_traj = 0, 0
        self._begin(env.reset())  # as Collector does when it is built
        # Collector also runs the policy once when it is built (to learn its output keys), which
        # draws one action's noise from torch's generator; drawing it here keeps the two streams equal.
        policy.act(torch.zeros_like(self._obs))

    def _begin(self, reset: TensorDict) -> None:
        """Takes an episode's start state from TorchRL's reset."""
        k = self._keys
        self._obs = reset["observation"]
        self._steps = int(reset["step_count"])
        self._acc, self._count = np.float32(reset[k["acc"]].item()), int(reset[k["count"]])
        self._ret, self._dense_ret = np.float32(reset[k["return"]].item()), np.float32(reset[k["dense_return"]].item())
        self._flags = tuple(bool(reset[f]) for f in ("done", "terminated", "truncated"))
        self._traj, self._next_traj = self._next_traj, self._next_traj + 1

    def __iter__(self):
        while self._frames < self.total_frames:
            batch = self._rollout(random=self._frames < self.init_random_frames)
            self._frames += self.frames_per_batch
            if self._frames >= self.total_frames:
                self.env.close()  # as Collector does
            yield batch

    def _rollout(self, *, random: bool) -> TensorDict:
        n, f32 = self.frames_per_batch, np.float32
        obs, action = np.empty((n, self._obs_dim), f32), np.empty((n, self._act_dim), f32)
        nobs = np.empty((n, self._obs_dim), f32)
        scalars = {name: np.empty((2, n, 1), f32) for name in ("acc", "return", "dense_return")}
        reward, dense = np.empty((n, 1), f32), np.empty((n, 1), f32)
        steps, counts = np.empty((2, n, 1), np.int64), np.empty((2, n, 1), np.int64)
        flags = np.empty((2, 3, n, 1), bool)  # (root, next) x (done, terminated, truncated)
        traj = np.empty(n, np.int64)
        max_steps, delay, zero = self._max_steps, self._delay, f32(0.0)
        for j in range(n):
            a = self.env.rand_action()["action"] if random else self.policy.act(self._obs)
            obs[j], action[j], traj[j] = self._obs.numpy(), a.numpy(), self._traj
            steps[0, j], counts[0, j], flags[0, :, j, 0] = self._steps, self._count, self._flags
            scalars["acc"][0, j], scalars["return"][0, j] = self._acc, self._ret
            scalars["dense_return"][0, j] = self._dense_ret
            observation, r, terminated, truncated, _ = self._gym.step(a.numpy())
            # GymEnv reads the obs (float64) and reward; DoubleToFloat casts the obs to float32.
            self._obs = torch.from_numpy(np.asarray(observation)).to(torch.float32)
            # StepCounter: the step count, truncation at max_steps, done updated.
            self._steps += 1
            truncated = bool(truncated) or (max_steps is not None and self._steps >= max_steps)
            done = bool(terminated) or truncated
            # DelayedReward: accumulate, pay every `delay` steps and at the episode's end (float32).
            r = f32(r)
            acc, self._count = self._acc + r, self._count + 1
            pay = done or (delay is not None and self._count % delay == 0)
            paid, self._acc = (acc, zero) if pay else (zero, acc)
            # RewardSum over the delayed and the dense reward.
            self._ret, self._dense_ret = self._ret + paid, self._dense_ret + r
            nobs[j], reward[j], dense[j] = self._obs.numpy(), paid, r
            steps[1, j], counts[1, j], flags[1, :, j, 0] = self._steps, self._count, (done, bool(terminated), truncated)
            scalars["acc"][1, j], scalars["return"][1, j] = self._acc, self._ret
            scalars["dense_return"][1, j] = self._dense_ret
            if done:
                self._begin(self.env.reset())
            else:
                self._flags = (False, False, False)
        t = torch.from_numpy
        k = self._keys
        data = {"observation": t(obs), "action": t(action), "collector": {"traj_ids": t(traj)}}
        nxt = {"observation": t(nobs), "reward": t(reward), k["dense"]: t(dense)}
        for i, part in enumerate((data, nxt)):
            part.update({"step_count": t(steps[i]), k["count"]: t(counts[i])})
            part.update({name: t(flags[i, m]) for m, name in enumerate(("done", "terminated", "truncated"))})
            part.update({k[name]: t(values[i]) for name, values in scalars.items()})
        return TensorDict({**data, "next": nxt}, batch_size=[n])

    def update_policy_weights_(self) -> None:
        """Nothing to do: the policy is the trainer's own module (the Collector interface)."""

    def shutdown(self) -> None:
        """Nothing to release (the Collector interface); the env stays the caller's."""
