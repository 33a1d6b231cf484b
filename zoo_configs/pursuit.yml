# RL-Zoo-style config for pursuit_v0, read with yaml.safe_load (nothing in it is evaluated).
# Every method trains with HEPNPPO's defaults, the supplement's Table 1 (MAPPO: 5 epochs, one
# minibatch, lin_5e-4 for actor and critic, clip 0.2, clipped Huber value loss; docs/method.md,
# "Training"), except the rollout: n_steps 50 instead of 200, four times as many updates for the
# same samples (measured: benchmarks.probe, docs/results.md, "Defaults"); `--preset table1` gives Table 1
# whole. A section states only what differs; `defaults` is what every method section below shares.
# n_timesteps counts agent-steps (SB3 rows: env copies x agents x steps).
pursuit_v0:
  defaults:
    n_timesteps: !!float 7e5
    n_envs: 4                     # env copies; SB3 sees n_envs * n_agents rows
    env_kwargs:
      n_agents: 4
      visual_range: 1.0
    n_steps: 50                   # steps per rollout and update (Table 1: 200)
    gradient_chunk_size: 4096     # the same update, evaluated in chunks of rows: bounded memory
  # HEPNPolicy (hidden 64, messages 16, 1 + 1 EGN layers, 3 clusters) with the flat EGN's neighbour
  # readout and the hierarchy as a residual from 0 that adds its cluster vectors alone through a
  # learned gate, its partition loss MinCutPool's cut on the k-nearest-neighbour graph (the
  # `hepn-res-vec` method): the best HEPN measured on Pursuit over N = 4 and 8, level with the
  # paper's dense loss at N = 4 and 0.41 above it at N = 8; without a partition loss HEPN runs away
  # on 2 seeds of 5 at N = 4 (docs/results.md, "The partition options").
  # `--preset reward_only` trains HEPNPolicy's own partition and readout.
  hepn:
    policy_kwargs:
      partition: knn_mincut
      readout: neighbours
      residual_hierarchy: true
      cluster_scalars: false
  hepn-nopart: {}                 # the same without the partition loss (the ablation)
  hepn-knn: {}                    # HEPN with the normalised cut on the k-nearest-neighbour graph
  hepn-nbr: {}                    # HEPN with the kNN cut and the flat EGN's neighbour readout (clusters added)
  hepn-res: {}                    # hepn-nbr with the hierarchy as a residual from 0 (gated clusters, detached partition loss)
  hepn-res-vec: {}                # hepn-res with the cluster vectors alone (no cluster scalars, one gate)
  hepn-task: {}                   # HEPN with the normalised cut on the task's links (agent-pool, agent-prey)
  egnn: {}                        # one EGN layer, HEPN's low level without the hierarchy
  gnn: {}                         # two message-passing layers on raw coordinates
  mlp: {}                         # net_arch [128, 128] with LayerNorm (Table 1's hidden size 128)
  sb3-ppo: {n_steps: 200, batch_size: 400}  # SB3's own PPO("MlpPolicy") on local observations, else its defaults
  esp: {}                         # the MLP with O(2) augmentation and a consistency loss
  gcs: {}                         # GCS: DAG generator, depth <= 3, the MLP actor after its parents
  # Off-policy: HEPNSAC, SB3's SAC on whole-team replay samples (defaults' n_steps and
  # gradient_chunk_size are not its keys). The four SAC methods share hepn-sac's settings (&sac).
  hepn-sac: &sac                  # HEPN actor; HEPN Q critics reading the actions as a vector channel
    n_timesteps: !!float 1e5      # agent-steps: off-policy reuses each sample (PPO's budget is above)
    buffer_size: 200000           # replay rows (agent transitions): 12,500 env steps of 16 rows
    learning_starts: 4000         # rows of uniform actions in the disc before the first update
    batch_size: 64                # teams per gradient step (64 x 4 = 256 rows)
    learning_rate: !!float 1e-3   # actor, Q critics and the learned entropy temperature
    train_freq: 2                 # VecEnv steps between updates, one gradient step each
  hepn-sac-norm: *sac             # HEPN actor; the supplement's phi_Q(H_out, ||a||) Q critics
  egnn-sac: *sac                  # flat EGN actor and action-graph EGN Q critics (no hierarchy)
  mlp-sac: *sac                   # MLP actor and MLP Q critics [256, 256] (not equivariant)
