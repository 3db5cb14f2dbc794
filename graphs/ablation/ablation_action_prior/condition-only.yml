# Tab. ablation_action_prior, "Prior as Condition Only": the same prior P_a enters the action expert as an
# input (prior_in_proj, added to the action tokens) in training and in the loop; the flow source stays plain Gaussian.
experiment:
  extends: ../../experiment/unimpa.yml
  row: {table: ablation_action_prior, name: "Prior as Condition Only", paper: [98.8, 99.0, 97.4, 92.8, 97.0]}
  train:
    set: {model: {prior_condition: true}, stage2: {prior_use: condition}}
  eval:
    env: {flow-denoiser: {PRIOR: condition}, action-prior: {VARIANT: condition-only}}
