# Overlay: our earlier readings of the places where the appendix leaves the meaning open (the
# defaults follow the official code there since issue 17). Stack it on any base preset:
#   skimo presets show maze --preset paper_literal
# Every field it sets is a reading no source states; it exists so the effect of each reading can
# be measured (docs/results.md), not argued.
overlay: true
description: "Our literal readings where the appendix is silent: sigma capped by the std schedule, Eq. 6 without the unweighted terms, the plan mean in evaluation, no make-up updates after the warm-up."
rl:
  reward_value_terms: paper   # rho-weighted rollout terms only (Eq. 6 reconstructed from Table 2's names)
  warmup_update_burst: false  # the first round after warm-up is an ordinary one (no make-up updates)
cem:
  std_schedule: upper_bound   # 'Maximum std' read as a cap: sigma in [min_std, schedule]
  eval_selection: mean        # evaluation acts with the plan mean mu_0 (Algorithm 2 covers training only)
