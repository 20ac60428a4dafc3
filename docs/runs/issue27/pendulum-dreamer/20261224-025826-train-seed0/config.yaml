name: pendulum
description: 'Pendulum-v1 swing-up with TD-MPC (flat, no skills): the flat methods''
  learning check, not a task of the paper.'
overlays:
- dreamer
seed: 0
env:
  kind: control
  gym_id: Pendulum-v1
  dataset: none
  obs_dim: 3
  action_dim: 1
  episode_length: 200
  tasks:
  - swing the pendulum up and keep it upright (Gymnasium Pendulum-v1)
  reward: dense, each step -(theta^2 + 0.1 thetadot^2 + 0.001 torque^2), in [-16.3,
    0]
  state_normalization: false
  goal: null
  start: null
  start_range: null
  reward_scale: 1.0
model:
  num_layers: 3
  activation: elu
  hidden_dim: 512
  state_embed_dim: 50
  skill_dim: 1
  skill_horizon: 1
  low_level: primitive
  dynamics: skill
  skill_encoder: mlp
  skill_encoder_hidden_dim: 32
  state_encoder_layers: 2
  obs_decoder_layers: 5
  low_level_encoder: separate
  mean_bound: 5.0
  log_std_min: -10.0
  log_std_max: 2.0
  kl_samples: 100
  max_divergence: 100.0
pretrain:
  batch_size: 1
  minibatches_per_step: 5
  steps: 200000
  num_skills: 1
  lr: 0.001
  separate_lr: 0.001
  encoder_kl_coef: 0.0
  recon_coef: 0.0
  consistency_coef: 0.0
  bc_coef: 0.0
  rho: 0.5
  prior_coef: 0.0
  joint_training: true
  grad_clip: 100.0
  adam_eps: 1.0e-07
  target_update_freq: 2
  target_tau: 0.01
  val_fraction: 0.01
  log_every: 100
  val_every: 500
  checkpoint_every: 5000
  checkpoint_minutes: 10.0
  log_windows: 4
rl:
  model_lr: 0.001
  actor_lr: 0.001
  planning_horizon: 1
  batch_size: 16
  minibatches_per_update: 100
  alpha: 0.0
  alpha_lr: 0.0
  target_divergence: null
  warmup_steps: 2500
  env_steps_per_update: 500
  buffer_size: 1000000
  target_update_freq: 2
  target_tau: 0.01
  gamma: 0.99
  rho: 0.5
  consistency_coef: 2.0
  reward_coef: 0.5
  value_coef: 0.1
  reward_value_terms: paper
  actor_objective: latent_rollout
  prior_reg_critic: false
  grad_clip: 100.0
  algorithm: dreamer
  world_model_init: scratch
  policy_init: scratch
  use_prior: false
  policy_std: null
  td_done_mask: false
  warmup_policy: uniform
  freeze_model: false
  use_cem: false
  sac: false
  sac_critic_hidden_dim: null
  sac_critic_layers: null
  warmup_update_burst: true
  refit_obs_decoder: true
  total_steps: 20000
  eval_every: 2500
  eval_episodes: 5
  checkpoint_every: 2500
  checkpoint_minutes: 10.0
  plan_log_every: 5000
  log_env_steps: true
  log_rotate_steps: 250000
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
  std_schedule: lower_bound
  std_clamp_max: 2.0
  init_std: 2.0
  warm_start: true
  action_selection: elite
  eval_selection: elite
  clamp: 1.0
eval:
  episodes: 10
  render_size: 256
  video_fps: 30
dreamer:
  deter_dim: 100
  stoch_dim: 30
  units: 200
  embed_dim: 128
  encoder_hidden: 128
  free_nats: 3.0
  kl_scale: 1.0
  lambda_: 0.95
  imagine_horizon: 15
  sequence_length: 50
  model_lr: 0.0006
  actor_lr: 8.0e-05
  critic_lr: 8.0e-05
  expl_noise: 0.3
