name: maze
description: 'Maze (40x40 point maze): reach the goal from the start region (Table
  2, Maze column).'
overlays:
- maze_mid
seed: 1
env:
  kind: maze
  gym_id: skimo/Maze-v0
  dataset: maze
  obs_dim: 4
  action_dim: 2
  episode_length: 2000
  tasks:
  - reach goal (18, 18) within radius 2.0, starting from (10, 24) + U(-2, 2)^2
  reward: 100 on reaching the goal (the episode then terminates), 0 otherwise
  state_normalization: true
  goal:
  - 18.0
  - 18.0
  start:
  - 10.0
  - 24.0
  start_range: 2.0
  reward_scale: 1.0
model:
  num_layers: 5
  activation: elu
  hidden_dim: 128
  state_embed_dim: 128
  skill_dim: 10
  skill_horizon: 10
  low_level: skills
  skill_decoder: closed_loop
  dynamics: skill
  skill_encoder: mlp
  skill_encoder_hidden_dim: 128
  state_encoder_layers: 5
  obs_decoder_layers: 5
  low_level_encoder: separate
  mean_bound: 5.0
  log_std_min: -10.0
  log_std_max: 2.0
  kl_samples: 100
  max_divergence: 100.0
pretrain:
  batch_size: 512
  minibatches_per_step: 5
  steps: 200000
  num_skills: 10
  lr: 0.001
  separate_lr: 0.001
  encoder_kl_coef: 0.0001
  recon_coef: 1.0
  consistency_coef: 2.0
  bc_coef: 2.0
  rho: 0.5
  prior_coef: 1.0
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
  planning_horizon: 10
  batch_size: 128
  minibatches_per_update: 10
  alpha: 1.0
  alpha_lr: 0.0003
  target_divergence: 3.0
  warmup_steps: 50000
  env_steps_per_update: 500
  buffer_size: 1000000
  target_update_freq: 2
  target_tau: 0.01
  gamma: 0.99
  rho: 0.5
  consistency_coef: 2.0
  reward_coef: 0.5
  value_coef: 0.1
  reward_value_terms: official
  actor_objective: h0
  prior_reg_critic: false
  grad_clip: null
  algorithm: skimo
  world_model_init: pretrained
  policy_init: prior
  use_prior: true
  policy_std: null
  td_done_mask: true
  warmup_policy: policy
  freeze_model: false
  use_cem: true
  sac: false
  sac_critic_hidden_dim: null
  sac_critic_layers: null
  warmup_update_burst: true
  refit_obs_decoder: true
  total_steps: 300000
  eval_every: 25000
  eval_episodes: 1
  checkpoint_every: 25000
  checkpoint_minutes: 10.0
  plan_log_every: 10000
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
  min_std: 0.01
  std_decay_steps: 100000
  horizon_decay_steps: 100000
  std_schedule: lower_bound
  std_clamp_max: 2.0
  init_std: 1.0
  warm_start: false
  action_selection: gaussian
  eval_selection: elite
  clamp: 0.999
eval:
  episodes: 10
  render_size: 256
  video_fps: 30
dreamer:
  deter_dim: 200
  stoch_dim: 30
  units: 400
  embed_dim: 256
  encoder_hidden: 256
  free_nats: 3.0
  kl_scale: 1.0
  lambda_: 0.95
  imagine_horizon: 15
  sequence_length: 50
  model_lr: 0.0006
  actor_lr: 8.0e-05
  critic_lr: 8.0e-05
  expl_noise: 0.3
