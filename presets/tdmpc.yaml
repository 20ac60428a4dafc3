# Overlay: TD-MPC (Hansen et al., ICML 2022), the flat model-based baseline of Fig. 4.
#   skimo train --preset maze --preset maze_near --preset tdmpc
#   skimo train --preset pendulum                  # its learning check (the base preset is TD-MPC)
# No skills, no prior, no offline data: primitive actions (H = 1), every network learned online
# from scratch (algorithm.md §10). Settings: SkiMo's config/algo/tdmpc.yaml (the rolf TD-MPC agent
# the SkiMo authors ran): horizon 5, batch 512, 500 updates per 500 env steps, 5,000 warm-up steps
# of uniform random actions and then a 5,000-update burst, min std 0.05, grad clip 10, 512 units,
# 50-d latent. docs/methods.md lists where ours differs from rolf's.
overlay: true
applies_to: [maze, kitchen, misaligned_kitchen, pendulum]
description: "TD-MPC (Fig. 4 flat baseline): no skills, no prior, no offline data; a latent model, critic and policy learned online on primitive actions, planning with CEM (algorithm.md §10)."
model:
  low_level: primitive
  skill_horizon: 1
  num_layers: 3            # [512, 512] hidden = 3 Linear layers
  hidden_dim: 512
  state_embed_dim: 50
  state_encoder_layers: 2
rl:
  grad_clip: 10.0          # TD-MPC grad_clip
  model_lr: 1.0e-3
  actor_lr: 1.0e-3
  planning_horizon: 5
  batch_size: 512
  minibatches_per_update: 500
  env_steps_per_update: 500
  alpha: 0.0
  alpha_lr: 0.0
  target_divergence: null
  use_prior: false
  prior_reg_critic: false
  warmup_steps: 5000
  warmup_policy: uniform
  target_update_freq: 2
  target_tau: 0.01
  gamma: 0.99
  rho: 0.5
  consistency_coef: 2.0
  reward_coef: 0.5
  value_coef: 0.1
  reward_value_terms: paper
  actor_objective: latent_rollout
  world_model_init: scratch
  policy_init: scratch
  policy_std: 0.05
  td_done_mask: false
  use_cem: true
  sac: false
cem:
  max_std: 0.5
  min_std: 0.05
  std_decay_steps: 25000
  horizon_decay_steps: 25000
  init_std: 2.0
  std_clamp_max: 2.0
  warm_start: true
  action_selection: elite
  eval_selection: elite
  clamp: 1.0
per_preset:
  maze:
    model: {skill_dim: 2}
  kitchen:
    model: {skill_dim: 9}
  misaligned_kitchen:
    model: {skill_dim: 9}
  pendulum:
    model: {skill_dim: 1}
