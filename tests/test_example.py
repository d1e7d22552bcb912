import importlib.util
from pathlib import Path

import torch

EXAMPLE = Path(__file__).parents[1] / "examples" / "sors_hopper.py"


def load_example():
    spec = importlib.util.spec_from_file_location("sors_hopper_example", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_end_to_end_example_runs_reward_and_sac_updates_on_learned_reward():
    stats = load_example().main(total_frames=700, warmup=500, reward_every=100, reward_steps=5)
    assert stats["reward_updates"] == 3 * 5  # at frames 500, 600 and 700
    assert stats["sac_updates"] == 50 * (700 - 500) // 50 + 50  # every 50 frames from the first reward update
    sac_loss, batch = stats["sac_loss"], stats["sac_rb"].sample()
    assert ("next", "learned_reward") in sac_loss.in_keys and ("next", "reward") not in sac_loss.in_keys

    def q_loss(td):
        torch.manual_seed(0)
        return sac_loss(td.clone())["loss_qvalue"].item()

    base = q_loss(batch)
    env_reward_changed = batch.clone().set(("next", "reward"), batch["next", "reward"] + 100.0)
    learned_changed = batch.clone().set(("next", "learned_reward"), batch["next", "learned_reward"] + 100.0)
    assert q_loss(env_reward_changed) == base  # SAC ignores the env (delayed) reward
    assert q_loss(learned_changed) != base  # and consumes the learned one
