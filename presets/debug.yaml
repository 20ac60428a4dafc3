# Overlay: shrink every size and budget so a whole pipeline runs in about a minute on a CPU.
# For tests and quick looks only; the numbers it produces mean nothing.
overlay: true
description: "Tiny networks and budgets for tests and quick looks (minutes on a laptop CPU)."
model:
  hidden_dim: 32
  state_embed_dim: 32
  skill_encoder_hidden_dim: 32
  kl_samples: 8
pretrain:
  batch_size: 32
  minibatches_per_step: 1
  steps: 50
  log_every: 10
  val_every: 25
  checkpoint_every: 25
  log_windows: 2
rl:
  batch_size: 16
  minibatches_per_update: 2
  warmup_steps: 500
  env_steps_per_update: 250
  total_steps: 2000
  eval_every: 1000
  checkpoint_every: 1000
  plan_log_every: 500
  log_rotate_steps: 1500
cem:
  iterations: 2
  num_samples: 32
  num_policy_trajs: 4
  num_elites: 8
  std_decay_steps: 2000
  horizon_decay_steps: 2000
eval:
  episodes: 2
  render_size: 128
per_preset:
  maze:
    env: {episode_length: 300}
