# Off-policy HEPN against HEPNPPO (results/grid_sac), read with yaml.safe_load: the same policy
# trained by HEPNSAC (`hepn-sac`, its Q critics on the team graph; `hepn-sac-norm`, the supplement's
# norm-only Q head) and by HEPNPPO (`hepn`), and the MLP with the off-policy algorithm (`mlp-sac`),
# from the team reward alone, with the same budget per task. The report's "env steps to 0.9" and
# "seconds to 0.9" columns are the comparison: fewer environment steps is what off-policy learning
# is for on real robots, the seconds are what it costs on this machine. The norm-only Q head cannot
# tell an action toward a target from one away from it (docs/method.md): it runs on Rendezvous (3
# seeds; 0.46 against the graph Q's 0.98) and on one seed of Pursuit N = 4, the cheapest tasks.
# Resumable:
# `python -m benchmarks.learning --grid benchmarks/grid_sac.yml --out results/grid_sac --workers 2`.
defaults:
  methods: [hepn-sac, hepn-sac-norm, mlp-sac, hepn]
  seeds: [0, 1, 2]
  half_plane: true
  transfer_factor: 2
  eval_episodes: 20
tasks:
  pursuit:
    n_agents: [4, 8]
    # at 200k agent-steps (25k env steps) no method learns N = 8 (0.10 to 0.14); 500k is the PPO
    # grids' budget, so `hepn`'s N = 8 cells are results/grid_hierarchy's
    steps: {4: 200000, 8: 500000}
    visual_range: 1.0
    methods: {4: [hepn-sac, hepn-sac-norm, mlp-sac, hepn], other: [hepn-sac, mlp-sac, hepn]}
    seeds: {hepn-sac-norm: [0], other: [0, 1, 2]}
  rendezvous: {n_agents: [4], steps: 100000, visual_range: 2.0}
  resource_collection: {n_agents: [4], steps: 300000, visual_range: 1.0, methods: [hepn-sac, mlp-sac, hepn]}
