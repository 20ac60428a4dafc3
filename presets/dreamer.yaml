# Overlay: Dreamer (Hafner et al., ICLR 2020), the flat RSSM baseline of Fig. 4.
#   skimo train --preset pendulum --preset dreamer              # its learning check
#   skimo train --preset maze --preset maze_near --preset dreamer
# No skills, no prior, no offline data: primitive actions (H = 1), an RSSM world model (deter 200,
# stoch 30) and a lambda-return actor-critic on 15 imagined steps, learned online from scratch
# (algorithm.md §10; the rolf Dreamer agent the SkiMo authors ran, rolf config/algo/dreamer.yaml:
# 100 updates of 50 windows x 50 steps every 500 env steps after 2,500 warm-up steps, learning
# rates 6e-4 / 8e-5 / 8e-5, grad clip 100, free nats 3, exploration noise 0.3).
# engine/dreamer.py's docstring has the losses; docs/methods.md the differences from rolf's.
overlay: true
applies_to: [maze, kitchen, misaligned_kitchen, pendulum]
description: "Dreamer (Fig. 4 flat baseline): an RSSM world model and a lambda-return actor-critic on imagined rollouts, primitive actions, no skills or prior (algorithm.md §10)."
model:
  low_level: primitive
  skill_horizon: 1
rl:
  algorithm: dreamer
  use_cem: false
  sac: false
  use_prior: false
  prior_reg_critic: false
  alpha: 0.0
  alpha_lr: 0.0
  target_divergence: null
  world_model_init: scratch
  policy_init: scratch
  policy_std: null
  warmup_policy: uniform
  warmup_steps: 2500          # warm_up_step
  env_steps_per_update: 500   # train_every
  minibatches_per_update: 100 # train_iter
  batch_size: 50              # batch_size 50 windows (of dreamer.sequence_length 50 steps)
  planning_horizon: 1         # (unused by Dreamer: its windows are dreamer.sequence_length long)
  gamma: 0.99
  grad_clip: 100.0
dreamer:
  deter_dim: 200
  stoch_dim: 30
  units: 400
  imagine_horizon: 15
  sequence_length: 50
  model_lr: 6.0e-4
  actor_lr: 8.0e-5
  critic_lr: 8.0e-5
  free_nats: 3.0
  kl_scale: 1.0
  lambda_: 0.95
  expl_noise: 0.3
per_preset:
  maze:
    model: {skill_dim: 2}
  kitchen:
    model: {skill_dim: 9}
  misaligned_kitchen:
    model: {skill_dim: 9}
  pendulum:
    model: {skill_dim: 1}
