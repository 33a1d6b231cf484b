# Resource Collection's reward-only recipe for every method (results/grid_recipe), read with
# yaml.safe_load: the shipped `hepn` section's settings (zoo_configs/resource_collection.yml) in each
# method's own section, as far as the method takes them. Every agent trains on its difference reward
# (`reward_credit: difference`), and the policies with a Gaussian mean built from relative positions
# (EGNN, HEPN, the GNN) bound it below speed 1 (`mean_radius: 1.0`, docs/method.md, "A bounded mean");
# the MLP, ESP and GCS policies take no bound, so their cells are benchmarks/grid_credit.yml's. `hepn-nopart`
# is the shipped recipe itself; `hepn` is the same with its partition loss, and `hepn-task` with the
# normalised cut on the task's links (an agent and its nearest pool), whose clusters are the groups
# this task asks for (docs/method.md, "Partition loss"). The budget, visual range,
# seeds and evaluation are benchmarks/grid.yml's. Resumable:
# `python -m benchmarks.learning --grid benchmarks/grid_recipe.yml --out results/grid_recipe --workers 2`.
defaults:
  methods: [egnn, hepn-nopart, hepn, mlp, gnn, esp, gcs, hepn-task]  # benchmarks/grid.yml's, and the task cut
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
    method_hyperparams:
      egnn: {policy_kwargs: {mean_radius: 1.0}}
      hepn-nopart: {policy_kwargs: {mean_radius: 1.0}}
      hepn: {policy_kwargs: {mean_radius: 1.0}}
      gnn: {policy_kwargs: {mean_radius: 1.0}}
      hepn-task: {policy_kwargs: {mean_radius: 1.0}}
