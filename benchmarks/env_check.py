"""What the delayed gymnasium -v5 tasks are, measured, for comparing them with the paper's gym -v3 ones.

Usage::

    python benchmarks/env_check.py [--envs ant humanoid swimmer] [--episodes 20] [--steps 3000]

For each env config in ``conf/env/`` this prints, from uniformly random actions (seed 0):

- the observation and action sizes, and gymnasium's ``observation_structure`` (which parts the
  observation holds: -v5 drops the world body's always-zero entries that -v3 had);
- episode lengths (median, min, max over ``--episodes`` episodes) and, per step, the survival bonus
  and the contact cost, the two reward terms whose -v5 definitions differ from -v3;
- the share of the observation's contact-force (``cfrc_ext``) entries that are non-zero (gym -v3
  under mujoco-py 2.x reported all of them as 0: openai/gym#1541);
- through the trainer's own env (``make_env``: ``DelayedReward`` on ``"reward"``, dense on
  ``"dense_reward"``) over ``--steps`` steps: how many steps pay a delayed reward, and the largest
  gap between an episode's delayed and dense returns (the delay moves reward, never loses it).

Nothing is trained; a few seconds per env. Not a speed benchmark.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from omegaconf import OmegaConf

from torchrl_sors.config import EnvConfig
from torchrl_sors.envs.delayed_mujoco import make_env

CONF = Path(__file__).resolve().parents[1] / "conf" / "env"


def random_episodes(env_id: str, episodes: int) -> dict:
    env = gym.make(env_id)
    env.action_space.seed(0)
    structure = env.unwrapped.observation_structure
    contacts = slice(env.observation_space.shape[0] - structure.get("cfrc_ext", 0), None)
    lengths, nonzero, contact_cost, survive, n = [], [], [], [], 0
    env.reset(seed=0)
    while len(lengths) < episodes:
        obs, _, terminated, truncated, info = env.step(env.action_space.sample())
        n += 1
        if structure.get("cfrc_ext", 0):
            nonzero.append(np.mean(obs[contacts] != 0))
        contact_cost.append(-info.get("reward_contact", 0.0))
        survive.append(info.get("reward_survive", 0.0))
        if terminated or truncated:
            lengths.append(n)
            n = 0
            env.reset()
    return {
        "obs": env.observation_space.shape[0],
        "act": env.action_space.shape[0],
        "structure": structure,
        "max_steps": env.spec.max_episode_steps,
        "lengths": lengths,
        "contact_nonzero": float(np.mean(nonzero)) if nonzero else None,
        "contact_cost": float(np.mean(contact_cost)),
        "survive": float(np.mean(survive)),
    }


def delayed_rollout(cfg: EnvConfig, steps: int) -> dict:
    env = make_env(cfg, seed=0)
    torch.manual_seed(0)
    td = env.rollout(steps, break_when_any_done=False)
    done = td["next", "done"].squeeze(-1)
    delayed = td["next", "reward"].squeeze(-1).double()
    dense = td["next", "dense_reward"].squeeze(-1).double()
    episodes = int(done.sum())
    # index of each step's episode; steps after the last finished episode are left out
    episode = torch.cat([torch.zeros(1, dtype=torch.long), done.long().cumsum(0)[:-1]])
    finished = episode < episodes
    gap = torch.zeros(episodes, dtype=torch.float64).index_add_(0, episode[finished], (delayed - dense)[finished])
    paid = int((delayed != 0).sum())
    return {"episodes": episodes, "paid_steps": paid, "steps": steps, "max_gap": float(gap.abs().max())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", nargs="+", default=["ant", "humanoid", "swimmer"], help="names in conf/env/")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--steps", type=int, default=3000)
    args = parser.parse_args()
    for name in args.envs:
        path = CONF / f"{name}.yaml"
        if not path.exists():
            valid = sorted(p.stem for p in CONF.glob("*.yaml"))
            raise SystemExit(f"--envs: no env config {name!r}; valid: {valid}")
        cfg = EnvConfig(**OmegaConf.to_container(OmegaConf.load(path)))
        r = random_episodes(cfg.id, args.episodes)
        d = delayed_rollout(cfg, args.steps)
        lengths = r["lengths"]
        print(f"{cfg.id}: obs {r['obs']}, act {r['act']}, max episode steps {r['max_steps']}, delay {cfg.delay}")
        print(f"  observation_structure {r['structure']}")
        contact = "n/a" if r["contact_nonzero"] is None else f"{r['contact_nonzero']:.3f}"
        print(
            f"  random actions, {len(lengths)} episodes: length median {np.median(lengths):.0f} "
            f"(min {min(lengths)}, max {max(lengths)}); per step survive {r['survive']:.3f}, "
            f"contact cost {r['contact_cost']:.4f}; non-zero contact-force entries {contact}"
        )
        print(
            f"  make_env, {d['steps']} steps: {d['episodes']} episodes, {d['paid_steps']} steps pay a delayed reward, "
            f"max |delayed - dense| episode return {d['max_gap']:.1e}"
        )


if __name__ == "__main__":
    main()
