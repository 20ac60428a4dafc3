# Pendulum-v1 (Gymnasium classic control): the flat methods' learning check (issue 27 item 2).
# Not a task of the paper. It has no offline data and no skills: the preset is TD-MPC (the flat
# model-based baseline of Fig. 4) with the official TD-MPC settings (SkiMo's config/algo/tdmpc.yaml,
# the rolf tdmpc_agent the SkiMo authors ran; algorithm.md §10), acting on the torque rescaled to
# [-1, 1].
#   skimo train --preset pendulum --steps 20000
name: pendulum
description: "Pendulum-v1 swing-up with TD-MPC (flat, no skills): the flat methods' learning check, not a task of the paper."
seed: 0
env:
  kind: control
  gym_id: Pendulum-v1
  dataset: none            # no offline data: nothing is pre-trained
  obs_dim: 3
  action_dim: 1
  episode_length: 200      # Gymnasium's time limit
  tasks: ["swing the pendulum up and keep it upright (Gymnasium Pendulum-v1)"]
  reward: "dense, each step -(theta^2 + 0.1 thetadot^2 + 0.001 torque^2), in [-16.3, 0]"
  state_normalization: false
  reward_scale: 1.0
model:
  low_level: primitive     # z is the action (H = 1), algorithm.md §10
  skill_horizon: 1
  skill_dim: 1
  num_layers: 3            # TD-MPC: [num_units] * 2 hidden layers = 3 Linear layers
  activation: elu
  hidden_dim: 512          # num_units 512
  state_embed_dim: 50      # state_dim 50
  state_encoder_layers: 2  # ob -> 256 -> elu -> 50 in TD-MPC (ours: ob -> 512 -> elu -> 50)
  skill_encoder: mlp       # (unused: no skills)
  skill_encoder_hidden_dim: 32
pretrain:                  # nothing is pre-trained (required fields; the RL optimisers read adam_eps)
  adam_eps: 1.0e-7
  num_skills: 1
  batch_size: 1
  lr: 1.0e-3
  encoder_kl_coef: 0.0
  recon_coef: 0.0
  consistency_coef: 0.0
  bc_coef: 0.0
  rho: 0.5
  prior_coef: 0.0
rl:
  grad_clip: 10.0          # TD-MPC grad_clip
  model_lr: 1.0e-3
  actor_lr: 1.0e-3
  planning_horizon: 5      # horizon 5
  batch_size: 512
  minibatches_per_update: 500   # train_steps 500 per train_every 500: one update per env step
  env_steps_per_update: 500
  alpha: 0.0               # no prior
  alpha_lr: 0.0
  target_divergence: null
  use_prior: false
  warmup_steps: 5000       # warm_up_step, uniform random actions, then a 5,000-update burst
  warmup_policy: uniform
  buffer_size: 1000000
  target_update_freq: 2
  target_tau: 0.01         # target_update_tau 0.99 kept
  gamma: 0.99
  rho: 0.5
  consistency_coef: 2.0
  reward_coef: 0.5
  value_coef: 0.1
  reward_value_terms: paper        # rho-weighted rollout terms only, lambda_R 0.5 (TD-MPC)
  actor_objective: latent_rollout  # TD-MPC's actor on the detached model latents
  world_model_init: scratch
  policy_init: scratch
  policy_std: 0.05                 # actor(z, min_std)
  td_done_mask: false              # TD-MPC bootstraps through every transition
  total_steps: 100000
  eval_every: 5000
  eval_episodes: 5
  checkpoint_every: 10000
  plan_log_every: 5000
cem:
  iterations: 6
  num_samples: 512
  num_policy_trajs: 25
  num_elites: 64
  momentum: 0.1
  temperature: 0.5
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
