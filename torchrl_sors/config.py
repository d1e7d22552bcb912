"""Structured (typed, validated) configs of the trainer, registered in Hydra's ConfigStore.

Hydra/OmegaConf check types when the config is composed (``algo=ppo`` is refused naming the field);
``__post_init__`` refuses invalid values (``total_steps=-5``). Defaults are the paper's schedule;
``preset`` picks the paper text or the authors' released code where the two differ (docs/training.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf

from torchrl_sors.config_checks import check_device_name, check_finite, check_positive, check_subset

__all__ = ["Algo", "Agent", "AgentConfig", "RewardSource", "TD3Config", "run_label", "Preset", "EnvConfig"]
__all__ += ["SACConfig", "RewardConfig", "LoggerConfig", "TrainConfig", "apply_preset"]


class Algo(str, Enum):
    sors = "sors"  # SAC on the learned reward r_theta
    sac = "sac"  # SAC on the delayed env reward
    sac_dense = "sac_dense"  # SAC on the true dense reward (the oracle line of the paper)


# modules.step_rewards.KERNELS, repeated so that the CLI validates a config before torch loads
# (tests/test_trainer.py checks that the two agree)
KERNELS = ("auto", "onednn", "autograd")


class RewardSource(str, Enum):
    sors = "sors"  # r_theta learned from episode preferences (this paper)
    rrd = "rrd"  # r_theta learned by randomized return decomposition (Ren et al., ICLR 2022)
    ircr = "ircr"  # IRCR guidance rewards: normalised episode returns (Gangwani et al., NeurIPS 2020)
    delayed = "delayed"  # the delayed env reward
    dense = "dense"  # the true dense reward (an oracle)


class Agent(str, Enum):
    sac = "sac"
    td3 = "td3"


#: The paper's shorthand: ``algo`` is a reward source and an agent.
ALGOS = {
    "sors": (RewardSource.sors, Agent.sac),
    "sac": (RewardSource.delayed, Agent.sac),
    "sac_dense": (RewardSource.dense, Agent.sac),
}


class Preset(str, Enum):
    released = "released"  # the authors' public code, which produced the published curves
    paper = "paper"  # the paper's text


@dataclass
class EnvConfig:
    name: str = MISSING  # short name: hopper, walker2d, ...
    id: str = MISSING  # gymnasium id, e.g. Hopper-v5
    delay: int | None = 20  # None: episodic reward, paid at episode end
    max_episode_steps: int = 1000
    num_envs: int = 1  # > 1: TorchRL ParallelEnv

    def __post_init__(self):
        check_positive(self, "delay", "max_episode_steps", "num_envs")


@dataclass
class AgentConfig:
    """The learner and the update schedule that SAC and TD3 share (``agent=sac|td3`` picks conf/agent/NAME.yaml)."""

    name: Agent | None = None  # sac | td3; None: from algo (sac)
    batch_size: int = 100  # transitions per update
    update_every: int = 50  # env steps between update rounds
    updates_per_round: int = 50
    gamma: float = 0.99
    polyak: float = 0.995

    def __post_init__(self):
        check_finite(self)
        self.name = None if self.name is None else Agent(self.name)
        check_positive(self, "batch_size", "update_every", "updates_per_round")
        if not 0 < self.gamma <= 1 or not 0 <= self.polyak < 1:
            raise ValueError(
                f"config: agent.gamma={self.gamma} must be in (0, 1], agent.polyak={self.polyak} in [0, 1)."
            )


@dataclass
class SACConfig:
    """SAC's own settings (Haarnoja et al., 2018); the schedule, batch size, gamma and polyak are ``agent.*``'s."""

    hidden_sizes: list[int] | None = None  # None: from the preset (released 2x256, paper 3x256)
    actor_lr: float = 3e-4
    qvalue_lr: float | None = None  # None: from the preset (released 1e-3, paper 3e-4)
    alpha_lr: float = 3e-4
    alpha_init: float = 0.2
    # compiled: the whole update (losses, gradients, Adam, Polyak) as one torch.compile'd program, a
    # round's batches drawn at once; torchrl: SACLoss itself, eager (machines without a C++ compiler,
    # and the compiled update's oracle). Both compute the same updates (to float summation order).
    impl: str = "compiled"

    def __post_init__(self):
        check_finite(self)
        if self.impl not in ("compiled", "torchrl"):
            raise ValueError(f"config: sac.impl={self.impl!r}; expected compiled or torchrl.")
        check_positive(self, "actor_lr", "qvalue_lr", "alpha_lr", "alpha_init")


@dataclass
class TD3Config:
    """TD3's own settings (Fujimoto et al., 2018); the schedule, batch size, gamma and polyak are ``agent.*``'s."""

    hidden_sizes: list[int] = field(default_factory=lambda: [256, 256])
    actor_lr: float = 1e-3
    qvalue_lr: float = 1e-3
    exploration_noise: float = 0.1  # std of the Gaussian added to collected actions, in half-ranges
    policy_noise: float = 0.2  # std of the target policy smoothing noise, in half-ranges (as the TD3 paper's code)
    noise_clip: float = 0.5  # that noise is clipped at +-noise_clip half-ranges
    policy_delay: int = 2  # Q-updates per actor (and target) update
    # compiled: the Q-update and the delayed actor update (with its Polyak step), each one
    # torch.compile'd program, a round's batches drawn at once; torchrl: TD3Loss itself, eager.
    # Both compute the same updates (to float summation order).
    impl: str = "compiled"

    def __post_init__(self):
        check_finite(self)
        if self.impl not in ("compiled", "torchrl"):
            raise ValueError(f"config: td3.impl={self.impl!r}; expected compiled or torchrl.")
        check_positive(self, "actor_lr", "qvalue_lr", "policy_delay")
        check_positive(self, "exploration_noise", "policy_noise", "noise_clip", allow_zero=True)


@dataclass
class RewardConfig:
    # what SAC/TD3 learn from (``reward=NAME`` picks conf/reward/NAME.yaml); None: from ``algo``
    source: RewardSource | None = None
    arch: Preset | None = None  # reward-net architecture; None: same as the run's preset
    num_members: int = 4
    update_every: int = 1000  # env steps between reward updates
    steps_per_update: int = 100
    num_pairs: int = 10  # per member (groups of group_size episodes with group_size > 2)
    # episodes ranked together: 2, the paper's Bradley-Terry pairs; k > 2, Plackett-Luce over groups of k
    group_size: int = 2
    per_member_pairs: bool | None = None  # None: from the preset (released: yes, paper: shared)
    lr: float = 1e-3
    weight_decay: float = 1e-5
    discount: float | None = None  # of the predicted return; None: from the preset (released 1, paper agent.gamma)
    kendall_episodes: int = 50  # recent episodes of the Kendall-tau diagnostic
    precision: str = "auto"  # auto | fp32 | bf16 (input precision of the reward net's products; auto: bf16 on
    # CPUs with bf16 matrix units, fp32 elsewhere and off the CPU; resolved when the run starts)
    kernel: str = "auto"  # auto | onednn | autograd (how the reward SGD step runs; see PreferenceLoss)
    # each episode's return in the loss from K of its steps, scaled to its length: an int K; None: whole
    # episodes (the paper's sums). 50 with the stratified draw and common offsets is the offline
    # benchmark's fastest winner (benchmarks/results/reward_quality/), but on Hopper 100k it fell
    # behind whole episodes (benchmarks/results/hopper_100k/), so None stays the default. How the K
    # steps are drawn: stratified (one random step in each of K equal strata, weighted by its length)
    # | uniform (K distinct steps, T/K each); common_offsets: the same in-stratum fractions for every
    # episode of a pair (or group), None: true with stratified draws. Resolved into config.yaml.
    steps_per_episode: int | None = None
    subset_draw: str = "stratified"
    common_offsets: bool | None = None
    concurrent: bool = False  # reward rounds on a background thread, SAC one round staler (2-core CPUs)
    # reward=rrd: episodes per least-squares batch, steps drawn from each (|I|), net size; one round
    # of agent.updates_per_round steps of rrd_lr before each agent round
    rrd_episodes: int = 4
    rrd_subset_size: int = 64
    rrd_hidden_sizes: list[int] = field(default_factory=lambda: [256, 256])
    rrd_lr: float = 3e-4

    def __post_init__(self):
        check_finite(self)
        self.source = None if self.source is None else RewardSource(self.source)
        check_positive(self, "rrd_episodes", "rrd_subset_size", "rrd_lr")
        if isinstance(self.group_size, bool) or not isinstance(self.group_size, int) or self.group_size < 2:
            raise ValueError(f"config: reward.group_size={self.group_size!r} must be an integer >= 2.")
        if self.precision not in ("fp32", "bf16", "auto"):
            raise ValueError(f"config: reward.precision={self.precision!r}; expected fp32, bf16 or auto.")
        self.arch = None if self.arch is None else Preset(self.arch)
        check_positive(self, "num_members", "update_every", "steps_per_update", "num_pairs", "lr", "kendall_episodes")
        check_subset(self)
        check_positive(self, "weight_decay", allow_zero=True)
        if self.kernel not in KERNELS:
            raise ValueError(f"config: reward.kernel={self.kernel!r}; expected one of {', '.join(KERNELS)}.")
        if self.discount is not None and not 0 < self.discount <= 1:
            raise ValueError(f"config: reward.discount={self.discount} must be in (0, 1].")


@dataclass
class LoggerConfig:
    # TorchRL's loggers (``torchrl.record.loggers.get_logger`` types) the run logs to. csv is always
    # on (added if not listed): logs/scalars is the record plot reads. tensorboard writes
    # RUN_DIR/tensorboard/, mlflow RUN_DIR/mlflow.db; each needs its package installed.
    backends: list[str] = field(default_factory=lambda: ["csv", "wandb"])
    wandb: str = "offline"  # the wandb backend's mode: offline | online | disabled (off even if listed)
    project: str = "torchrl_sors"
    log_interval: int = 1000  # env steps between training-metric rows
    progress: bool = True  # tqdm bar

    BACKENDS = {"csv": None, "wandb": "wandb", "tensorboard": "tensorboard", "mlflow": "mlflow"}  # -> package

    def __post_init__(self):
        import importlib.util

        if self.wandb not in ("offline", "online", "disabled"):
            raise ValueError(f"config: logger.wandb={self.wandb!r}; expected offline, online or disabled.")
        if isinstance(self.backends, str):
            raise ValueError(f"config: logger.backends={self.backends!r}; expected a list, e.g. [csv,tensorboard].")
        given = list(self.backends)
        unknown = [b for b in given if b not in self.BACKENDS]
        if unknown:
            raise ValueError(
                f"config: logger.backends={given!r}: unknown backend {unknown[0]!r}; "
                f"expected a list of {', '.join(self.BACKENDS)} (TorchRL's loggers)."
            )
        self.backends = list(dict.fromkeys(["csv", *given]))  # csv first, each once
        if self.wandb == "online" and "wandb" not in self.backends:
            raise ValueError(
                f"config: logger.wandb=online but logger.backends={given!r} lacks wandb; add it to logger.backends."
            )
        for backend in self.active_backends:
            package = self.BACKENDS[backend]
            if package is not None and importlib.util.find_spec(package) is None:
                raise ValueError(
                    f"config: logger.backends={given!r} has {backend!r}, but the {package} package is not "
                    f"installed; pip install {package}, or drop {backend} from logger.backends."
                )
        check_positive(self, "log_interval")

    @property
    def active_backends(self) -> list[str]:
        """The backends the run logs to: ``backends`` less wandb where ``wandb=disabled``."""
        return [b for b in self.backends if not (b == "wandb" and self.wandb == "disabled")]


@dataclass
class TrainConfig:
    env: EnvConfig = MISSING  # chosen with +env=NAME
    # the paper's shorthand for reward.source + agent (sors: sors+sac, sac: delayed+sac, sac_dense:
    # dense+sac); None: from reward.source and agent.name (default sors + sac)
    algo: Algo | None = None
    preset: Preset = Preset.released
    seed: int = 0
    total_steps: int = 1_000_000
    warmup_steps: int = 2000
    warmup_policy: str | None = None  # random | policy; None: from the preset (released: policy; TD3 always random)
    buffer_size: int | None = None  # None: total_steps (every step kept, as the paper)
    eval_interval: int = 10_000
    eval_episodes: int = 5
    checkpoint_interval: int = 50_000
    device: str = "cpu"
    num_threads: int | None = None  # None: OMP_NUM_THREADS, else cores / joblib n_jobs (halved: reward.concurrent)
    # How the plain loop collects: lean (LeanCollector: the same batches as TorchRL's Collector, bit
    # for bit, ~3x cheaper per step; one CPU env only), torchrl (Collector), auto (lean where it can)
    collection: str = "auto"
    resume: str | None = None  # a run directory to continue
    agent: AgentConfig = field(default_factory=AgentConfig)  # agent=sac|td3 and the shared schedule
    sac: SACConfig = field(default_factory=SACConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    td3: TD3Config = field(default_factory=TD3Config)
    logger: LoggerConfig = field(default_factory=LoggerConfig)

    def __post_init__(self):
        self.preset = Preset(self.preset)
        self.algo = None if self.algo is None else Algo(self.algo)
        _resolve_algo(self)
        check_positive(self, "total_steps", "eval_interval", "eval_episodes", "checkpoint_interval")
        if self.num_threads is not None:
            check_positive(self, "num_threads")
        check_positive(self, "buffer_size")
        check_positive(self, "warmup_steps", allow_zero=True)
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"config: seed={self.seed!r} is invalid; it must be an integer >= 0.")
        if self.warmup_steps >= self.total_steps:
            raise ValueError(
                f"config: warmup_steps={self.warmup_steps} must be below total_steps={self.total_steps}: "
                "no update would run."
            )
        if self.reward.source == RewardSource.sors and self.reward.update_every >= self.total_steps:
            raise ValueError(
                f"config: reward.update_every={self.reward.update_every} must be below total_steps="
                f"{self.total_steps}: SAC waits for the first reward update, so it would hardly train."
            )
        check_device_name(self.device)
        if self.warmup_policy not in (None, "random", "policy"):
            raise ValueError(f"config: warmup_policy={self.warmup_policy!r}; expected random or policy.")
        if self.collection not in ("auto", "lean", "torchrl"):
            raise ValueError(f"config: collection={self.collection!r}; expected auto, lean or torchrl.")
        if self.collection == "lean" and (self.device != "cpu" or (self.env is not MISSING and self.env.num_envs != 1)):
            raise ValueError(
                f"config: collection=lean steps one env on the CPU (device={self.device!r}, "
                f"env.num_envs={getattr(self.env, 'num_envs', 1)}); use collection=auto or torchrl."
            )
        if self.env is not MISSING and self.agent.update_every % self.env.num_envs:
            raise ValueError(
                f"config: agent.update_every={self.agent.update_every} must be a multiple of "
                f"env.num_envs={self.env.num_envs}."
            )


def _resolve_algo(cfg: TrainConfig) -> None:
    """Fills ``reward.source`` and ``agent.name`` from ``algo`` (or ``algo`` from them, where a shorthand
    names the pair); refuses an ``algo`` that contradicts an explicit ``reward=`` or ``agent=``."""
    if cfg.algo is not None:
        source, agent = ALGOS[cfg.algo.value]
        if cfg.reward.source not in (None, source) or cfg.agent.name not in (None, agent):
            # only what the user gave: an unset reward= or agent= is None here
            pairs = (("reward", cfg.reward.source), ("agent", cfg.agent.name))
            given = [f"{key}={getattr(value, 'value', value)}" for key, value in pairs if value is not None]
            raise ValueError(
                f"config: algo={cfg.algo.value} means reward={source.value} agent={agent.value}, but "
                f"{' '.join(given)} {'was' if len(given) == 1 else 'were'} given; "
                "drop algo= to choose reward= and agent= freely."
            )
        cfg.reward.source, cfg.agent.name = source, agent
        return
    cfg.reward.source = cfg.reward.source or RewardSource.sors
    cfg.agent.name = cfg.agent.name or Agent.sac
    pair = (cfg.reward.source, cfg.agent.name)
    names = {pair: name for name, pair in ALGOS.items()}
    cfg.algo = Algo(names[pair]) if pair in names else None


def _select(cfg, dotted: str):
    """``cfg.a.b`` of a config object or DictConfig, ``None`` where a level is missing (older run configs)."""
    if isinstance(cfg, DictConfig):
        return OmegaConf.select(cfg, dotted, default=None)
    for name in dotted.split("."):
        cfg = getattr(cfg, name, None)
    return cfg


def run_label(cfg) -> str:
    """``sors``, ``sac``, ``sac_dense`` (the shorthand where one names the pair) or ``SOURCE_AGENT``.

    Reads this version's configs and the saved ``config.yaml`` of earlier ones (``agent: td3``)."""
    algo, source, agent = (_select(cfg, key) for key in ("algo", "reward.source", "agent"))
    if isinstance(agent, AgentConfig):
        agent = agent.name
    elif isinstance(agent, (DictConfig, dict)):  # a section (agent.name); earlier configs: a plain name
        agent = agent.get("name")
    if algo is None and source is None and agent is None:
        return "sors"
    if algo is not None and (source is None or agent is None):
        return Algo(algo).value
    source, agent = RewardSource(source or "sors"), Agent(agent or "sac")
    names = {pair: name for name, pair in ALGOS.items()}
    return names.get((source, agent), f"{source.value}_{agent.value}")


def apply_preset(cfg: TrainConfig) -> TrainConfig:
    """Fills every ``None`` that a preset decides (in place) and returns ``cfg``."""
    released = cfg.preset == Preset.released
    if cfg.sac.hidden_sizes is None:
        cfg.sac.hidden_sizes = [256, 256] if released else [256, 256, 256]
    if cfg.sac.qvalue_lr is None:
        cfg.sac.qvalue_lr = 1e-3 if released else 3e-4
    if cfg.reward.arch is None:
        cfg.reward.arch = cfg.preset
    if cfg.reward.per_member_pairs is None:
        cfg.reward.per_member_pairs = released
    if cfg.reward.discount is None:
        cfg.reward.discount = 1.0 if released else cfg.agent.gamma
    if cfg.reward.common_offsets is None:
        cfg.reward.common_offsets = cfg.reward.steps_per_episode is not None and cfg.reward.subset_draw == "stratified"
    if cfg.reward.steps_per_episode is not None and cfg.reward.discount != 1.0:
        raise ValueError(
            f"config: reward.steps_per_episode={cfg.reward.steps_per_episode} estimates undiscounted "
            f"returns, but reward.discount={cfg.reward.discount} (preset={cfg.preset.value}); set reward.discount=1."
        )
    if cfg.warmup_policy is None:  # TD3's own recipe starts from uniform random actions, under both presets
        cfg.warmup_policy = "policy" if released and cfg.agent.name != Agent.td3 else "random"
    if cfg.buffer_size is None:
        cfg.buffer_size = cfg.total_steps
    from torchrl_sors.modules.step_rewards import kernel_problem, resolve_kernel, resolve_precision  # torch loads

    # both resolved into the run's config.yaml: the record names what ran (a resume re-checks them)
    cfg.reward.precision = resolve_precision(cfg.reward.precision, cfg.device)
    problem = kernel_problem(cfg.reward.kernel, cfg.reward.precision, cfg.device)
    if problem is not None:
        raise ValueError(f"config: {problem}; use reward.kernel=auto (or autograd), which runs anywhere.")
    cfg.reward.kernel = resolve_kernel(cfg.reward.kernel, cfg.reward.precision, cfg.device)
    return cfg


def register_configs() -> None:
    ConfigStore.instance().store(name="train_schema", node=TrainConfig)
