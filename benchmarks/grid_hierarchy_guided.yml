# The hierarchy on Resource Collection with the scripted teacher (results/grid_hierarchy_guided):
# the task whose structure (one group per pool) a partition should find. The teacher and its
# settings are benchmarks/grid_guided.yml's, so its N = 8 cells of egnn, hepn-nopart and hepn
# (seeds 0 to 2) are the same cells; each method keeps its own partition loss. Resumable:
# `python -m benchmarks.learning --grid benchmarks/grid_hierarchy_guided.yml
# --out results/grid_hierarchy_guided --workers 2`.
defaults:
  methods: [egnn, hepn-nopart, hepn, hepn-knn, hepn-task, hepn-nbr, hepn-res, hepn-res-vec]
  seeds: [0, 1, 2]
  half_plane: true
  transfer_factor: 2
  eval_episodes: 20
tasks:
  resource_collection:
    n_agents: [8, 16]
    # at N = 16: EGNN, HEPN without its loss, the dense loss and the best variant at N = 8
    methods:
      16: [egnn, hepn-nopart, hepn, hepn-res-vec]
      other: [egnn, hepn-nopart, hepn, hepn-knn, hepn-task, hepn-nbr, hepn-res, hepn-res-vec]
    steps: 400000
    visual_range: 1.0
    hyperparams:
      expert: smooth_assign_and_go
      imitation_coef: 10.0
      learning_rate: lin_1e-3
      max_grad_norm: 1.0
      ent_coef: 0.0
      policy_kwargs: {log_std_init: -2.5}
