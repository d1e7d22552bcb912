"""Delayed Ant-v5: how much of a return is the survival bonus, and does the learned reward favour standing.

Usage::

    # 1. each committed run's eval return split into survival (the mean episode length) and the rest
    python benchmarks/ant_survival.py split [--runs benchmarks/results/ant_200k/runs] \\
        --csv benchmarks/results/ant_200k/analysis/survival_split.csv
    # 2. how exactly the reward terms are reconstructed from stored steps (a fresh gymnasium rollout)
    python benchmarks/ant_survival.py terms --csv benchmarks/results/ant_200k/analysis/terms_check.csv
    # 3. the offline fp32 reward (as reward_quality.py trains it) against the terms, and at standing states
    python benchmarks/ant_survival.py reward benchmarks/results/reward_quality/data/ant_100k.npz \\
        --seeds 0,1,2,3,4 --threads 1 --csv benchmarks/results/ant_200k/analysis/learned_reward.csv

Ant-v5's dense reward per step is ``healthy + forward - ctrl - contact`` (gymnasium ``ant_v5.py``):
``healthy`` 1 on a healthy step (torso height in [0.2, 1.0] after the step), ``forward`` dx/dt of the
torso over the step, ``ctrl`` 0.5 sum(a^2), ``contact`` 5e-4 sum(clip(cfrc_ext, -1, 1)^2). The
observation holds the clipped contact forces of bodies 1-13 after the step (entries 27-104; the world
body's are always 0), so from stored steps (:class:`EpisodeDataset`): ``contact`` from the next row's
observation (the last step of an episode, whose next observation is not stored, from its own),
``healthy`` 1 except on the last step of an episode that ended before ``max_episode_steps``, ``ctrl`` from
the action, and ``forward = dense - healthy + ctrl + contact``. ``terms`` measures the error of this
(float16 observations and actions as stored) against the info dict on a fresh rollout.
"""

from __future__ import annotations

import argparse
import csv
import functools
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
RUNS = ROOT / "benchmarks" / "results" / "ant_200k" / "runs"
METHODS = ("sors", "sac", "sac_dense")
CONTACT_SLICE = slice(27, None)  # qpos[2:] 13, qvel 14, then clipped cfrc_ext[1:] 78
CTRL_W, CONTACT_W = 0.5, 5e-4


# ---------------------------------------------------------------- 1. survival split of the eval returns
def _scalars(path: Path) -> dict[int, float]:
    with path.open() as f:
        return {int(float(step)): float(value) for step, value in csv.reader(f)}


def _write_csv(path: Path, rows: list[dict], fmt: str) -> None:
    """``rows`` (dicts with the same keys) as a CSV at ``path``, floats written with ``fmt``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, list(rows[0]), lineterminator="\n")
        writer.writeheader()
        writer.writerows({k: format(v, fmt) if isinstance(v, float) else v for k, v in r.items()} for r in rows)


def split_rows(runs: Path) -> list[dict]:
    """Per run and eval step: true return, mean episode length (= survival, to within 1 step per
    episode that fell: its last, unhealthy step earns no bonus) and the rest (return - length)."""
    rows = []
    for method in METHODS:
        for run in sorted(runs.glob(f"ant_{method}_seed*")):
            seed = int(run.name.rsplit("seed", 1)[1])
            scalars = run / "logs" / "scalars" / "eval"
            ret, length = _scalars(scalars / "true_return.csv"), _scalars(scalars / "episode_length.csv")
            for step in sorted(ret):
                rows.append(
                    {"method": method, "seed": seed, "step": step, "true_return": ret[step],
                     "episode_length": length[step], "rest": ret[step] - length[step]}
                )  # fmt: skip
    return rows


def split(args) -> None:
    rows = split_rows(args.runs)
    if not rows:
        raise SystemExit(f"split: no ant_{{{','.join(METHODS)}}}_seed* runs in {args.runs}")
    if args.csv:
        _write_csv(args.csv, rows, ".1f")
    steps = [int(s) for s in args.steps.split(",")]
    print("| method | step | seeds | return (per seed) | survival = length | rest = return - length | return mean |"
          " survival mean | rest mean |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    for method in METHODS:
        for step in steps:
            group = [r for r in rows if r["method"] == method and r["step"] == step]
            if not group:
                continue
            cols = [[r[k] for r in group] for k in ("true_return", "episode_length", "rest")]
            cells = [" / ".join(f"{v:.0f}" for v in c) for c in cols]
            means = [f"{np.mean(c):.0f} +- {np.std(c):.0f}" for c in cols]
            seeds = " / ".join(str(r["seed"]) for r in group)
            print(f"| {method} | {step // 1000}k | {seeds} | " + " | ".join(cells + means) + " |")


# ---------------------------------------------------------------- 2. reward terms from stored steps
def reward_terms(data, max_episode_steps: int) -> dict[str, torch.Tensor]:
    """Per step of an :class:`EpisodeDataset` of Ant-v5: ``survive``, ``ctrl`` and ``contact`` (both
    as costs, >= 0) and ``forward = dense - survive + ctrl + contact`` (see the module docstring)."""
    obs, lengths = data.observation.double(), data.lengths
    last = lengths.cumsum(0) - 1
    contact_now = CONTACT_W * obs[:, CONTACT_SLICE].square().sum(-1)
    contact = torch.cat([contact_now[1:], contact_now[-1:]])  # the next step's observation ...
    contact[last] = contact_now[last]  # ... except at an episode's end, where none is stored
    survive = torch.ones_like(contact)
    survive[last[lengths < max_episode_steps]] = 0.0  # the episode fell: its last step is unhealthy
    ctrl = CTRL_W * data.action.double().square().sum(-1)
    forward = data.dense_reward.double() - survive + ctrl + contact
    return {"forward": forward, "survive": survive, "ctrl": ctrl, "contact": contact}


def _gym_episodes(episodes: int, seed: int, policy: str):
    """Episodes of gymnasium's Ant-v5 (its own 1000-step limit): stored as the trainer stores them
    (float32 observation -> float16, float16 action, float32 reward) and the info dict's terms."""
    import gymnasium as gym

    from torchrl_sors.rewards.offline import EpisodeDataset

    env = gym.make("Ant-v5")
    rng = np.random.default_rng(seed)
    obs_l, act_l, rew_l, lengths, info_l = [], [], [], [], []
    for e in range(episodes):
        obs, _ = env.reset(seed=seed + e)
        n = 0
        while True:
            a = rng.uniform(-1, 1, 8) if policy == "random" else np.zeros(8)
            a = a.astype(np.float32)
            next_obs, r, term, trunc, info = env.step(a)
            obs_l.append(obs.astype(np.float32))
            act_l.append(a)
            rew_l.append(np.float32(r))
            info_l.append([info[k] for k in ("reward_forward", "reward_survive", "reward_ctrl", "reward_contact")])
            obs, n = next_obs, n + 1
            if term or trunc:
                break
        lengths.append(n)
    env.close()

    def f16(x):
        return torch.from_numpy(np.stack(x).astype(np.float16).astype(np.float32))

    zeros = torch.zeros(len(rew_l))
    data = EpisodeDataset("ant", "Ant-v5", f16(obs_l), f16(act_l), torch.tensor(rew_l), zeros, torch.tensor(lengths))
    return data, torch.tensor(info_l, dtype=torch.float64) * torch.tensor([1.0, 1.0, -1.0, -1.0])  # costs >= 0


def _r(x: torch.Tensor, y: torch.Tensor) -> float:
    x, y = x.double(), y.double()
    if x.std() == 0 or y.std() == 0:
        return float("nan")
    return float(torch.corrcoef(torch.stack([x, y]))[0, 1])


def terms(args) -> None:
    rows = []
    for policy in ("random", "zero"):
        data, info = _gym_episodes(args.episodes, args.seed, policy)
        rec = reward_terms(data, 1000)
        last = data.lengths.cumsum(0) - 1
        inner = torch.ones(len(info), dtype=torch.bool)
        inner[last] = False
        for i, name in enumerate(("forward", "survive", "ctrl", "contact")):
            err = (rec[name] - info[:, i]).abs()
            row = {
                "policy": policy, "episodes": data.num_episodes, "steps": len(info), "term": name,
                "mean_abs_true": float(info[:, i].abs().mean()), "max_err": float(err.max()),
                "mean_err": float(err.mean()), "max_err_inner_steps": float(err[inner].max()),
                "r": _r(rec[name], info[:, i]),
            }  # fmt: skip
            rows.append(row)
            print(" ".join(f"{k}={v:.2e}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()))
    if args.csv:
        _write_csv(args.csv, rows, ".3g")


# ---------------------------------------------------------------- 3. the learned reward
def _centred(v: torch.Tensor, episode_id: torch.Tensor, n: int) -> torch.Tensor:
    v = v.double()
    sums = torch.zeros(n, dtype=torch.float64).index_add_(0, episode_id, v)
    return v - (sums / torch.bincount(episode_id, minlength=n).double())[episode_id]


def _constant_policy(action: torch.Tensor):
    def policy(td):
        return td.set("action", action.clone())

    return policy


def standing_states(env_cfg, seeds, episodes: int) -> tuple[torch.Tensor, list[tuple[int, int, float]]]:
    """Observations (float16-rounded, as stored) of zero-action episodes on ``make_env(env_cfg, seed)``,
    and per episode (seed, length, true return)."""
    from torchrl_sors.envs import make_env

    obs, info = [], []
    for seed in seeds:
        env = make_env(env_cfg, seed=seed)
        policy = _constant_policy(env.action_spec.zero())
        for _ in range(episodes):
            td = env.rollout(env_cfg.max_episode_steps, policy, break_when_any_done=True)
            obs.append(td["observation"].half().float())
            info.append((seed, td.numel(), td["next", "dense_reward"].sum().item()))
        env.close()
    return torch.cat(obs), info


def _reward_of(net, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    return net.reward(torch.cat([obs, action], -1)).reshape(-1).double()


def _percentile(value: float, population: torch.Tensor) -> float:
    return float((population < value).double().mean() * 100)


def reward(args) -> None:
    from omegaconf import OmegaConf

    from torchrl_sors.objectives.ranking import episode_returns
    from torchrl_sors.rewards.diagnostics import kendall_tau
    from torchrl_sors.rewards.offline import EpisodeDataset, train_offline
    from torchrl_sors.saved_config import load_saved

    torch.set_num_threads(args.threads)
    cfg, _ = load_saved(args.run / "config.yaml")
    env_cfg = OmegaConf.to_object(cfg.env)
    if args.max_episode_steps:
        env_cfg.max_episode_steps = args.max_episode_steps
    train, test = EpisodeDataset.load(args.data).split(args.held_out, seed=0)
    n_ep, eid = test.num_episodes, test.episode_id
    parts = reward_terms(test, args.data_max_steps)
    dense = test.dense_reward.double()
    targets = {"dense": dense, "forward": parts["forward"], "survive": parts["survive"], "neg_ctrl": -parts["ctrl"]}
    ep_forward = episode_returns(parts["forward"], eid, n_ep) / test.lengths.double()  # mean x-velocity
    top = ep_forward.argsort(descending=True)[: args.top]
    top_rows = torch.isin(eid, top)
    stand_obs, stand_info = standing_states(env_cfg, [int(s) for s in args.standing_seeds.split(",")], args.episodes)
    stand_len = [n for _, n, _ in stand_info]
    print(
        f"# held-out: {n_ep} episodes, {len(dense)} steps; top {args.top} by mean forward velocity: "
        f"{', '.join(f'{v:.2f}' for v in ep_forward[top].tolist())} m/s, lengths {test.lengths[top].tolist()}, "
        f"true returns {', '.join(f'{v:.0f}' for v in test.dense_returns[top].tolist())}"
    )
    print(
        f"# standing (zero action, seeds {args.standing_seeds}, {args.episodes} episode(s) each): lengths "
        f"{stand_len}, true returns {', '.join(f'{r:.1f}' for *_, r in stand_info)}"
    )
    true_ret = test.dense_returns
    stand_true = float(np.mean([r for *_, r in stand_info]))
    rng = torch.Generator().manual_seed(0)
    probe = stand_obs[:: args.probe_every]
    actions = torch.rand(args.actions, test.action.shape[1], generator=rng) * 2 - 1
    rows, steps = [], args.steps_per_round
    for seed in [int(s) for s in args.seeds.split(",")]:
        net_reward, _ = train_offline(train, "fp32", seed=seed, rounds=args.rounds, steps_per_round=steps)
        net = net_reward.reward_network
        with torch.no_grad():
            learned = net_reward.step_rewards(test.steps()).double()
            r_of = functools.partial(_reward_of, net)
            zero_a = torch.zeros(len(stand_obs), test.action.shape[1])
            stand = r_of(stand_obs, zero_a)
            at_zero = r_of(probe, zero_a[: len(probe)])
            grid = r_of(probe.repeat_interleave(len(actions), 0), actions.repeat(len(probe), 1)).reshape(len(probe), -1)
        net_reward.close()
        # projected gradient ascent on a from a = 0 at each probe state: a local maximum nearby?
        a = torch.zeros(len(probe), test.action.shape[1], requires_grad=True)
        opt = torch.optim.Adam([a], lr=0.05)
        for _ in range(args.ascent_steps):
            opt.zero_grad()
            (-r_of(probe, a).sum()).backward()
            opt.step()
            with torch.no_grad():
                a.clamp_(-1, 1)
        with torch.no_grad():
            ascent = r_of(probe, a)
        learned_ret = episode_returns(learned, eid, n_ep)
        stand_ret = float(stand.sum()) / len(stand_info)  # learned return of one standing episode
        row = {"seed": seed, "tau": kendall_tau(learned_ret, true_ret)}
        for name, target in targets.items():
            row[f"step_r_{name}"] = _r(learned, target)
            row[f"within_r_{name}"] = _r(_centred(learned, eid, n_ep), _centred(target, eid, n_ep))
        for name, target in targets.items():  # episode returns: survival's share shows here, not per step
            row[f"return_r_{name}"] = _r(learned_ret, episode_returns(target, eid, n_ep))
        row.update(
            {
                "learned_step_mean": float(learned.mean()),
                "learned_step_std": float(learned.std()),
                "standing_mean": float(stand.mean()),
                "standing_std": float(stand.std()),
                "standing_percentile": _percentile(float(stand.mean()), learned),
                "top_mean": float(learned[top_rows].mean()),
                "top_percentile_of_standing": _percentile(float(stand.mean()), learned[top_rows]),
                "standing_return_learned": stand_ret,
                "standing_return_rank_learned": _percentile(stand_ret, learned_ret),
                "standing_return_rank_true": _percentile(stand_true, true_ret),
                "probe_states": len(probe),
                "zero_action_mean": float(at_zero.mean()),
                "random_action_mean": float(grid.mean()),
                "random_best_minus_zero_mean": float((grid.max(1).values - at_zero).mean()),
                "states_some_random_action_beats_zero": float((grid.max(1).values > at_zero).double().mean()),
                "share_random_actions_beating_zero": float((grid > at_zero[:, None]).double().mean()),
                "ascent_minus_zero_mean": float((ascent - at_zero).mean()),
                "ascent_action_norm_mean": float(a.detach().norm(dim=-1).mean()),
            }
        )
        rows.append(row)
        print(" ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()), flush=True)
    if args.csv:
        _write_csv(args.csv, rows, ".4f")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("split", help="eval returns split into survival and the rest")
    p.add_argument("--runs", type=Path, default=RUNS)
    p.add_argument("--steps", default="100000,150000,200000")
    p.add_argument("--csv", type=Path)
    p = sub.add_parser("terms", help="reward terms reconstructed from stored steps against the info dict")
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--csv", type=Path)
    p = sub.add_parser("reward", help="the offline fp32 learned reward against the terms and at standing")
    p.add_argument("data", type=Path)
    p.add_argument("--run", type=Path, default=RUNS / "ant_sors_seed0", help="run whose EnvConfig to roll out")
    p.add_argument("--seeds", default="0,1,2,3,4")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--steps-per-round", type=int, default=100)
    p.add_argument("--held-out", type=float, default=0.3)
    p.add_argument("--data-max-steps", type=int, default=1000, help="the data's episode limit (Ant: 1000)")
    p.add_argument("--standing-seeds", default="0,1,2")
    p.add_argument("--episodes", type=int, default=1, help="zero-action episodes per standing seed")
    p.add_argument("--max-episode-steps", type=int, default=0, help="override the standing episodes' limit")
    p.add_argument("--top", type=int, default=5, help="held-out episodes of highest mean forward velocity")
    p.add_argument("--probe-every", type=int, default=10, help="every k-th standing state gets random actions")
    p.add_argument("--actions", type=int, default=256, help="random actions per probed standing state")
    p.add_argument("--ascent-steps", type=int, default=100)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--csv", type=Path)
    args = parser.parse_args(argv)
    {"split": split, "terms": terms, "reward": reward}[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
