# Overlay: switch every paper-vs-official difference (algorithm.md §8) to the behaviour of the
# official code (clvrai/skimo + youngwoon/robot-learning@skimo). Stack it on any base preset:
#   skimo presets show maze --preset official
overlay: true
description: "The official code's behaviour wherever it differs from Table 2 / Algorithms 1-3."
model:
  state_encoder_layers: 2       # §8 #1: encoder hidden_dims [] -> 2 Linear layers
  obs_decoder_layers: 3         # §8 #2: decoder with 2 hidden layers
rl:
  reward_value_terms: official  # §8 #7-8: extra unweighted terms, reward weight x0.5
  actor_objective: h0           # §8 #14: Q at h_0 for all N terms
  warmup_update_burst: true     # §8 #22: extra mini-batches at the first update
  refit_obs_decoder: false      # logs only: the official code never refits O downstream
cem:
  init_std: 2.0                 # §8 #9
  warm_start: true              # §8 #10
  std_schedule: lower_bound     # §8 #11: 0.5 -> 0.01 is the lower bound, upper clamp 2
  std_clamp_max: 2.0
  action_selection: elite       # §8 #12
  eval_selection: elite         # §4.5: in evaluation the elite is still drawn (no noise)
per_preset:
  maze:
    cem:
      std_decay_steps: 1000000      # §8 #4
      horizon_decay_steps: 1000000  # §8 #5
  kitchen:
    pretrain: {num_skills: 10}      # §8 #3: n_skill not overridden for kitchen
    rl: {planning_horizon: 10}
  misaligned_kitchen:
    pretrain: {num_skills: 10}
    rl: {planning_horizon: 10}
