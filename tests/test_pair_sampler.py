import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer

import torchrl_sors.data.pair_sampler as pair_sampler_module
from torchrl_sors import TrajectoryPairSampler


def buffers(storage, **sampler_kwargs):
    sampler = TrajectoryPairSampler(**sampler_kwargs)
    sac_rb = TensorDictReplayBuffer(storage=storage, batch_size=100)
    pair_rb = TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=sampler.num_pairs)
    return sampler, sac_rb, pair_rb


def intact_episodes(storage) -> set[int]:
    """Ground truth by brute force: trajectories stored with every step from 0 to their done."""
    data = storage[: len(storage)]
    traj = data["collector", "traj_ids"]
    out = set()
    for t in traj.unique().tolist():
        rows = data[traj == t]
        steps = rows["step_count"].reshape(-1).sort().values
        if steps[0] == 0 and (steps == torch.arange(len(steps))).all() and rows["next", "done"].any():
            out.add(t)
    return out


def episodes_of(sample):
    ids = sample["episode_id"]
    return [sample[ids == e] for e in range(int(ids.max()) + 1)]


def check_whole_episode(ep):
    steps = ep["step_count"].reshape(-1)
    assert (steps == torch.arange(len(steps))).all(), "steps are whole and in time order"
    assert ep["next", "done"][-1].all() and not ep["next", "done"][:-1].any()
    assert (ep["collector", "traj_ids"] == ep["collector", "traj_ids"][0]).all()
    ret = ep["episode_return"]
    assert (ret == ret[0]).all()
    torch.testing.assert_close(ep["next", "reward"].sum(), ret[0], rtol=1e-5, atol=1e-4)
    # the delayed return is the dense return on a complete episode
    torch.testing.assert_close(ep["next", "dense_reward"].sum(), ret[0], rtol=1e-4, atol=1e-3)


@pytest.mark.parametrize("capacity", [10_000, 700])  # no overwrite / heavy circular overwrite
def test_only_complete_intact_episodes_with_interleaved_envs(hopper_batches, capacity):
    storage = LazyTensorStorage(capacity)
    sampler, sac_rb, pair_rb = buffers(storage, num_pairs=8)
    assert pair_rb._storage is sac_rb._storage  # one storage: every step held once
    for batch in hopper_batches:  # 3 envs interleave their steps in every write
        sac_rb.extend(batch)
        truth = intact_episodes(storage)
        assert sampler.num_episodes == len(truth)
        if sampler.ready:
            sample = pair_rb.sample()
            assert set(sample["collector", "traj_ids"].unique().tolist()) <= truth
    assert sampler.num_episodes > 10
    for ep in episodes_of(pair_rb.sample()):
        check_whole_episode(ep)


def test_sample_layout_no_padding_and_labels(hopper_batches):
    storage = LazyTensorStorage(10_000)
    sampler, sac_rb, pair_rb = buffers(storage, num_pairs=5, num_members=4)
    for batch in hopper_batches:
        sac_rb.extend(batch)
    sample = pair_rb.sample()
    episodes = episodes_of(sample)
    assert len(episodes) == 2 * 5 * 4
    assert sample.numel() == sum(ep.numel() for ep in episodes)  # only real steps
    assert (sample["episode_id"].diff() >= 0).all()  # episodes are contiguous blocks
    for e, ep in enumerate(episodes):
        check_whole_episode(ep)
        assert (ep["member_id"] == e // 10).all()
    for i in range(0, len(episodes), 2):
        first, second = episodes[i], episodes[i + 1]
        r1, r2 = first["episode_return"][0], second["episode_return"][0]
        assert first["collector", "traj_ids"][0] != second["collector", "traj_ids"][0], "distinct episodes"
        expected = 1.0 if r1 > r2 else 0.0 if r1 < r2 else 0.5
        assert (first["pair_label"] == expected).all() and (second["pair_label"] == expected).all()
    _, sac_rb, shared_rb = buffers(LazyTensorStorage(10_000), num_pairs=5)
    for batch in hopper_batches[:10]:
        sac_rb.extend(batch)
    assert "member_id" not in shared_rb.sample()  # one set of pairs shared by all members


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


def test_ties_get_half_label_and_discount():
    storage = LazyTensorStorage(100)
    sampler, rb, pair_rb = buffers(storage, num_pairs=4)
    rb.extend(_episodes([3, 3], [2.0, 2.0]))
    sample = pair_rb.sample()
    assert (sample["pair_label"] == 0.5).all()

    storage = LazyTensorStorage(100)
    sampler, rb, pair_rb = buffers(storage, num_pairs=4, discount=0.5)
    rb.extend(_episodes([3, 1], [4.0, 1.5]))  # discounted: 4 * 0.25 = 1.0 < 1.5
    sample = pair_rb.sample()
    returns = sorted(set(sample["episode_return"].tolist()))
    assert returns == [1.0, 1.5]
    longer_first = sample["episode_id"][sample["episode_return"] == 1.0] % 2 == 0
    labels = sample["pair_label"][sample["episode_return"] == 1.0]
    assert (labels[longer_first] == 0.0).all() and (labels[~longer_first] == 1.0).all()


def test_pairs_are_uniform_over_distinct_episodes():
    storage = LazyTensorStorage(1000)
    sampler, rb, pair_rb = buffers(storage, num_pairs=50)
    rb.extend(_episodes([2, 3, 4, 5, 6], [1.0, 2.0, 3.0, 4.0, 5.0]))
    torch.manual_seed(0)
    counts = torch.zeros(5)
    for _ in range(200):
        sample = pair_rb.sample()
        firsts = sample[sample.get("episode_id").diff(prepend=torch.tensor([-1])) != 0]
        traj = firsts["collector", "traj_ids"].view(-1, 2)
        assert (traj[:, 0] != traj[:, 1]).all()
        counts += torch.bincount(traj.reshape(-1), minlength=5)
    share = counts / counts.sum()
    assert (share - 0.2).abs().max() < 0.02, share


def test_partial_overwrite_and_open_episodes_never_sampled():
    storage = LazyTensorStorage(10)
    sampler, rb, pair_rb = buffers(storage, num_pairs=20)
    rb.extend(_episodes([4, 4], [1.0, 2.0]))  # episodes 0 and 1 use slots 0..7
    assert sampler.num_episodes == 2
    rb.extend(_episodes([3], [5.0], first_traj=2)[:2])  # episode 2 opens, not done: slots 8, 9
    assert sampler.num_episodes == 2
    rb.extend(_episodes([3], [5.0], first_traj=2)[2:])  # its end overwrites slot 0 of episode 0
    assert sampler.num_episodes == 2  # episode 0 is gone, episode 2 complete
    sample = pair_rb.sample()
    assert set(sample["collector", "traj_ids"].tolist()) == {1, 2}
    rb.extend(_episodes([6], [1.0], first_traj=3)[:5])  # overwrites 1..5: episode 1 loses steps
    assert not sampler.ready
    with pytest.raises(RuntimeError, match="at least 2"):
        pair_rb.sample()
    # an episode longer than the storage overwrites itself and is never complete
    rb.extend(_episodes([6], [1.0], first_traj=3)[5:])
    rb.extend(_episodes([12], [1.0], first_traj=4))
    assert sampler.num_episodes == 0


def test_bookkeeping_reads_only_written_rows(hopper_batches, monkeypatch):
    rows_read = []
    original = pair_sampler_module._read

    def counting_read(storage, index, keys):
        rows_read.append(index.numel())
        return original(storage, index, keys)

    monkeypatch.setattr(pair_sampler_module, "_read", counting_read)
    storage = LazyTensorStorage(700)
    sampler, sac_rb, pair_rb = buffers(storage, num_pairs=10)
    for batch in hopper_batches:
        sac_rb.extend(batch)
        for _ in range(3):
            pair_rb.sample()
    assert sum(rows_read) == sum(batch.numel() for batch in hopper_batches)


def test_memmap_storage_and_state_roundtrip(hopper_batches, tmp_path):
    storage = LazyMemmapStorage(2000, scratch_dir=tmp_path / "mm")
    sampler, sac_rb, pair_rb = buffers(storage, num_pairs=6, num_members=2)
    for batch in hopper_batches:
        sac_rb.extend(batch)
    for ep in episodes_of(pair_rb.sample()):
        check_whole_episode(ep)

    sac_rb.dumps(tmp_path / "rb")
    sampler.dumps(tmp_path / "pairs")
    storage2 = LazyMemmapStorage(2000, scratch_dir=tmp_path / "mm2")
    sampler2, sac_rb2, pair_rb2 = buffers(storage2, num_pairs=6, num_members=2)
    sac_rb2.loads(tmp_path / "rb")
    sampler2.loads(tmp_path / "pairs")
    assert sampler2.num_episodes == sampler.num_episodes
    torch.manual_seed(3)
    a = pair_rb.sample()
    torch.manual_seed(3)
    b = pair_rb2.sample()
    assert (a["index"] == b["index"]).all()
    # bookkeeping goes on after a reload: the open episodes are finished by later writes
    more = list(hopper_batches)[:5]
    for batch in more:
        sac_rb.extend(batch)
        sac_rb2.extend(batch)
    assert sampler2.num_episodes == sampler.num_episodes


def test_bad_arguments_and_input():
    for bad in (0, -1, 2.5, True):
        with pytest.raises(ValueError, match="num_pairs"):
            TrajectoryPairSampler(num_pairs=bad)
    with pytest.raises(ValueError, match="num_members"):
        TrajectoryPairSampler(num_members=0)
    with pytest.raises(ValueError, match="discount"):
        TrajectoryPairSampler(discount=1.5)
    storage = LazyTensorStorage(100)
    sampler = TrajectoryPairSampler(num_pairs=3)
    rb = TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=4)
    rb.extend(_episodes([2, 2], [1.0, 0.0]))
    with pytest.raises(ValueError, match="batch_size=4"):
        rb.sample()
    with pytest.raises(KeyError, match="traj_ids"):
        TensorDictReplayBuffer(storage=LazyTensorStorage(10), sampler=TrajectoryPairSampler(), batch_size=10).extend(
            TensorDict(observation=torch.zeros(3, 1), batch_size=[3])
        )
    reused = _episodes([2, 2], [1.0, 0.0])
    reused["collector", "traj_ids"] = torch.full((4,), 7)  # two episodes under one id in one write
    with pytest.raises(ValueError, match="trajectory id 7"):
        rb.extend(reused)
    fresh = TensorDictReplayBuffer(storage=LazyTensorStorage(10), sampler=TrajectoryPairSampler(), batch_size=10)
    with pytest.raises(ValueError, match="reshape"):  # a [B, T] batch would be stored as B items
        fresh.extend(_episodes([2, 2], [1.0, 0.0]).reshape(2, 2))


# ---- issue 10: saving, threads, reused trajectory ids, devices, the generator ---------------------


def _table(sampler):
    """Every internal tensor of the episode table, cloned."""
    names = ("_ep_uid", "_ep_len", "_ep_offset", "_ep_return", "_ep_alive", "_flat", "_slot_uid")
    return {name: getattr(sampler, name).clone() for name in names}, (sampler._n, sampler._flat_end)


def test_state_dict_does_not_change_the_sampler(hopper_batches):
    """Saving ran `_compact()` and rewrote the table a background draw may be reading (issue 10.1)."""
    storage = LazyTensorStorage(700)  # episodes die to the circular overwrite
    sampler, sac_rb, pair_rb = buffers(storage, num_pairs=8)
    for batch in hopper_batches:
        sac_rb.extend(batch)
    assert not sampler._ep_alive[: sampler._n].all(), "dead episodes in the table, so a compaction would move rows"
    before = _table(sampler)
    torch.manual_seed(0)
    expected = pair_rb.sample()["index"]
    state = sampler.state_dict()
    after = _table(sampler)
    for name, value in before[0].items():
        assert torch.equal(value, after[0][name]), name
    assert before[1] == after[1]
    torch.manual_seed(0)
    assert torch.equal(pair_rb.sample()["index"], expected)
    restored = TrajectoryPairSampler(num_pairs=8)
    restored.load_state_dict(state)
    assert restored.num_episodes == sampler.num_episodes


def test_pairs_drawn_on_a_thread_beside_writes_are_whole_episodes(hopper_batches):
    """A thread drawing pairs while the main thread writes (and saves) never sees a torn episode."""
    import threading

    storage = LazyTensorStorage(600)
    sampler, sac_rb, pair_rb = buffers(storage, num_pairs=6)
    sampler.share_lock(sac_rb)  # the writer takes the sampler's lock in extend
    for batch in hopper_batches[:10]:
        sac_rb.extend(batch)
    stop, failures, draws = threading.Event(), [], [0]

    def draw():
        try:
            while not stop.is_set():
                sample = sampler.sample_pairs(storage, keys=["step_count", ("next", "done"), ("collector", "traj_ids")])
                for ep in episodes_of(sample):
                    steps = ep["step_count"].reshape(-1)
                    assert (steps == torch.arange(len(steps))).all()
                    assert ep["next", "done"][-1].all() and not ep["next", "done"][:-1].any()
                    assert (ep["collector", "traj_ids"] == ep["collector", "traj_ids"][0]).all()
                draws[0] += 1
        except Exception as err:  # reported in the main thread
            failures.append(err)

    thread = threading.Thread(target=draw)
    thread.start()
    try:
        for _ in range(4):
            for batch in hopper_batches:
                sac_rb.extend(batch)
                sampler.state_dict()
    finally:
        stop.set()
        thread.join()
    assert not failures, failures[0]
    assert draws[0] > 0


def test_share_lock_and_generator_are_checked():
    sampler = TrajectoryPairSampler()
    with pytest.raises(TypeError, match="not a TorchRL ReplayBuffer"):
        sampler.share_lock(object())
    with pytest.raises(TypeError, match="generator=3"):
        TrajectoryPairSampler(generator=3)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10))
    sampler.share_lock(rb)
    assert rb._replay_lock is sampler.lock


def _only_whole_episodes(sampler, storage):
    index, episode_id, returns = sampler.latest_episodes(10**9)
    data = storage[index]
    for e in range(int(episode_id.max()) + 1 if episode_id.numel() else 0):
        ep = data[episode_id == e]
        steps = ep["step_count"].reshape(-1)
        assert (steps == torch.arange(len(steps))).all(), f"episode {e} is stitched: step counts {steps.tolist()}"
        assert not ep["next", "done"][:-1].any()
        torch.testing.assert_close(ep["next", "reward"].sum().double(), returns[e].double(), rtol=1e-5, atol=1e-4)
    return int(episode_id.max()) + 1 if episode_id.numel() else 0


def test_a_rebuilt_collector_never_joins_a_stale_open_episode():
    """Trajectory ids restart at 0 with a new collector; the open episode under id 0 must not be
    continued by the new collector's first episode (issue 10.3)."""
    from torchrl.collectors import Collector

    from tests.conftest import make_hopper

    storage = LazyTensorStorage(10_000)
    sampler, sac_rb, pair_rb = buffers(storage, num_pairs=4)
    env = make_hopper()
    env.set_seed(0)
    torch.manual_seed(0)
    for frames in (95, 300):  # the first collector stops mid-episode
        collector = Collector(env, None, frames_per_batch=frames if frames < 100 else 50, total_frames=frames)
        for batch in collector:
            sac_rb.extend(batch.reshape(-1))
        collector.shutdown()
    traj = storage[: len(storage)]["collector", "traj_ids"]
    assert traj[0] == 0 and (traj[95:] == 0).any(), "the second collector reused trajectory id 0"
    assert _only_whole_episodes(sampler, storage) == sampler.num_episodes > 2


def test_without_a_start_entry_drop_open_episodes_is_the_documented_call():
    storage = LazyTensorStorage(100)
    sampler, rb, pair_rb = buffers(storage, num_pairs=2)
    rb.extend(_episodes([2, 4], [1.0, 2.0])[:4])  # episode 0 whole, episode 1 open after 2 steps
    sampler.drop_open_episodes()  # the collector was replaced: ids restart
    rb.extend(_episodes([3], [5.0], first_traj=1))  # a new episode under id 1
    assert sampler.num_episodes == 2
    sample = pair_rb.sample()
    assert sorted(set(sample["episode_return"].tolist())) == [1.0, 5.0]
    assert sample.numel() == 2 * (2 + 3)  # no stitched 2 + 3 step episode


def test_a_start_in_the_middle_of_a_trajectory_in_one_write_is_refused():
    storage = LazyTensorStorage(100)
    sampler, rb, _ = buffers(storage, num_pairs=2)
    steps = _episodes([4], [1.0])
    steps["step_count"] = torch.tensor([0, 1, 0, 1])[:, None]
    with pytest.raises(ValueError, match="trajectory id 0 starts a new episode"):
        rb.extend(steps)


def test_an_episode_whose_start_was_not_seen_is_never_complete():
    storage = LazyTensorStorage(100)
    sampler, rb, _ = buffers(storage, num_pairs=2)
    steps = _episodes([3, 3], [1.0, 2.0])
    steps["step_count"] = torch.tensor([0, 1, 2, 4, 5, 6])[:, None]  # episode 1 is joined mid-way
    rb.extend(steps)
    assert sampler.num_episodes == 1


def test_bookkeeping_stays_on_the_cpu_and_takes_any_index_type():
    """The write index lives on the storage's device; the bookkeeping on the CPU (issue 10.4; the
    CUDA case itself is in test_cuda_storage_keeps_bookkeeping_on_the_cpu)."""
    storage = LazyTensorStorage(100)
    sampler = TrajectoryPairSampler(num_pairs=2)
    TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=2)
    import numpy as np

    steps = _episodes([3, 3], [1.0, 2.0])
    storage.set(range(3), steps[:3])  # a writer then calls mark_update with its index
    sampler.mark_update(np.arange(0, 3), storage=storage)
    storage.set(range(3, 6), steps[3:])
    sampler.mark_update(torch.arange(3, 6, dtype=torch.int32), storage=storage)
    assert sampler._slot_uid.device.type == "cpu" and sampler._flat.device.type == "cpu"
    index, info = sampler.sample(storage, 2)
    assert index.device.type == "cpu" and all(v.device == storage.device for v in info.values())
    sampler.load_state_dict({k: v for k, v in sampler.state_dict().items()})
    assert sampler._slot_uid.device.type == "cpu"


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_storage_keeps_bookkeeping_on_the_cpu(hopper_batches):
    storage = LazyTensorStorage(700, device="cuda")
    sampler, sac_rb, pair_rb = buffers(storage, num_pairs=4, num_members=2)
    for batch in hopper_batches:
        sac_rb.extend(batch.to("cuda"))
    assert sampler._slot_uid.device.type == "cpu" and sampler.num_episodes > 2
    for sample in (pair_rb.sample(), sampler.sample_pairs(storage, keys=["observation"])):
        assert sample.device.type == "cuda" and sample["episode_id"].device.type == "cuda"
    index, episode_id, _ = sampler.latest_episodes(5)
    assert storage[index].device.type == "cuda"
    restored = TrajectoryPairSampler(num_pairs=4, num_members=2)
    restored.load_state_dict(
        {k: v.cuda() if isinstance(v, torch.Tensor) else v for k, v in sampler.state_dict().items()}
    )
    assert restored._flat.device.type == "cpu"


def test_generator_is_public_and_kept_in_the_state(hopper_batches):
    storage = LazyTensorStorage(10_000)
    sampler, sac_rb, pair_rb = buffers(storage, num_pairs=4, generator=torch.Generator().manual_seed(5))
    for batch in hopper_batches[:20]:
        sac_rb.extend(batch)
    pair_rb.sample()
    state = sampler.state_dict()
    assert "generator" in state
    expected = pair_rb.sample()["index"]
    restored, _, restored_rb = buffers(storage, num_pairs=4)  # no generator of its own: one is made
    restored.load_state_dict(state)
    assert isinstance(restored.generator, torch.Generator)
    torch.manual_seed(123)  # the global generator is not used
    assert torch.equal(restored_rb.sample()["index"], expected)


# ---- issue 19: refused writes change nothing, batched-env collectors, discounted returns, NaN rewards -----


def _counted(steps, counts):
    """`steps` with a StepCounter-like "step_count" entry."""
    steps["step_count"] = torch.tensor(counts)[:, None]
    return steps


def _trajectory(traj_id, counts, *, done_last=False, reward=1.0):
    """Steps `counts` of one trajectory; done on the last one if `done_last`."""
    n = len(counts)
    done = torch.zeros(n, 1, dtype=torch.bool)
    done[-1] = done_last
    return TensorDict(
        {
            "observation": torch.zeros(n, 1),
            "step_count": torch.tensor(counts)[:, None],
            "collector": {"traj_ids": torch.full((n,), traj_id)},
            "next": {"reward": torch.full((n, 1), reward), "done": done},
        },
        batch_size=[n],
    )


def test_issue19_item7_guarded_refusals_write_nothing_and_later_writes_work():
    from torchrl_sors.data.episode_index import FlatSteps

    storage = LazyTensorStorage(100)
    sac_rb = TensorDictReplayBuffer(storage=storage, batch_size=4, transform=FlatSteps())
    sampler = TrajectoryPairSampler(num_pairs=2)
    pair_rb = TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=2)
    with pytest.raises(KeyError, match=r"lacks \('collector', 'traj_ids'\).*Entries present"):
        sac_rb.extend(TensorDict(observation=torch.zeros(3, 1), batch_size=[3]))
    reused = _counted(_episodes([2, 2], [1.0, 0.0]), [0, 1, 0, 1])
    reused["collector", "traj_ids"] = torch.full((4,), 7)  # two episodes under one id
    with pytest.raises(ValueError, match="trajectory id 7 starts a new episode"):
        sac_rb.extend(reused)
    assert len(storage) == 0 and not storage.initialized, "a refused write stores nothing"
    # a [num_envs, T] rollout is written flat, env after env, each env's episodes kept apart
    rollout = torch.stack([_counted(_episodes([3], [2.0]), [0, 1, 2]), _counted(_episodes([3], [5.0], 1), [0, 1, 2])])
    sac_rb.extend(rollout)
    assert storage[:6].batch_size == torch.Size([6]) and sampler.num_episodes == 2
    assert storage[:6]["collector", "traj_ids"].tolist() == [0, 0, 0, 1, 1, 1]
    assert sorted(set(pair_rb.sample()["episode_return"].tolist())) == [2.0, 5.0]
    sac_rb.extend(_counted(_episodes([2], [1.0], 2), [0, 1]))  # and flat writes go on as before
    assert sampler.num_episodes == 3 and len(storage) == 8


def test_issue19_item7_unguarded_non_flat_write_error_names_the_fix():
    storage = LazyTensorStorage(10)
    sac_rb = TensorDictReplayBuffer(storage=storage)
    TensorDictReplayBuffer(storage=storage, sampler=TrajectoryPairSampler(), batch_size=10)
    with pytest.raises(ValueError, match=r"can\s+no longer take flat steps.*FlatSteps\(\).*reshape\(-1\)") as err:
        sac_rb.extend(_episodes([2, 2], [1.0, 0.0]).reshape(2, 2))
    assert "2 items of [2] steps" in str(err.value)


@pytest.mark.parametrize("guarded", [False, True])
def test_issue19_item7_a_refused_write_never_stitches_an_episode(guarded):
    """Trajectory 5 loses steps 2-3 to a refused write; its steps 4-5 must not complete it."""
    storage = LazyTensorStorage(100)
    if guarded:  # refused before the write
        from torchrl_sors.data.episode_index import FlatSteps

        sac_rb = TensorDictReplayBuffer(storage=storage, transform=FlatSteps())
    else:  # refused by the sampler, after TorchRL stored it
        sac_rb = TensorDictReplayBuffer(storage=storage)
    sampler = TrajectoryPairSampler(num_pairs=4)
    pair_rb = TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=4)
    whole = torch.cat([_trajectory(0, [0, 1, 2], done_last=True), _trajectory(1, [0, 1], done_last=True)])
    sac_rb.extend(torch.cat([whole, _trajectory(5, [0, 1])]))
    bad = torch.cat([_trajectory(3, [0, 1], done_last=True), _trajectory(3, [0]), _trajectory(5, [2, 3])])
    with pytest.raises(ValueError, match="trajectory id 3"):  # id 3 sorts before 5: base tracked neither
        sac_rb.extend(bad)
    sac_rb.extend(_trajectory(5, [4, 5], done_last=True))
    assert _only_whole_episodes(sampler, storage) == sampler.num_episodes == 2
    assert set(pair_rb.sample()["collector", "traj_ids"].tolist()) == {0, 1}


def _batched_hopper():
    from torchrl.envs import Compose, DoubleToFloat, RewardSum, SerialEnv, TransformedEnv

    from tests.conftest import _hopper_with_counter
    from torchrl_sors import DelayedReward

    env = TransformedEnv(
        SerialEnv(2, lambda: _hopper_with_counter(None)), Compose(DoubleToFloat(), DelayedReward(20), RewardSum())
    )
    env.set_seed(0)
    return env


def test_issue19_item7_collector_with_replay_buffer_and_a_batched_env():
    """TorchRL's Collector(..., replay_buffer=rb) extends rb with [num_envs, T] rollouts."""
    from torchrl.collectors import Collector

    from torchrl_sors.data.episode_index import FlatSteps

    torch.manual_seed(0)
    storage = LazyTensorStorage(10_000)
    sac_rb = TensorDictReplayBuffer(storage=storage, batch_size=100, transform=FlatSteps())
    sampler = TrajectoryPairSampler(num_pairs=6)
    pair_rb = TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=6)
    collector = Collector(_batched_hopper(), None, frames_per_batch=60, total_frames=900, replay_buffer=sac_rb)
    try:
        for _ in collector:
            pass
    finally:
        collector.shutdown()
    assert len(storage) == 900 and storage[:900].batch_size == torch.Size([900])
    truth = intact_episodes(storage)
    assert sampler.num_episodes == len(truth) > 10
    sample = pair_rb.sample()
    assert set(sample["collector", "traj_ids"].unique().tolist()) <= truth
    for ep in episodes_of(sample):
        check_whole_episode(ep)  # each episode: one env's steps, in time order, whole

    plain = TensorDictReplayBuffer(storage=LazyTensorStorage(1000))
    _ = TensorDictReplayBuffer(storage=plain.storage, sampler=TrajectoryPairSampler(), batch_size=10)
    collector = Collector(_batched_hopper(), None, frames_per_batch=60, total_frames=60, replay_buffer=plain)
    try:
        with pytest.raises(ValueError, match=r"FlatSteps\(\).*Collector\(batched_env"):
            for _ in collector:
                pass
    finally:
        collector.shutdown()


def test_issue19_item7_a_pair_buffer_over_a_written_storage_is_refused():
    storage = LazyTensorStorage(100)
    sac_rb = TensorDictReplayBuffer(storage=storage)
    sac_rb.extend(_episodes([2, 3], [1.0, 2.0]))
    sampler = TrajectoryPairSampler(num_pairs=2)
    pair_rb = TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=2)
    with pytest.raises(RuntimeError, match="already held 5 rows.*build its buffer before the first write"):
        pair_rb.sample()
    with pytest.raises(RuntimeError, match="already held 5 rows"):
        sac_rb.extend(_episodes([2], [1.0], first_traj=2))
    # restoring a state saved with the storage's is the way to index an already written storage
    state = sampler.state_dict()
    with pytest.raises(RuntimeError, match="already held 7 rows"):  # the SAC buffer's write is stored
        sac_rb.extend(_episodes([2], [1.0], first_traj=3))  # still refused: nothing indexed
    fresh_storage = LazyTensorStorage(100)
    early = TrajectoryPairSampler(num_pairs=2)
    TensorDictReplayBuffer(storage=fresh_storage, sampler=early, batch_size=2)
    TensorDictReplayBuffer(storage=fresh_storage).extend(_episodes([2, 3], [1.0, 2.0]))
    late = TrajectoryPairSampler(num_pairs=2)
    late_rb = TensorDictReplayBuffer(storage=fresh_storage, sampler=late, batch_size=2)
    late.load_state_dict(early.state_dict())
    assert late_rb.sample().numel() == 2 * (2 + 3) and state["slot_uid"] is None


def test_issue19_item16_discounted_return_of_an_episode_split_over_extends():
    """The discount goes on across writes: sum_t gamma**t r_t over the whole episode."""
    import numpy as np

    gamma = 0.9
    rewards = np.array([0.5, -1.0, 2.0, 0.0, 3.0, 1.5, 4.0])  # episode A, written in 3 parts
    storage = LazyTensorStorage(100)
    sampler, rb, pair_rb = buffers(storage, num_pairs=8, discount=gamma)
    a = _trajectory(0, list(range(7)), done_last=True)
    a["next", "reward"] = torch.tensor(rewards, dtype=torch.float32)[:, None]
    expected_a = float(np.sum(rewards * gamma ** np.arange(7)))
    parts = (rewards[:2], rewards[2:5], rewards[5:])  # what a discount restarting at each write would give
    restarted_a = float(sum(np.sum(part * gamma ** np.arange(len(part))) for part in parts))
    b_return = (expected_a + restarted_a) / 2  # B (one step) lies between the right and the restarted A
    assert expected_a < b_return < restarted_a
    rb.extend(a[:2])
    rb.extend(torch.cat([a[2:5], _trajectory(1, [0], done_last=True, reward=b_return)]))
    rb.extend(a[5:])
    stored = sampler.complete_episodes()
    np.testing.assert_allclose(stored.returns.numpy(), [b_return, expected_a], rtol=1e-6)
    sample = pair_rb.sample()
    first = sample["episode_id"] % 2 == 0
    a_steps = sample["collector", "traj_ids"] == 0
    np.testing.assert_allclose(sample["episode_return"][a_steps].numpy(), expected_a, rtol=1e-6)
    # B is preferred to A in every pair: label 0 where A comes first, 1 where B does
    assert (sample["pair_label"][first & a_steps] == 0.0).all()
    assert (sample["pair_label"][first & ~a_steps] == 1.0).all()


def test_issue19_item6_nan_env_reward_is_refused_naming_the_episode():
    storage = LazyTensorStorage(100)
    sampler, rb, pair_rb = buffers(storage, num_pairs=4)
    steps = _episodes([3, 4, 2], [1.0, 2.0, 3.0])
    steps["next", "reward"][4] = float("nan")  # step 1 of the second episode (trajectory id 1)
    rb.extend(steps)
    with pytest.raises(ValueError, match=r"trajectory id 1, 4 steps.*not finite at step\(s\) \[1\]"):
        pair_rb.sample()


# ---- issue 35, item 9: episodes from the done flags when the storage holds no trajectory ids -----


def _readme_env(start=True):
    from torchrl.envs import Compose, DoubleToFloat, GymEnv, RewardSum, StepCounter, TransformedEnv

    from torchrl_sors import DelayedReward

    first = [StepCounter()] if start else []
    env = TransformedEnv(GymEnv("Hopper-v5"), Compose(*first, DoubleToFloat(), DelayedReward(20), RewardSum()))
    env.set_seed(0)
    return env


def _episode_table(sampler):
    """(lengths, returns, storage rows of every step) of the sampler's complete episodes."""
    stored = sampler.complete_episodes()
    rows, episode_id = sampler.episode_steps(torch.arange(stored.lengths.numel()))
    return stored.lengths, stored.returns, rows, episode_id


def test_issue35_the_readme_composition_filled_with_env_rollout():
    """The README's snippet, literally, but filled with env.rollout(...) instead of a collector: the
    storage holds no ("collector", "traj_ids"), so episodes are read from the done flags."""
    from torchrl_sors import RewardEnsemble, RewardRelabel

    torch.manual_seed(0)
    env = _readme_env()
    storage = LazyTensorStorage(1_000_000)  # one storage: every step held once
    sac_rb = TensorDictReplayBuffer(storage=storage, batch_size=100)
    pairs = TrajectoryPairSampler(num_pairs=10, num_members=4)
    pair_rb = TensorDictReplayBuffer(storage=storage, sampler=pairs, batch_size=pairs.num_pairs)
    reward_network = RewardEnsemble.from_env(env)
    sac_rb.append_transform(RewardRelabel(reward_network))  # fresh relabelling at sample time
    # random-policy rollouts end at done; a 5-step one ends open, and the next rollout resets
    rollouts = [env.rollout(1000), env.rollout(1000), env.rollout(5), env.rollout(1000), env.rollout(1000)]
    rollouts += [torch.cat([env.rollout(5), env.rollout(1000)])]  # and in one write
    for rollout in rollouts:
        sac_rb.extend(rollout)
    assert ("collector", "traj_ids") not in storage[:1].keys(True, True)
    assert [e.length for e in pairs._open.values()] == [5], "the 5-step run a start closed, until the next write"
    sac_rb.extend(env.rollout(3))  # open
    assert [e.length for e in pairs._open.values()] == [3], "only the stream's last episode is kept open"
    complete = [r for r in rollouts[:5] if r["next", "done"][-1].all()] + [rollouts[5][5:]]
    assert len(complete) == 5 and not rollouts[2]["next", "done"].any()
    assert pairs.num_episodes == 5
    lengths, returns, _, _ = _episode_table(pairs)
    assert lengths.tolist() == [len(r) for r in complete]
    expected = torch.tensor([float(r["next", "reward"].double().sum()) for r in complete], dtype=torch.float64)
    torch.testing.assert_close(returns, expected, rtol=1e-12, atol=1e-9)
    sample = pair_rb.sample()
    assert sample.numel() > 0 and sample["member_id"].max() == 3
    for ep in episodes_of(sample):
        steps = ep["step_count"].reshape(-1)
        assert (steps == torch.arange(len(steps))).all(), "whole episodes, in time order, from their first step"
        assert ep["next", "done"][-1].all() and not ep["next", "done"][:-1].any()
        torch.testing.assert_close(ep["next", "reward"].sum(), ep["episode_return"][0], rtol=1e-5, atol=1e-4)
        torch.testing.assert_close(ep["next", "dense_reward"].sum(), ep["episode_return"][0], rtol=1e-4, atol=1e-3)
    batch = sac_rb.sample()
    assert batch["next", "learned_reward"].shape == (100, 1)


@pytest.mark.parametrize("capacity", [10_000, 700])  # no overwrite / heavy circular overwrite
def test_issue35_done_flags_give_the_trajectory_ids_episodes_on_collector_data(capacity):
    """One env's collector batches, stored with and without their trajectory ids: the same
    episodes (lengths, returns, storage rows), through episodes that straddle writes, truncations
    and the circular overwrite; and the same pairs drawn."""
    from tests.conftest import collect

    with_ids = TrajectoryPairSampler(num_pairs=6, generator=torch.Generator().manual_seed(1))
    from_done = TrajectoryPairSampler(num_pairs=6, generator=torch.Generator().manual_seed(1))
    writes = []
    for sampler in (with_ids, from_done):
        storage = LazyTensorStorage(capacity)
        writes.append(TensorDictReplayBuffer(storage=storage))
        TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=6)
    batches = list(collect(1, 3000, frames_per_batch=50, max_steps=70))
    checked = 0
    for batch in batches:
        writes[0].extend(batch)
        writes[1].extend(batch.exclude(("collector", "traj_ids")))
        a, b = _episode_table(with_ids), _episode_table(from_done)
        for x, y in zip(a, b):
            assert torch.equal(x, y)
        checked += a[0].numel()
    assert from_done.num_episodes > 10 and checked > 300
    assert from_done._open.keys() <= {from_done._stream_id}, "at most the stream's open episode"
    for _ in range(3):
        a, b = with_ids.sample(writes[0].storage, 6), from_done.sample(writes[1].storage, 6)
        assert torch.equal(a[0], b[0]) and all(torch.equal(a[1][k], b[1][k]) for k in a[1])


def test_issue35_done_flags_need_an_episode_start_entry():
    """Without trajectory ids and without a start entry, a rollout that ends open (no done) would be
    stitched to the next one: refused, naming the fixes; start_key=None opts in to plain done runs."""
    env = _readme_env(start=False)
    storage = LazyTensorStorage(100)
    sac_rb = TensorDictReplayBuffer(storage=storage)
    TensorDictReplayBuffer(storage=storage, sampler=TrajectoryPairSampler(), batch_size=10)
    with pytest.raises(ValueError, match=r"no \('collector', 'traj_ids'\).*'step_count'.*StepCounter.*Collector"):
        sac_rb.extend(env.rollout(5))
    storage = LazyTensorStorage(100)
    sac_rb = TensorDictReplayBuffer(storage=storage)
    runs = TrajectoryPairSampler(num_pairs=2, start_key=None)
    TensorDictReplayBuffer(storage=storage, sampler=runs, batch_size=2)
    steps = _episodes([2, 3, 4], [1.0, 2.0, 3.0]).exclude(("collector", "traj_ids"))
    sac_rb.extend(steps[:7])  # two episodes, then two steps of the third (open)
    sac_rb.extend(steps[7:])  # it goes on in the next write
    assert runs.complete_episodes().lengths.tolist() == [2, 3, 4]
    assert runs.complete_episodes().returns.tolist() == [1.0, 2.0, 3.0]


def test_issue35_done_flags_state_roundtrip_mid_episode_and_errors():
    storage = LazyTensorStorage(100)
    sac_rb = TensorDictReplayBuffer(storage=storage)
    sampler = TrajectoryPairSampler(num_pairs=2)
    TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=2)
    steps = _counted(_episodes([2, 4, 3], [1.0, 2.0, 3.0]), [0, 1, 0, 1, 2, 3, 0, 1, 2])
    steps = steps.exclude(("collector", "traj_ids"))
    sac_rb.extend(steps[:4])  # episode 0 whole, episode 1 open after 2 steps
    restored = TrajectoryPairSampler(num_pairs=2)
    TensorDictReplayBuffer(storage=storage, sampler=restored, batch_size=2)
    restored.load_state_dict(sampler.state_dict())
    sac_rb.extend(steps[4:])
    for x, y in zip(_episode_table(sampler), _episode_table(restored)):
        assert torch.equal(x, y)
    assert sampler.complete_episodes().lengths.tolist() == [2, 4, 3]
    # a [B, T] write without trajectory ids is refused as any non-flat write is
    fresh = TensorDictReplayBuffer(storage=LazyTensorStorage(10), sampler=TrajectoryPairSampler(), batch_size=10)
    with pytest.raises(ValueError, match="reshape"):
        fresh.extend(steps[:4].reshape(2, 2))
    # a non-finite return is named by its storage rows
    bad = steps.clone()
    bad["next", "reward"][1] = float("nan")
    nan_rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), sampler=TrajectoryPairSampler(), batch_size=10)
    nan_rb.extend(bad)
    with pytest.raises(ValueError, match=r"stored episode 0 \(2 steps at storage rows \[0, 1\]"):
        nan_rb.sample()
