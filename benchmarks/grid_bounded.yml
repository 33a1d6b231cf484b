# A bounded action mean on Pursuit (results/grid_bounded), read with yaml.safe_load: HEPN without its
# partition loss, HEPN and the flat EGNN with the Gaussian's mean bounded below speed 1
# (`mean_radius: 1.0`, docs/method.md, "A bounded mean"), against the same methods unbounded in
# benchmarks/grid_hierarchy.yml. Unbounded, HEPN without its loss runs away from the prey on 2 seeds
# of 5 at N = 4 (its commands grow until the team ends 28 from the prey). The budget, visual
# range, seeds and evaluation are benchmarks/grid_hierarchy.yml's. Resumable:
# `python -m benchmarks.learning --grid benchmarks/grid_bounded.yml --out results/grid_bounded --workers 2`.
defaults:
  methods: [hepn-nopart, egnn, hepn]
  seeds: {hepn-nopart: [0, 1, 2, 3, 4], other: [0, 1, 2]}
  half_plane: true
  transfer_factor: 2
  eval_episodes: 20
tasks:
  pursuit:
    n_agents: [4, 8]
    steps: 500000
    visual_range: 1.0
    hyperparams: {policy_kwargs: {mean_radius: 1.0}}
