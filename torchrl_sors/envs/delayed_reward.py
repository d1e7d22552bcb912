"""The delayed-reward env transform of the SORS benchmarks (Memarian, Goo et al., IROS 2021, Sec. VI)."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, expand_as_right, unravel_key
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform
from torchrl.envs.transforms.utils import _get_reset

__all__ = ["DelayedReward"]


def _check_delay(delay: int | None) -> int | None:
    if delay is None:
        return None
    if isinstance(delay, bool) or not isinstance(delay, int) or delay < 1:
        raise ValueError(
            f"DelayedReward: delay={delay!r} is invalid; expected a positive integer "
            "(1 leaves the reward unchanged) or None (pay only at the episode's end)."
        )
    return delay


def _check_distinct(keys: dict[str, NestedKey]) -> None:
    """Refuses two of the transform's keys naming one entry (one would overwrite the other)."""
    seen: dict = {}
    for name, key in keys.items():
        flat = unravel_key(key)
        if flat in seen:
            other = seen[flat]
            hint = (
                "the delayed payments would overwrite the env's original per-step reward"
                if {name, other} == {"reward_key", "dense_reward_key"}
                else "one entry would overwrite the other"
            )
            raise ValueError(
                f"DelayedReward: {name}={key!r} equals {other}={keys[other]!r}: {hint}. "
                f"Give {name} a key of its own (reward_key, dense_reward_key, accumulator_key and "
                "count_key must be four different entries)."
            )
        seen[flat] = name


class DelayedReward(Transform):
    """Pays the sum of the env's per-step rewards every ``delay`` steps and at episode end.

    This is the "delayed MuJoCo" reward of the SORS paper (Sec. VI): the per-step rewards are
    accumulated and the sum is paid on every ``delay``-th step of an episode and on the episode's
    last step (terminated or truncated); every other step pays 0. The original per-step reward is
    kept, under ``dense_reward_key`` in the step's ``"next"`` tensordict, so evaluation and the
    ``sac_dense`` baseline can still read it. Over every complete episode the delayed rewards sum
    to the dense return.

    The running sum and the step count are kept in the tensordict (like
    :class:`~torchrl.envs.transforms.RewardSum`), so the transform is correct for batched envs
    (``SerialEnv``/``ParallelEnv``), partial resets and collector auto-resets.

    Where it goes in a ``Compose``: **after** every transform that can end an episode (for example
    ``StepCounter(max_steps=...)``), so that it sees the truncation and pays the last partial
    window. Gymnasium's own ``TimeLimit`` (``max_episode_steps``) runs inside the base env and is
    always visible. Do not cut episodes from outside the env with
    ``Collector(max_frames_per_traj=...)``: that appends a step counter *outside* all env
    transforms, the truncation is invisible here and the last partial window is never paid.
    Apply it once: a second ``DelayedReward`` (twice in a ``Compose``, or in a batched env's
    per-env transforms and again outside it) is refused when its specs are built, as are keys that
    collide (``dense_reward_key`` equal to ``reward_key`` would overwrite the env's reward).

    Args:
        delay (int or None): the payment period in steps. ``1`` leaves the reward unchanged;
            ``None`` pays only at the episode's end (episodic reward). Defaults to 20, the paper's.

    Keyword Args:
        reward_key (NestedKey): the env reward entry to delay. Defaults to ``"reward"``.
        dense_reward_key (NestedKey): where the original per-step reward is kept. It is registered
            in the reward spec, so a following ``RewardSum()`` also sums it
            (``episode_dense_reward``). Defaults to ``"dense_reward"``.
        accumulator_key (NestedKey): state entry with the not-yet-paid sum.
        count_key (NestedKey): state entry with the steps taken in the current episode.

    Examples:
        >>> import torch
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("Hopper-v5"), DelayedReward(5))
        >>> _ = env.set_seed(0)
        >>> td = env.rollout(12, break_when_any_done=False)
        >>> paid = td["next", "reward"].squeeze(-1) != 0
        >>> paid.nonzero().squeeze(-1).tolist()
        [4, 9]
        >>> torch.allclose(td["next", "reward"][:10].sum(), td["next", "dense_reward"][:10].sum())
        True
    """

    def __init__(
        self,
        delay: int | None = 20,
        *,
        reward_key: NestedKey = "reward",
        dense_reward_key: NestedKey = "dense_reward",
        accumulator_key: NestedKey = "delayed_reward_sum",
        count_key: NestedKey = "delayed_reward_steps",
    ):
        _check_distinct(
            {
                "reward_key": reward_key,
                "dense_reward_key": dense_reward_key,
                "accumulator_key": accumulator_key,
                "count_key": count_key,
            }
        )
        super().__init__(in_keys=[reward_key], out_keys=[reward_key])
        self.delay = _check_delay(delay)
        self.dense_reward_key = dense_reward_key
        self.accumulator_key = accumulator_key
        self.count_key = count_key

    # ---- specs -------------------------------------------------------------------------------
    def _reward_leaf(self):
        reward_spec = self.parent.full_reward_spec
        self._check_reward_key(reward_spec)
        return reward_spec[self.in_keys[0]]

    def _check_reward_key(self, reward_spec: Composite) -> None:
        keys = list(reward_spec.keys(True, True))
        if unravel_key(self.in_keys[0]) not in keys:
            raise KeyError(
                f"DelayedReward: reward_key={self.in_keys[0]!r} is not in the reward spec it receives; "
                f"its reward keys are {keys}. Pass one of them as reward_key."
            )

    def _refuse_present(self, spec: Composite, names: tuple[str, ...], where: str) -> None:
        """Refuses its output keys in the spec it receives: it would overwrite them (a second DelayedReward's)."""
        present = set(spec.keys(True, True))
        for name in names:
            key = getattr(self, name)
            if unravel_key(key) in present:
                raise ValueError(
                    f"DelayedReward: the {where} it receives already holds {name}={key!r}: the transform "
                    "is applied twice (twice in a Compose, or in a batched env's per-env transforms and "
                    "again outside it), or an earlier transform or the env writes that entry. Applied "
                    "again it would delay the delayed reward and overwrite the kept one; apply "
                    "DelayedReward once (or give it keys of its own)."
                )

    def _state_specs(self) -> dict:
        leaf = self._reward_leaf()
        return {
            self.accumulator_key: leaf.clone(),
            self.count_key: Unbounded(shape=leaf.shape, dtype=torch.int64, device=leaf.device),
        }

    def transform_reward_spec(self, reward_spec):
        self._check_reward_key(reward_spec)
        self._refuse_present(reward_spec, ("dense_reward_key",), "reward spec")
        reward_spec[self.dense_reward_key] = reward_spec[self.in_keys[0]].clone()
        return reward_spec

    def transform_observation_spec(self, observation_spec):
        # Registered as observations so that step_mdp carries ("next", k) -> k between steps.
        self._refuse_present(observation_spec, ("accumulator_key", "count_key"), "observation spec")
        for key, spec in self._state_specs().items():
            observation_spec[key] = spec
        return observation_spec

    def transform_input_spec(self, input_spec):
        # Also registered as state, so that a partial `_reset` receives the previous values.
        input_spec = input_spec.clone()
        state_spec = input_spec["full_state_spec"]
        if state_spec is None:
            state_spec = Composite(shape=input_spec.shape, device=input_spec.device)
        self._refuse_present(state_spec, ("accumulator_key", "count_key"), "state spec")
        for key, spec in self._state_specs().items():
            state_spec[key] = spec
        input_spec["full_state_spec"] = state_spec
        return input_spec

    # ---- env hooks ---------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase):
        acc = tensordict.get(self.accumulator_key, None) if tensordict is not None else None
        count = tensordict.get(self.count_key, None) if tensordict is not None else None
        if acc is None or count is None:
            acc = self._reward_leaf().zero()
            count = torch.zeros(acc.shape, dtype=torch.int64, device=acc.device)
        else:
            reset = _get_reset(self.parent.reset_keys[0], tensordict)
            keep = expand_as_right(~reset, acc)
            acc = torch.where(keep, acc, torch.zeros_like(acc))
            count = torch.where(keep, count, torch.zeros_like(count))
        tensordict_reset.set(self.accumulator_key, acc)
        tensordict_reset.set(self.count_key, count)
        return tensordict_reset

    def _reset_on_native_autoreset(self, tensordict, tensordict_reset):
        return self._reset(tensordict, tensordict_reset)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase):
        reward = next_tensordict.get(self.in_keys[0])
        acc = tensordict.get(self.accumulator_key) + reward
        count = tensordict.get(self.count_key) + 1
        pay = expand_as_right(next_tensordict.get("done"), reward).reshape(reward.shape)
        if self.delay is not None:
            pay = pay | (count % self.delay == 0)
        zero = torch.zeros_like(acc)
        next_tensordict.set(self.dense_reward_key, reward)
        next_tensordict.set(self.out_keys[0], torch.where(pay, acc, zero))
        next_tensordict.set(self.accumulator_key, torch.where(pay, zero, acc))
        next_tensordict.set(self.count_key, count)
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError(
            "DelayedReward is an env transform: it needs the episode's history, which a replay "
            "buffer batch does not have. Append it to the env (env.append_transform(...))."
        )

    def __repr__(self) -> str:
        return f"{type(self).__name__}(delay={self.delay}, dense_reward_key={self.dense_reward_key!r})"
