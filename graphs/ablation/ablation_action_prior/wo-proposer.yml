# Tab. ablation_action_prior, "w/o Action Proposer": The prior is the retrieved prototype itself, without the proposer's fusion with the
# recent action history.
experiment:
  extends: ../../experiment/unimpa.yml
  row: {table: ablation_action_prior, name: "w/o Action Proposer", paper: [98.4, 98.8, 96.6, 91.0, 96.2]}
  missing: the action-prior operator and the priors command have no switch that skips the Action Proposer
