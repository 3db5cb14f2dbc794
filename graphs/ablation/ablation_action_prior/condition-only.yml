# Tab. ablation_action_prior, "Prior as Condition Only": The prior enters the action expert as a condition; the flow source stays plain Gaussian.
experiment:
  extends: ../../experiment/unimpa.yml
  row: {table: ablation_action_prior, name: "Prior as Condition Only", paper: [98.8, 99.0, 97.4, 92.8, 97.0]}
  missing: the policy has no input that reads the prior as a condition (action-prior VARIANT condition-only is refused by the denoiser)
