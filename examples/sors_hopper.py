"""SORS on delayed Hopper in one screen: the five torchrl_sors pieces composed with TorchRL's SAC.

Run: python examples/sors_hopper.py [TOTAL_FRAMES]   (default 6000: about a minute on one core)
"""

import sys

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import Compose, DoubleToFloat, GymEnv, RewardSum, StepCounter, TransformedEnv
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate

from torchrl_sors import DelayedReward, PreferenceLoss, RewardEnsemble, RewardRelabel, TrajectoryPairSampler


def main(total_frames=6000, warmup=2000, reward_every=1000, reward_steps=100, sac_every=50, seed=0):
    torch.manual_seed(seed)
    env = TransformedEnv(GymEnv("Hopper-v5"), Compose(StepCounter(), DoubleToFloat(), DelayedReward(20), RewardSum()))
    env.set_seed(seed)
    n_act = env.action_spec.shape[-1]
    actor_net = torch.nn.Sequential(MLP(out_features=2 * n_act, num_cells=[256, 256]), NormalParamExtractor())
    actor = ProbabilisticActor(
        TensorDictModule(actor_net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"], spec=env.action_spec, distribution_class=TanhNormal,
    )  # fmt: skip
    qvalue = ValueOperator(MLP(out_features=1, num_cells=[256, 256]), in_keys=["observation", "action"])
    actor(env.reset()), qvalue(actor(env.reset()))  # initialise the lazy layers

    storage = LazyTensorStorage(total_frames)  # one storage for transitions and episodes
    sac_rb = TensorDictReplayBuffer(storage=storage, batch_size=100)
    pairs = TrajectoryPairSampler(num_pairs=10, num_members=4)
    pair_rb = TensorDictReplayBuffer(storage=storage, sampler=pairs, batch_size=pairs.num_pairs)
    reward_network = RewardEnsemble.from_env(env)
    sac_rb.append_transform(RewardRelabel(reward_network))  # fresh r_theta on every SAC batch

    pref_loss = PreferenceLoss(reward_network)
    reward_optim = torch.optim.AdamW(reward_network.parameters(), lr=1e-3, weight_decay=1e-5)
    sac_loss = SACLoss(actor, qvalue, num_qvalue_nets=2, action_spec=env.action_spec)
    sac_loss.set_keys(reward="learned_reward")  # SAC never sees the env reward
    sac_loss.make_value_estimator(gamma=0.99)
    sac_optim = torch.optim.Adam(sac_loss.parameters(), lr=3e-4)
    target_update = SoftUpdate(sac_loss, eps=0.995)

    stats = {"reward_updates": 0, "sac_updates": 0, "pair_accuracy": float("nan"), "episode_returns": []}
    collector = Collector(env, actor, frames_per_batch=sac_every, total_frames=total_frames)
    for frames, batch in enumerate(collector, start=1):
        frames *= sac_every
        sac_rb.extend(batch.reshape(-1))
        stats["episode_returns"] += batch["next", "episode_dense_reward"][batch["next", "done"]].tolist()
        if frames >= warmup and frames % reward_every == 0 and pairs.ready:
            for _ in range(reward_steps):
                out = pref_loss(pair_rb.sample())
                reward_optim.zero_grad()
                out["loss_preference"].backward()
                reward_optim.step()
                stats["reward_updates"] += 1
            stats["pair_accuracy"] = out["accuracy"].item()
        if stats["reward_updates"] and frames >= warmup:  # SAC starts after the first reward update
            for _ in range(sac_every):
                losses = sac_loss(sac_rb.sample())
                sac_optim.zero_grad()
                (losses["loss_actor"] + losses["loss_qvalue"] + losses["loss_alpha"]).backward()
                sac_optim.step()
                target_update.step()
                stats["sac_updates"] += 1
        collector.update_policy_weights_()
    collector.shutdown()
    stats.update(sac_loss=sac_loss, sac_rb=sac_rb)
    return stats


if __name__ == "__main__":
    torch.set_num_threads(1)
    s = main(int(sys.argv[1]) if len(sys.argv) > 1 else 6000)
    print(f"reward updates {s['reward_updates']}, SAC updates {s['sac_updates']}")
    print(f"pair accuracy of the last reward update: {s['pair_accuracy']:.2f}")
    print(f"last 5 training episodes, true return: {[round(r, 1) for r in s['episode_returns'][-5:]]}")
