# SkiMo on Mis-aligned Kitchen: the FrankaKitchen column of Table 2 plus appendix C.3 (its own task order).
name: misaligned_kitchen
description: "Mis-aligned Kitchen: microwave, light switch, slide cabinet, hinge cabinet in order (Table 2, FrankaKitchen column)."
seed: 0
env:
  kind: misaligned_kitchen
  gym_id: skimo/MisalignedKitchen-v0
  dataset: kitchen
  obs_dim: 30
  action_dim: 9
  episode_length: 280
  tasks: [microwave, light switch, slide cabinet, hinge cabinet]
  reward: "1 per subtask completed in the listed order; the episode ends when all four are done"
  state_normalization: false
  reward_scale: 1.0
model:
  num_layers: 5
  activation: elu
  hidden_dim: 128
  state_embed_dim: 256
  skill_dim: 10
  skill_horizon: 10
  skill_encoder: lstm
  skill_encoder_hidden_dim: 128
pretrain:
  batch_size: 512
  minibatches_per_step: 5
  num_skills: 3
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
  planning_horizon: 3
  batch_size: 256
  minibatches_per_update: 10
  alpha: 0.5
  alpha_lr: 0.0
  target_divergence: null
  warmup_steps: 5000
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
  std_decay_steps: 25000
  horizon_decay_steps: 25000
