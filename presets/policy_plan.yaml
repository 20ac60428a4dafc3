# Overlay (an experiment of ours; no source states it, so never a default): CEM over the task
# policy's N_pi sequences only. Issue 25 found the default planner choosing skills far outside the
# prior's and the policy's support on Kitchen (squared z-score 20-90 against about 1 for their own
# samples), knocking the credited microwave door shut and then planning to reopen it for a reward
# already paid (docs/results.md, "Why the planner narrows"). Here every candidate is a policy
# sample; the model still ranks them (the top 5 as elites, one drawn by weight, plus sigma noise).
#   skimo train --preset kitchen --preset policy_plan
overlay: true
description: "Experiment (ours, not the paper's): plan over the task policy's 25 sequences only (cem.num_samples 0), 5 elites, an elite's first skill."
cem:
  num_samples: 0
  num_policy_trajs: 25   # Table 2 N_pi (stated so that it stacks on `debug`)
  num_elites: 5
  action_selection: elite
