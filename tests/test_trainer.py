"""The Trainer in-process: failure handling and the schedule's bookkeeping."""

import pytest
import torch

from torchrl_sors.config import AgentConfig, Algo, EnvConfig, LoggerConfig, RewardConfig, TrainConfig, apply_preset
from torchrl_sors.trainer import NonFiniteError, Trainer
from torchrl_sors.trainer.checkpoint import latest_checkpoint


def tiny_config(**overrides):
    overrides.setdefault("env", EnvConfig(name="hopper", id="Hopper-v5", max_episode_steps=200))
    overrides.setdefault("num_threads", 1)  # Trainer sets the process's threads: keep conftest's 1
    agent = overrides.pop("agent", None)  # an Agent (sac, td3) or a whole AgentConfig
    if not isinstance(agent, AgentConfig):
        agent = AgentConfig(name=agent, updates_per_round=2)
    cfg = TrainConfig(
        total_steps=1000,
        warmup_steps=500,
        eval_interval=500,
        eval_episodes=1,
        checkpoint_interval=500,
        reward=RewardConfig(update_every=500, steps_per_update=3, num_pairs=4),
        agent=agent,
        logger=LoggerConfig(wandb="disabled", progress=False),
        **overrides,
    )
    return apply_preset(cfg)


def test_non_finite_reward_stops_the_run_naming_quantity_and_step(tmp_path):
    trainer = Trainer(tiny_config(), tmp_path)
    with torch.no_grad():
        trainer.reward.reward_network.head[0, 0] = float("nan")
    with pytest.raises(NonFiniteError, match=r"env step 500: .*non-finite"):
        trainer.train()
    assert latest_checkpoint(tmp_path / "checkpoints") is None  # nothing written after the failure


@pytest.mark.parametrize("algo", [Algo.sac, Algo.sac_dense])
def test_baselines_train_on_their_reward_without_a_reward_model(tmp_path, algo):
    trainer = Trainer(tiny_config(algo=algo), tmp_path)
    assert not hasattr(trainer, "reward_network")
    expected = {Algo.sac: ("next", "reward"), Algo.sac_dense: ("next", "dense_reward")}[algo]
    assert expected in trainer.agent.loss.in_keys
    trainer.train()
    assert trainer.agent_updates == 2 * (1000 - 500) // 50 + 2  # a round every 50 steps from step 500
    assert trainer.reward_updates == 0


def test_sors_schedule_counts(tmp_path):
    trainer = Trainer(tiny_config(), tmp_path)
    trainer.train()
    assert trainer.reward_updates == 3 * 2  # at steps 500 and 1000
    assert trainer.agent_updates == 2 * 11  # from the first reward update on
    assert trainer.env_steps == 1000
    stored = set(trainer.storage[:1].keys(True, True))
    assert {"observation", "action", ("next", "observation"), ("next", "terminated"), ("next", "reward")} <= stored
    assert {("next", "dense_reward"), ("collector", "traj_ids"), ("next", "done")} <= stored
    assert not stored & {"loc", "scale", ("next", "episode_reward"), ("next", "delayed_reward_sum")}


def test_pair_samples_hold_what_the_pair_buffer_gives_for_the_keys_the_loss_reads(tmp_path):
    trainer = Trainer(tiny_config(), tmp_path)
    trainer.train()
    torch.manual_seed(3)
    full = trainer.reward.pair_rb.sample()
    torch.manual_seed(3)
    lean = trainer.reward.learner.sample()
    assert set(lean.keys()) == {"observation", "action", "episode_id", "episode_return", "pair_label", "member_id"}
    for key in lean.keys():  # noqa: SIM118 (a TensorDict iterates over its keys only via keys())
        torch.testing.assert_close(lean[key], full[key], rtol=0, atol=0)
    assert lean.numel() == full.numel() > 0


def test_presets_fill_the_differences_between_paper_and_released_code():
    released, paper = tiny_config(), tiny_config(preset="paper")
    assert released.sac.hidden_sizes == [256, 256] and paper.sac.hidden_sizes == [256, 256, 256]
    assert released.sac.qvalue_lr == 1e-3 and paper.sac.qvalue_lr == 3e-4
    assert released.reward.arch.value == "released" and paper.reward.arch.value == "paper"
    assert released.reward.per_member_pairs and not paper.reward.per_member_pairs
    assert released.warmup_policy == "policy" and paper.warmup_policy == "random"
    assert released.reward.discount == 1.0 and paper.reward.discount == 0.99
    with pytest.raises(ValueError, match="num_envs=3"):
        tiny_config(env=EnvConfig(name="h", id="Hopper-v5", num_envs=3))


def test_parallel_envs_keep_the_episode_bookkeeping_right(tmp_path):
    cfg = tiny_config(env=EnvConfig(name="hopper", id="Hopper-v5", max_episode_steps=60, num_envs=2))
    trainer = Trainer(cfg, tmp_path)
    trainer.train()
    data = trainer.storage[: len(trainer.storage)]
    traj = data["collector", "traj_ids"]
    whole = 0
    for t in traj.unique().tolist():
        steps = data["step_count"][traj == t].reshape(-1)
        whole += bool(
            steps[0] == 0 and (steps == torch.arange(len(steps))).all() and data["next", "done"][traj == t].any()
        )
    assert trainer.reward.pairs.num_episodes == whole > 10
    sample = trainer.reward.pair_rb.sample()
    for e in range(int(sample["episode_id"].max()) + 1):
        episode = sample[sample["episode_id"] == e]
        assert (episode["step_count"].reshape(-1) == torch.arange(episode.numel())).all()
        assert episode["next", "done"][-1].all()


def test_concurrent_reward_rounds_keep_the_schedule_one_round_stale(tmp_path):
    cfg = tiny_config()
    cfg.reward.concurrent = True
    trainer = Trainer(cfg, tmp_path)
    trainer.train()
    learner = trainer.reward.learner
    # round 1 (step 500) is waited for, round 2 (step 1000) runs beside SAC and is still uncollected
    assert trainer.reward_updates == 3 and learner.pending
    assert trainer.agent_updates == 2 * 11  # SAC starts at the first round, as in the plain schedule
    assert trainer.reward.reward_network is not learner.trained_network
    before = [p.clone() for p in trainer.reward.reward_network.parameters()]
    assert learner.collect()["steps"] == 3
    for p, q, b in zip(trainer.reward.reward_network.parameters(), learner.trained_network.parameters(), before):
        assert torch.equal(p, q) and not torch.equal(p, b)

    cfg = tiny_config()
    cfg.total_steps, cfg.reward.concurrent = 1500, True
    resumed = Trainer(cfg, tmp_path)  # the checkpoint at 1000 holds round 2, finished and uncollected
    assert resumed.env_steps == 1000 and resumed.reward.learner.pending
    resumed.train()
    assert resumed.reward_updates == 6 and resumed.reward.learner.pending  # round 2 collected at 1500


def test_default_threads_share_the_cores_between_jobs_and_training_threads(monkeypatch):
    from torchrl_sors.trainer import runtime

    monkeypatch.setattr(runtime.os, "sched_getaffinity", lambda pid: set(range(8)))
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    cfg = tiny_config(num_threads=None)
    assert cfg.num_threads is None
    assert [runtime.default_threads(cfg, jobs=j) for j in (1, 2, 3, -1, -2)] == [8, 4, 2, 1, 1]
    cfg.reward.concurrent = True
    assert runtime.default_threads(cfg) == 4 and runtime.default_threads(cfg, jobs=8) == 1
    # OMP_NUM_THREADS is a per-process count (joblib's loky workers get cores // n_jobs in it): taken
    # as it is, at most the cores here, halved only for the two training threads
    cfg.reward.concurrent = False
    for given, threads in (("3", 3), ("2,1", 2), ("64", 8)):
        monkeypatch.setenv("OMP_NUM_THREADS", given)
        assert runtime.default_threads(cfg, jobs=2) == threads
    for bad in ("0", "four"):
        monkeypatch.setenv("OMP_NUM_THREADS", bad)
        with pytest.raises(ValueError, match=f"OMP_NUM_THREADS='{bad}'; expected a positive integer"):
            runtime.default_threads(cfg)
    with pytest.raises(ValueError, match="num_threads"):
        tiny_config(num_threads=0)


def test_reward_kernel_is_validated_and_reaches_the_loss(tmp_path):
    with pytest.raises(ValueError, match="reward.kernel='triton'; expected one of auto, onednn, autograd"):
        RewardConfig(kernel="triton")
    from torchrl_sors import config
    from torchrl_sors.modules import step_rewards

    assert config.KERNELS == step_rewards.KERNELS  # config's torch-free copy of the choices
    cfg = tiny_config()
    cfg.reward.kernel = "autograd"
    trainer = Trainer(cfg, tmp_path)
    assert trainer.reward.learner.loss.kernel == "autograd"


# ---- issue 10 ------------------------------------------------------------------------------------


def _whole(steps) -> bool:
    count = steps["step_count"].reshape(-1)
    return bool((count == torch.arange(count.numel())).all() and not steps["next", "done"][:-1].any())


def test_training_twice_never_stitches_an_open_episode_to_a_new_one(tmp_path):
    """Each train() builds a new collector whose trajectory ids restart at 0 (issue 10.3)."""
    cfg = tiny_config(env=EnvConfig(name="hopper", id="Hopper-v5", max_episode_steps=200))
    cfg.total_steps, cfg.warmup_steps, cfg.buffer_size = 100, 400, 2000  # the first run only collects
    trainer = Trainer(cfg, tmp_path)
    trainer.train()
    assert trainer.reward.pairs._open, "an episode was open when the first collector stopped"
    first_ids = set(trainer.reward.pairs._open)
    trainer.cfg.total_steps = 1000
    trainer.train()
    data = trainer.storage[: len(trainer.storage)]
    reused = first_ids & set(data["collector", "traj_ids"][100:].tolist())
    assert reused, "the second collector handed out an id that was open at the end of the first"
    index, episode_id, returns = trainer.reward.pairs.latest_episodes(10**6)
    steps = trainer.storage[index]
    for e in range(int(episode_id.max()) + 1):
        assert _whole(steps[episode_id == e]), f"episode {e} of the pair sampler is not one whole episode"
    assert trainer.reward.pairs.num_episodes == int(episode_id.max()) + 1 > 10


def test_paper_preset_labels_and_loss_use_the_same_discounted_return(tmp_path):
    """Eq. (1) orders trajectories by their discounted return (paper Sec. III): labels and the
    predicted return both use reward.discount (issue 10.5)."""
    cfg = tiny_config(preset="paper")
    cfg.total_steps = 600
    cfg.sac.impl = "torchrl"  # the paper's 3 x 256 SAC would compile a program of its own, here beside the point
    trainer = Trainer(cfg, tmp_path)
    assert trainer.reward.pairs.discount == trainer.reward.learner.loss.discount == 0.99
    trainer.train()
    sample = trainer.reward.pair_rb.sample()
    for e in range(int(sample["episode_id"].max()) + 1):
        ep = sample[sample["episode_id"] == e]
        reward = ep["next", "reward"].reshape(-1).double()
        discounted = (reward * 0.99 ** torch.arange(reward.numel(), dtype=torch.float64)).sum()
        torch.testing.assert_close(ep["episode_return"][0].double(), discounted, rtol=1e-5, atol=1e-4)
    released = Trainer(tiny_config(), tmp_path / "released")
    assert released.reward.pairs.discount == released.reward.learner.loss.discount == 1.0


@pytest.mark.parametrize("impl", ["compiled", "torchrl"])
@pytest.mark.parametrize(
    ("algo", "read"),
    [(Algo.sors, "learned_reward"), (Algo.sac, "reward"), (Algo.sac_dense, "dense_reward")],
)
def test_sac_updates_read_the_reward_of_their_algo(tmp_path, algo, read, impl):
    """The SAC updates (compiled, the default, and TorchRL's eager SACLoss) must read learned_reward,
    reward or dense_reward; NaN in the other keys must not reach them, NaN in their own key must."""
    from torchrl.objectives import SACLoss

    from torchrl_sors.agents.sac_losses import FusedSACLoss

    cfg = tiny_config(algo=algo)
    cfg.total_steps, cfg.sac.impl = 600, impl
    trainer = Trainer(cfg, tmp_path)
    trainer.train()
    expected = FusedSACLoss if impl == "compiled" else SACLoss
    assert isinstance(trainer.agent.update_loss, expected) and (trainer.agent.step is not None) == (impl == "compiled")
    clean_batch = trainer._agent_sample  # the buffer's sample, relabelled (by the cache under sors)

    def poisoned(keys):
        def sample(batch_size):
            batch = clean_batch(batch_size)
            for key in keys:
                batch["next", key] = torch.full_like(batch["next", "reward"], float("nan"))
            return batch

        return sample

    others = {"learned_reward", "reward", "dense_reward"} - {read}
    trainer._agent_sample = poisoned(others)
    before = trainer.agent_updates
    trainer.agent.update_round(trainer._agent_sample)  # finite: the poisoned keys are not read
    assert trainer.agent_updates == before + cfg.agent.updates_per_round
    trainer._agent_sample = poisoned([read])
    with pytest.raises(FloatingPointError, match="non-finite SAC loss"):
        trainer.agent.update_round(trainer._agent_sample)


def _assert_same(a, b, path="state"):
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and a.shape == b.shape, path
        assert torch.equal(a, b), path
    elif isinstance(a, dict):
        assert set(a) == set(b), (path, set(a) ^ set(b))
        for key in a:
            _assert_same(a[key], b[key], f"{path}.{key}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_same(x, y, f"{path}[{i}]")
    else:
        assert a == b, (path, a, b)


@pytest.mark.parametrize("concurrent", [False, True])
def test_resume_round_trip_restores_every_piece_and_continues_identically(tmp_path, concurrent):
    """Train, save, load into a fresh Trainer: networks, optimisers, temperature, reward ensemble,
    sampler and RNG states are equal, and both go on equal for more updates (issue 10.11)."""
    import shutil

    from torchrl_sors.trainer.checkpoint import load_checkpoint, rng_state, set_rng_state

    cfg = tiny_config()
    cfg.reward.concurrent = concurrent
    first = Trainer(cfg, tmp_path / "a")
    first.train()
    saved = load_checkpoint(latest_checkpoint(tmp_path / "a" / "checkpoints"))
    first.reward.pairs.drop_open_episodes()  # what a resumed run does: its env restarts
    expected = first.state_dict()
    shutil.copytree(tmp_path / "a" / "checkpoints", tmp_path / "b" / "checkpoints")
    second = Trainer(cfg, tmp_path / "b")
    _assert_same(rng_state(), saved["rng"], "rng")  # torch, numpy and python generators restored
    got = second.state_dict()
    for state in (expected, got):
        state.pop("wall"), state.pop("rng"), state.pop("phase_times")
    _assert_same(expected, got)
    assert torch.equal(second.agent.loss.log_alpha, first.agent.loss.log_alpha)  # the temperature
    if concurrent:
        assert second.reward.pairs.generator is not None
        assert torch.equal(second.reward.pairs.generator.get_state(), first.reward.pairs.generator.get_state())

    rng = rng_state()
    for trainer in (first, second):  # the same further updates from the same RNG state
        set_rng_state(rng)
        trainer.reward.update(0, trainer.reward.update_every)
        trainer.agent.update_round(trainer._agent_sample)
        trainer.reward.learner.wait()
    for name in ("sac_loss", "sac_optim", "reward_learner", "pair_sampler"):
        _assert_same(first.state_dict()[name], second.state_dict()[name], name)
    first.reward.learner.close(), second.reward.learner.close()


def test_issue19_item10_evaluation_after_a_resume_equals_the_uninterrupted_runs(tmp_path):
    """The eval env's reset noise is part of the checkpoint: the evaluations after a resume see the
    start states that the uninterrupted run's see (the policy is restored too, so returns are equal)."""
    import shutil

    cfg = tiny_config()
    first = Trainer(cfg, tmp_path / "a")
    first.train()  # evaluations at 0, 500, 1000 moved its eval env's generator along
    shutil.copytree(tmp_path / "a" / "checkpoints", tmp_path / "b" / "checkpoints")
    second = Trainer(cfg, tmp_path / "b")
    for _ in range(2):  # two more evaluations each: the same start states and returns
        first._evaluate(), second._evaluate()
        assert first._last_eval == second._last_eval
    first.reward.learner.close(), second.reward.learner.close()


def test_issue19_item9_a_failed_checkpoint_write_names_the_cause_and_keeps_the_previous_one(tmp_path):
    import resource

    from torchrl_sors.trainer.checkpoint import CheckpointError, load_checkpoint

    trainer = Trainer(tiny_config(), tmp_path)
    trainer.train()
    root = tmp_path / "checkpoints"
    assert latest_checkpoint(root).name == "step_000001000"
    trainer.env_steps += 1
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (100_000, hard))  # a file-size limit, as a full disk fails a write
    try:
        with pytest.raises(
            CheckpointError, match=r"could not write the checkpoint of step 1001 .* step_000001000 is kept"
        ):
            trainer.save()
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
    assert latest_checkpoint(root).name == "step_000001000"
    assert load_checkpoint(latest_checkpoint(root))["env_steps"] == 1000
    assert sorted(p.name for p in root.iterdir()) == ["latest", "step_000000500", "step_000001000"]  # no leftovers
    trainer.reward.learner.close()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_sors_trains_and_resumes_on_cuda(tmp_path):
    cfg = tiny_config(device="cuda")
    trainer = Trainer(cfg, tmp_path)
    trainer.train()
    assert trainer.reward_updates > 0 and trainer.agent_updates > 0
    assert trainer.storage[:1]["observation"].device.type == "cuda"
    cfg = tiny_config(device="cuda")
    cfg.total_steps = 1500
    resumed = Trainer(cfg, tmp_path)
    assert resumed.storage[:1]["observation"].device.type == "cuda"
    resumed.train()
    assert resumed.env_steps == 1500


def test_reward_kernel_auto_is_recorded_resolved(monkeypatch):
    # the run's config.yaml names the kernel that ran, so a resume on another CPU keeps it
    from torchrl_sors.modules import onednn_kernel
    from torchrl_sors.modules.onednn_kernel import onednn_available

    # precision=auto is fp32 on a CPU without bf16 units; on one with them (AVX512-BF16) it is bf16,
    # which takes oneDNN whatever the capability: pin the CPU's bf16 answer so the fp32 rule is tested
    monkeypatch.setattr(onednn_kernel, "native_bf16_matmul", lambda: False)
    for capability, fp32_kernel in (("AVX512", "onednn" if onednn_available() else "autograd"), ("AVX2", "autograd")):
        monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda c=capability: c)
        assert tiny_config().reward.kernel == fp32_kernel
        assert tiny_config(device="cuda").reward.kernel == "autograd"
        cfg = tiny_config()
        cfg.reward.kernel = "onednn"
        assert apply_preset(cfg).reward.kernel == "onednn"  # asked for, kept
    assert RewardConfig().kernel == "auto"


def test_reward_precision_auto_resolves_from_the_cpu(monkeypatch):
    from torchrl_sors.modules import onednn_kernel

    cases = ((True, True, "cpu", "bf16"), (False, True, "cpu", "fp32"), (True, True, "cuda", "fp32"))
    cases += ((True, False, "cpu", "fp32"),)  # bf16 units, but a PyTorch build without oneDNN's bf16
    for native, onednn_bf16, device, expected in cases:
        # apply_preset imports them from onednn_kernel when it runs (config.py loads no torch)
        monkeypatch.setattr(onednn_kernel, "native_bf16_matmul", lambda native=native: native)
        monkeypatch.setattr(onednn_kernel, "onednn_available", lambda p="fp32", ok=onednn_bf16: p == "fp32" or ok)
        assert tiny_config(device=device).reward.precision == expected  # the default, auto, resolved
        cfg = tiny_config(device=device)
        cfg.reward.precision = "fp32"
        assert apply_preset(cfg).reward.precision == "fp32"  # fp32 asked for stays fp32 on a bf16 CPU
    assert RewardConfig().precision == "auto"
    with pytest.raises(ValueError, match="reward.precision='fp16'; expected fp32, bf16 or auto"):
        RewardConfig(precision="fp16")


def test_a_fresh_start_over_an_attempt_killed_before_its_first_checkpoint_logs_each_step_once(tmp_path):
    """The CSVs of a first attempt killed before any checkpoint (here: its step-0 evaluation and one
    counter row) are dropped when the run starts again in that directory, not appended to."""
    scalars = tmp_path / "logs" / "scalars"
    (scalars / "eval").mkdir(parents=True)
    (scalars / "counters").mkdir()
    (scalars / "eval" / "true_return.csv").write_text("0,-123.0\n")
    (scalars / "counters" / "agent_updates.csv").write_text("250,9.0\n")
    Trainer(tiny_config(), tmp_path).train()
    rows = [row.split(",") for row in (scalars / "eval" / "true_return.csv").read_text().split()]
    assert [int(step) for step, _ in rows] == [0, 500, 1000]
    assert float(rows[0][1]) != -123.0
    steps = [int(row.split(",")[0]) for row in (scalars / "counters" / "agent_updates.csv").read_text().split()]
    assert steps == sorted(set(steps)) and steps[0] >= 500  # one row a step, the stale 250 gone


def test_phase_times_count_the_whole_run_across_a_resume_and_each_run_of_a_process_from_zero(tmp_path):
    """``time/<phase>`` is the run's seconds so far, like ``time/wall``: a resumed run goes on from
    its checkpoint's count, and a second run in the same process (a Hydra multirun's next job)
    starts its own count instead of adding the first run's."""
    from torchrl._utils import timeit

    def reward_seconds(run_dir):
        rows = (run_dir / "logs" / "scalars" / "time" / "reward_update.csv").read_text().split()
        return [(int(step), float(value)) for step, value in (row.split(",") for row in rows)]

    first = Trainer(tiny_config(), tmp_path / "a")
    first.train()
    first.reward.learner.close()
    before = reward_seconds(tmp_path / "a")
    assert before[-1][0] == 1000 and before[-1][1] > 0

    timeit.reset()  # what a resume in a new process starts from
    longer = tiny_config()
    longer.total_steps = 2000
    resumed = Trainer(longer, tmp_path / "a")  # continues from the checkpoint at step 1000
    resumed.train()
    resumed.reward.learner.close()
    after = reward_seconds(tmp_path / "a")
    assert after[: len(before)] == before and after[-1][0] == 2000
    seconds = [value for _, value in after]
    assert seconds == sorted(seconds) and seconds[-1] > before[-1][1]  # no drop back to 0 at the resume

    other = Trainer(tiny_config(), tmp_path / "b")  # the next run in this process: 2 reward rounds, not 4
    other.train()
    other.reward.learner.close()
    assert reward_seconds(tmp_path / "b")[-1][1] < after[-1][1]
