# Overlay: SPiRL (Pertsch et al., CoRL 2020) as the SkiMo paper ran it for Fig. 4, in this engine.
#   skimo pretrain --preset maze --preset spirl        # skills + prior, no model
#   skimo train --preset maze --preset maze_near --preset spirl
# The stand-in of ../shared/docs/algorithm.md §10: pre-training with joint_training false and
# lambda_O = lambda_L = 0 (skills and prior only), then prior-regularised SAC in skill space
# (rl.sac: SkiMo+SAC's learner) with pi initialised from the prior and alpha tuned towards a
# target divergence. Where §10 is silent, the SPiRL values the SkiMo authors used (their
# spirl_agent.py maze_configs / kitchen_configs, SPiRL's base config; docs/analysis/spirl_reference.md).
# The skills are SkiLD's "improved SPiRL" ones (the authors' reply on clvrai/skimo issue #2): a
# closed-loop decoder pi^L(a | s, z) and a skill encoder that sees the states, as SkiMo's own.
overlay: true
applies_to: [maze, kitchen, misaligned_kitchen]
description: "SPiRL (Fig. 4 baseline): skills and prior pre-trained without the model, then prior-regularised SAC in skill space (algorithm.md §10; SPiRL's SAC settings as the SkiMo authors ran it)."
pretrain:
  joint_training: false   # algorithm.md §10: skills and prior only, three separate optimisers
  recon_coef: 0.0         # lambda_O = 0: no observation decoder
  consistency_coef: 0.0   # lambda_L = 0: no skill dynamics
rl:
  sac: true               # prior-regularised SAC in skill space (SkiMo+SAC's learner, §10)
  use_cem: false
  prior_reg_critic: true  # -alpha KL(pi || prior) in the TD target (SPiRL's prior_sac_agent)
  planning_horizon: 1     # one-skill transitions
  actor_lr: 3.0e-4        # SPiRL: policy, critic and alpha learning rates 3e-4
  model_lr: 3.0e-4        # (SkiMo+SAC's model optimiser trains the critic)
  alpha: 1.0              # SPiRL: alpha starts at 1 (log alpha 0), tuned
  alpha_lr: 3.0e-4
  target_tau: 0.005       # SPiRL's soft target update, every update
  target_update_freq: 1
  gamma: 0.99
  env_steps_per_update: 10  # one gradient step per skill (n_steps_per_update 1, high-level steps)
  minibatches_per_update: 1
  warmup_steps: 50000       # warm_up_step 5000 high-level steps of H = 10 (SkiMo's config/algo/spirl.yaml)
  sac_critic_hidden_dim: 256
per_preset:
  maze:
    rl: {target_divergence: 10.0, batch_size: 128, buffer_size: 100000, sac_critic_layers: 2}
  kitchen:
    rl: {target_divergence: 5.0, batch_size: 256, sac_critic_layers: 5}
  misaligned_kitchen:
    rl: {target_divergence: 5.0, batch_size: 256, sac_critic_layers: 5}
