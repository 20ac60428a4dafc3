# SkiMo on the 40x40 Maze: the Maze column of Table 2 plus appendix C.3.
name: maze
description: "Maze (40x40 point maze): reach the goal from the start region (Table 2, Maze column)."
seed: 0
env:
  kind: maze
  gym_id: skimo/Maze-v0
  dataset: maze
  obs_dim: 4
  action_dim: 2
  episode_length: 2000
  goal: [18.0, 8.0]        # appendix C.3; overlays maze_near (16, 24), maze_mid (18, 18)
  start: [10.0, 24.0]
  start_range: 2.0
  tasks: ["reach goal (18, 8) within radius 2.0, starting from (10, 24) + U(-2, 2)^2"]
  reward: "100 on reaching the goal (the episode then terminates), 0 otherwise"
  state_normalization: true
  reward_scale: 1.0
model:
  num_layers: 5
  activation: elu
  hidden_dim: 128
  state_embed_dim: 128
  skill_dim: 10
  skill_horizon: 10
  skill_encoder: mlp
  skill_encoder_hidden_dim: 128
pretrain:
  batch_size: 512
  minibatches_per_step: 5
  num_skills: 10
  lr: 1.0e-3
  encoder_kl_coef: 1.0e-4
  recon_coef: 1.0
  consistency_coef: 2.0
  bc_coef: 2.0
  rho: 0.5
  prior_coef: 1.0
rl:
  model_lr: 1.0e-3
  actor_lr: 1.0e-3
  planning_horizon: 10
  batch_size: 128
  minibatches_per_update: 10
  alpha: 1.0
  alpha_lr: 3.0e-4
  target_divergence: 3.0
  warmup_steps: 50000
  env_steps_per_update: 500
  buffer_size: 1000000
  target_update_freq: 2
  target_tau: 0.01
  gamma: 0.99
  reward_coef: 0.5
  value_coef: 0.1
  total_steps: 2000000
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
