# Overlay: SPiRL+TD-MPC (Fig. 4 hybrid baseline) in this engine.
#   skimo pretrain --preset maze --preset spirl            # the SPiRL skills and prior (shared)
#   skimo train --preset maze --preset maze_near --preset spirl_tdmpc
# Frozen SPiRL skills and prior; a TD-MPC model (E, D, R, Q) and policy trained from scratch
# online in skill space, planning with CEM (algorithm.md §10; the official spirl_tdmpc_agent.py
# and config/algo/spirl_tdmpc.yaml). §10's stand-in: "a SkiMo run with lambda_L = lambda_O = 0 in
# pre-training and E, D, R, Q, pi re-initialised randomly at the start of RL" -- so the model has
# SkiMo's Table 2 sizes, not the official 512 units / 50-d state (docs/methods.md lists this and
# the other differences).
overlay: true
applies_to: [maze, kitchen, misaligned_kitchen]
description: "SPiRL+TD-MPC (Fig. 4 hybrid): frozen SPiRL skills and prior, a TD-MPC model and policy learned from scratch in skill space (algorithm.md §10)."
pretrain:                 # the SPiRL pre-training (presets/spirl.yaml): skills and prior only
  joint_training: false
  recon_coef: 0.0
  consistency_coef: 0.0
rl:
  grad_clip: 10.0          # TD-MPC grad_clip
  world_model_init: scratch       # "a TD-MPC model trained from scratch during RL" (§10)
  policy_init: scratch            # "the policy is not initialised from the prior" (§10)
  warmup_policy: prior            # warm-up skills from the frozen SPiRL prior (prior_act)
  use_prior: true
  alpha: 1.0                      # "the actor gets a fixed alpha = 1 prior KL" (§10)
  alpha_lr: 0.0
  target_divergence: null
  prior_reg_critic: false
  policy_std: 0.05                # TD-MPC's actor: TanhNormal(mean, min_std)
  td_done_mask: false             # "the TD target has no done mask" (§10)
  reward_value_terms: paper       # TD-MPC's rho-weighted rollout terms, lambda_R 0.5
  actor_objective: latent_rollout # TD-MPC's actor on the detached model latents
  planning_horizon: 5             # "planning horizon 5" (§10)
  batch_size: 256                 # meta_batch_size
  env_steps_per_update: 500       # train_every 500, train_steps 500 (config/algo/spirl_tdmpc.yaml)
  minibatches_per_update: 500
  warmup_steps: 5000              # warm_up_step
  target_update_freq: 2
  target_tau: 0.01
  model_lr: 1.0e-3
  actor_lr: 1.0e-3
  use_cem: true
  sac: false
cem:                              # TD-MPC's CEM (config/algo/spirl_tdmpc.yaml)
  max_std: 0.5
  min_std: 0.05
  std_decay_steps: 25000
  horizon_decay_steps: 25000
  init_std: 2.0
  std_clamp_max: 2.0
  warm_start: true
  action_selection: elite
  eval_selection: elite
