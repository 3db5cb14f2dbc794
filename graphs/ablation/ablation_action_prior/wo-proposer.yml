# Tab. ablation_action_prior, "w/o Action Proposer": the prior is the retrieved prototype itself,
# decoded by D_a, without the proposer's fusion with the recent action history (training priors
# and the deploy graph's action-prior alike).
experiment:
  extends: ../../experiment/unimpa.yml
  row: {table: ablation_action_prior, name: "w/o Action Proposer", paper: [98.4, 98.8, 96.6, 91.0, 96.2]}
  proposer: false
