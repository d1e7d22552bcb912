# reward=rrd: what the agent learns from (torchrl_sors.config.RewardSource). Other reward.* keys keep their defaults.
source: rrd
