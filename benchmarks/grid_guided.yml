# The guided learning grid of results/grid_guided, read with yaml.safe_load: Resource Collection,
# where no method learns from the team reward alone (results/grid), with every method taught by the
# scripted teacher the shipped HEPN imitates (zoo_configs/resource_collection.yml, docs/method.md,
# "Expert guidance"). `hyperparams` go over the reward_only preset for every method: the teacher,
# its low noise and no entropy bonus, the actor's learning rate and clip; each method keeps its own
# partition loss (hepn: 1.0, hepn-nopart: none), so the ablation stays an ablation. `make bench`
# resumes it after the reward-only grid. The budget is HEPN's shipped one: the MLP has not
# plateaued there (docs/results.md, "Resource Collection with the teacher": 0.86 to 0.93 at 1.2M).
defaults:
  n_agents: [4, 8]
  methods: [mlp, esp, gcs, gnn, egnn, hepn-nopart, hepn]
  seeds: {hepn: [0, 1, 2, 3, 4], mlp: [0, 1, 2, 3, 4], other: [0, 1, 2]}
  half_plane: true          # train in one half-plane, test the mirrored one
  transfer_factor: 2        # graph methods are also scored at 2N (4 to 8, 8 to 16)
  eval_episodes: 20
tasks:
  resource_collection:
    steps: 400000
    visual_range: 1.0
    hyperparams:
      expert: smooth_assign_and_go
      imitation_coef: 10.0
      learning_rate: lin_1e-3
      max_grad_norm: 1.0
      ent_coef: 0.0
      policy_kwargs: {log_std_init: -2.5}
