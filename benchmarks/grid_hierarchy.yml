# Where the hierarchy should matter (results/grid_hierarchy), read with yaml.safe_load: HEPN's
# partition options against HEPN without its partition loss and the flat EGNN, at the team sizes
# where clusters have something to group, from the team reward alone. `hepn` is today's loss
# (gaussian), `hepn-knn` MinCutPool's normalised cut on the k-nearest-neighbour graph, `hepn-task`
# the same cut on the task's links (docs/method.md, "Partition loss"), `hepn-nbr` the kNN cut with the
# flat EGN's neighbour readout, `hepn-res` that with the hierarchy a residual from 0, `hepn-res-vec`
# that with the cluster vectors alone (no cluster scalars in the readout). Budgets and visual ranges are
# those of benchmarks/grid.yml, so its N = 4 and N = 8 cells of egnn, hepn-nopart and hepn (seeds 0
# to 2) are the same cells. Pursuit N = 4 is the shipped config's team size, where the dense loss is
# the best measured (results/grid) and HEPN without it is not. At N = 16, where a cell costs 3
# to 4 times one at N = 8, the grid runs the methods that decide the question: EGNN, HEPN without
# its loss, the dense loss and the best variant at N = 8; at N = 4 those and the kNN cut.
# Resumable: `python -m benchmarks.learning --grid benchmarks/grid_hierarchy.yml
# --out results/grid_hierarchy --workers 2` runs what is missing.
defaults:
  methods: [egnn, hepn-nopart, hepn, hepn-knn, hepn-task, hepn-nbr, hepn-res, hepn-res-vec]
  seeds: [0, 1, 2]
  half_plane: true          # train in one half-plane, test the mirrored one
  transfer_factor: 2        # also scored at 2N
  eval_episodes: 20
tasks:
  pursuit:
    n_agents: [4, 8, 16]
    methods:
      4: [egnn, hepn-nopart, hepn, hepn-knn, hepn-res-vec]
      16: [egnn, hepn-nopart, hepn, hepn-res-vec]
      other: [egnn, hepn-nopart, hepn, hepn-knn, hepn-task, hepn-nbr, hepn-res, hepn-res-vec]
    steps: 500000
    visual_range: 1.0
    # 5 seeds for the three methods whose 3-seed means decide the N = 8 cell (one seed draws an
    # initial radial pull that its cell does not recover from: docs/results.md)
    seeds: {egnn: [0, 1, 2, 3, 4], hepn-nopart: [0, 1, 2, 3, 4], hepn-res-vec: [0, 1, 2, 3, 4], other: [0, 1, 2]}
  rendezvous: {n_agents: [16], steps: 150000, visual_range: 2.0}
  resource_collection:
    n_agents: [8, 16]
    steps: 300000
    visual_range: 1.0
    # the task cut is the best variant at N = 8 (with the residual hierarchy) and the only one whose
    # score holds at 2 N
    methods:
      16: [egnn, hepn-nopart, hepn, hepn-task]
      other: [egnn, hepn-nopart, hepn, hepn-knn, hepn-task, hepn-nbr, hepn-res, hepn-res-vec]
