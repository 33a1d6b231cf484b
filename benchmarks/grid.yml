# The learning grid of results/grid, read with yaml.safe_load: `make bench` runs the cells that are
# missing (or whose settings changed) and rebuilds results/grid/learning.md and its figures from
# every finished cell. Each task's budget and visual range are its shipped config's (Pursuit: 500k,
# its default when its cells ran; the shipped default is now 700k); 5 seeds for
# HEPN and the MLP, 3 for the other methods. A task's `steps` may also be one budget per team size,
# e.g. `steps: {4: 500000, 8: 1000000}` (changing a budget reruns only the cells of that N).
defaults:
  n_agents: [4, 8]
  methods: [mlp, esp, gcs, gnn, egnn, hepn-nopart, hepn]
  seeds: {hepn: [0, 1, 2, 3, 4], mlp: [0, 1, 2, 3, 4], other: [0, 1, 2]}
  half_plane: true          # train in one half-plane, test the mirrored one
  transfer_factor: 2        # graph methods are also scored at 2N (4 to 8, 8 to 16)
  eval_episodes: 20
tasks:
  pursuit: {steps: 500000, visual_range: 1.0}
  rendezvous: {steps: 150000, visual_range: 2.0}
  resource_collection: {steps: 300000, visual_range: 1.0}
