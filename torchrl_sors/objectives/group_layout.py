"""Checks that a ranking sample describes whole pairs (groups) of episodes, as
:class:`~torchrl_sors.PreferenceLoss` reads it: per-step episode ids, and the member and label of
each step's pair (group)."""

from __future__ import annotations

import math

import torch
from tensordict.utils import NestedKey

__all__ = ["check_group_layout"]


def check_group_layout(
    episode_id: torch.Tensor,
    num_episodes: int,
    member: torch.Tensor | None = None,
    step_label: torch.Tensor | None = None,
    *,
    group_size: int = 2,
    discount: float = 1.0,
    episode_key: NestedKey = "episode_id",
    member_key: NestedKey = "member_id",
    label_key: NestedKey = "pair_label",
    owner: str = "PreferenceLoss",
) -> None:
    """Refuses a sample whose ids, members or labels do not describe whole pairs (groups) of episodes.

    Every episode ``0..num_episodes-1`` has a step; with ``discount < 1`` each episode's steps are
    one contiguous block; ``member_id`` and ``pair_label`` are the same on every step of a pair
    (group). A few passes over the ids (per-episode min and max of each entry) and two device
    syncs, whatever the batch size; the error path finds what to name.

    Args:
        episode_id: ``[T]`` integer, the episode of each step; pair (group) ``g`` is episodes
            ``group_size * g .. group_size * g + group_size - 1``.
        num_episodes: the number of episodes; the ids must be exactly ``0..num_episodes-1``.
        member: ``[T]`` integer, the ensemble member of each step's pair (group), if any.
        step_label: ``[T]`` the label of each step's pair, if any.

    Keyword Args:
        group_size (int): episodes per pair (group). Defaults to 2.
        discount (float): below 1, each episode's steps must be one contiguous block. Defaults to 1.0.
        episode_key (NestedKey): the name of the episode ids, for the error messages. Defaults to "episode_id".
        member_key (NestedKey): the name of the members, for the error messages. Defaults to "member_id".
        label_key (NestedKey): the name of the labels, for the error messages. Defaults to "pair_label".
        owner (str): who checks, for the error messages. Defaults to "PreferenceLoss".

    Examples:
        >>> import torch
        >>> episode_id = torch.tensor([0, 0, 1, 2, 3, 3])
        >>> check_group_layout(episode_id, 4, step_label=torch.tensor([1.0, 1, 1, 0, 0, 0]))
        >>> check_group_layout(episode_id, 4, step_label=torch.tensor([1.0, 1, 0, 0, 0, 0]))  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: PreferenceLoss: 'pair_label' differs between the steps of pair(s) [0], ... pair 0 holds [0.0, 1.0].
        >>> check_group_layout(torch.tensor([0, 1, 0, 1]), 2, discount=0.99)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: PreferenceLoss: with discount=0.99, each episode's steps must be one contiguous block ...
    """
    k = group_size
    span = torch.stack(episode_id.aminmax()).tolist()
    if span[0] < 0:
        raise ValueError(f"{owner}: {episode_key!r} holds negative ids ({span[0]}); episodes are 0, 1, ...")
    if span[1] != num_episodes - 1:
        raise ValueError(
            f"{owner}: num_episodes={num_episodes}, but {episode_key!r} goes up to {span[1]}; "
            f"expected ids 0..{num_episodes - 1} (num_episodes=None reads the count from the ids)."
        )
    if member is not None and (
        member.is_floating_point() or member.dtype == torch.bool or member.numel() != episode_id.numel()
    ):
        raise TypeError(
            f"{owner}: {member_key!r} must be an integer tensor with one value per step "
            f"({episode_id.numel()}); got {member.dtype} with {member.numel()} values."
        )
    # per episode, the min and max of each entry (float32: exact for member ids and labels);
    # an episode without a step keeps the initial +inf
    entries = [(member_key, member)] if member is not None else []
    entries += [(label_key, step_label)] if step_label is not None else []
    low, high = [], []
    for _, values in entries:
        values = values.to(torch.float32)
        low.append(values.new_full((num_episodes,), math.inf).scatter_reduce_(0, episode_id, values, "amin"))
        high.append(values.new_full((num_episodes,), -math.inf).scatter_reduce_(0, episode_id, values, "amax"))
    missing = torch.isinf(low[-1]) if low else torch.bincount(episode_id, minlength=num_episodes) == 0
    flags = [missing.any(), (low[0] < 0).any() if member is not None else missing.new_zeros(())]
    for lo, hi in zip(low, high, strict=True):  # one value per pair (group): its min = its max
        flags.append((lo.view(-1, k).amin(-1) != hi.view(-1, k).amax(-1)).any())
    contiguous = discount != 1.0
    if contiguous:  # one block per episode: num_episodes - 1 changes of id
        flags.append(torch.count_nonzero(episode_id[1:] != episode_id[:-1]) != num_episodes - 1)
    flags = torch.stack(flags).tolist()
    if not any(flags):
        return
    unit = "pair" if k == 2 else "group"
    if flags[0]:
        missing = missing.nonzero().squeeze(-1).tolist()
        raise ValueError(
            f"{owner}: episode(s) {missing[:5]} of 0..{num_episodes - 1} have no step in "
            f"{episode_key!r}; every episode of each {unit} needs its steps (ids must not have gaps)."
        )
    if flags[1]:
        raise ValueError(f"{owner}: {member_key!r} holds negative ids ({int(member.min())}); members are 0, 1, ...")
    for (key, values), lo, hi, flag in zip(entries, low, high, flags[2:], strict=False):
        if flag:
            bad = (lo.view(-1, k).amin(-1) != hi.view(-1, k).amax(-1)).nonzero().squeeze(-1)
            g = int(bad[0])
            raise ValueError(
                f"{owner}: {key!r} differs between the steps of {unit}(s) {bad[:5].tolist()}, which "
                f"must share one value ({unit} g is episodes {k}g..{k}g+{k - 1}); {unit} {g} holds "
                f"{values[episode_id // k == g].unique().tolist()[:5]}."
            )
    starts = torch.cat([episode_id.new_ones(1, dtype=torch.bool), episode_id[1:] != episode_id[:-1]])
    split = (torch.bincount(episode_id[starts], minlength=num_episodes) > 1).nonzero().squeeze(-1).tolist()
    raise ValueError(
        f"{owner}: with discount={discount}, each episode's steps must be one contiguous "
        f"block in time order, but episode(s) {split[:5]} of {episode_key!r} are split into several "
        "blocks (interleaved with other episodes); group each episode's steps, in time order."
    )
