# agent=sac: the learner (torchrl_sors.config.Agent). Other agent.* keys (the shared schedule) keep their defaults.
name: sac
