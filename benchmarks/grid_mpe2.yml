# MPE2's simple_spread_v4 (results/grid_mpe2), read with yaml.safe_load: the first task from outside
# this project, through its declared layout (envs/mpe2_simple_spread_v4.py). SB3's own
# PPO("MlpPolicy") on local observations (`sb3-ppo`, PettingZoo's SB3 tutorial) is the outside
# anchor, beside MAPPO's MLP, the flat EGNN and HEPN, from the team reward, with the same budget per
# team size. Graph methods are also scored zero-shot at 2N (3 to 6, 6 to 12). MPE spawns agents and
# landmarks uniformly in [-1, 1]^2, so there is no half-plane start to mirror. Resumable:
# `python -m benchmarks.learning --grid benchmarks/grid_mpe2.yml --out results/grid_mpe2 --workers 2`.
defaults:
  methods: [sb3-ppo, mlp, egnn, hepn-nopart, hepn]
  seeds: [0, 1, 2]
  half_plane: false
  transfer_factor: 2
  eval_episodes: 50
tasks:
  mpe2_simple_spread:
    n_agents: [3, 6]
    steps: {3: 150000, 6: 300000}   # agent-steps: 50,000 env steps, 2,000 episodes of 25, at either size
    visual_range: null      # MPE's default: every agent sees every body
