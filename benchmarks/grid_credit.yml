# Reward credit on Resource Collection from the team reward (results/grid_credit), read with
# yaml.safe_load: every agent trained on its difference reward D_i = R(z) - R(z without agent i)
# (`reward_credit: difference`, docs/method.md, "Training") instead of the team reward R. The
# budget, visual range, seeds and evaluation are benchmarks/grid.yml's, so each cell pairs with
# the same cell of results/grid (the team reward); scores are the team's either way. Resumable:
# `python -m benchmarks.learning --grid benchmarks/grid_credit.yml --out results/grid_credit --workers 2`.
defaults:
  methods: [egnn, hepn-nopart, hepn, mlp, gnn, esp, gcs]  # every method of benchmarks/grid.yml
  seeds: [0, 1, 2]
  half_plane: true
  transfer_factor: 2
  eval_episodes: 20
tasks:
  resource_collection:
    n_agents: [4, 8]
    steps: 300000
    visual_range: 1.0
    hyperparams: {reward_credit: difference}
