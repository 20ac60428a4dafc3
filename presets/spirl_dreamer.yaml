# Overlay: SPiRL+Dreamer (Fig. 4 hybrid baseline) in this engine.
#   skimo pretrain --preset maze --preset spirl            # the SPiRL skills and prior (shared)
#   skimo train --preset maze --preset maze_near --preset spirl_dreamer
# Frozen SPiRL skills and prior; an RSSM world model (deter 200, stoch 30) learned online over
# skill transitions, a Dreamer actor-critic with lambda-returns (0.95) over 5 imagined skills and
# a fixed alpha = 1e-2 prior KL (algorithm.md §10; the official spirl_dreamer_agent.py and
# config/algo/spirl_dreamer.yaml: windows of 15 skills, batch 256, one update every 50 env steps
# after 5,000 warm-up steps, learning rates 6e-4 / 8e-5 / 8e-5, grad clip 100, noise 0.3).
overlay: true
applies_to: [maze, kitchen, misaligned_kitchen]
description: "SPiRL+Dreamer (Fig. 4 hybrid): frozen SPiRL skills and prior, an RSSM world model and lambda-return actor-critic over imagined skills, fixed alpha 1e-2 prior KL (algorithm.md §10)."
pretrain:                     # the SPiRL pre-training (presets/spirl.yaml): skills and prior only
  joint_training: false
  recon_coef: 0.0
  consistency_coef: 0.0
rl:
  algorithm: dreamer
  use_cem: false
  sac: false
  use_prior: true
  prior_reg_critic: false
  alpha: 0.01                 # fixed_alpha 1e-2 (§10)
  alpha_lr: 0.0
  target_divergence: null
  world_model_init: scratch
  policy_init: scratch
  policy_std: null
  warmup_policy: prior        # prior_act: warm-up skills from the frozen SPiRL prior
  warmup_steps: 5000
  env_steps_per_update: 50    # train_every 50
  minibatches_per_update: 1   # train_iter 1
  batch_size: 256             # meta_batch_size
  planning_horizon: 1         # (unused by Dreamer)
  gamma: 0.99
  grad_clip: 100.0
dreamer:
  deter_dim: 200
  stoch_dim: 30
  units: 400
  imagine_horizon: 5          # "over 5 imagined skills" (§10)
  sequence_length: 15         # meta_batch_length 15
  model_lr: 6.0e-4
  actor_lr: 8.0e-5
  critic_lr: 8.0e-5
  free_nats: 3.0
  kl_scale: 1.0
  lambda_: 0.95
  expl_noise: 0.3
