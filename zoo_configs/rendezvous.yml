# RL-Zoo-style config for rendezvous_v0 (read with yaml.safe_load; see sb3_hepn/config.py).
# n_timesteps counts agent-steps (SB3 rows: env copies x agents x steps).
# The PPO settings are supplement Table 1 (MAPPO/HARL); lin_<x> is a linear decay from x to 0.
rendezvous_v0:
  hepn:
    n_timesteps: !!float 2e5
    policy: HEPNPolicy
    n_envs: 4                   # env copies; SB3 sees n_envs * n_agents rows
    env_kwargs:
      n_agents: 4
      visual_range: 1.0
      max_cycles: 200
      action_penalty: 0.1
    policy_kwargs:
      hidden_dim: 64
      message_dim: 16
      n_layers: 1
      n_high_layers: 1
      n_clusters: 3
      pooling: mean
      sigma: 1.0
      log_std_init: -0.5
    n_steps: 200                # episode length 200
    n_epochs: 5                 # ppo epoch / critic epoch 5
    learning_rate: lin_5e-4     # actor, linear decay
    critic_learning_rate: lin_5e-4
    clip_range: 0.2
    clip_range_vf: 0.2          # clipped value loss
    ent_coef: 0.01
    vf_coef: 1.0
    gamma: 0.99
    gae_lambda: 0.95
    huber_delta: 10.0
    max_grad_norm: 10.0
    critic_max_grad_norm: 10.0
    partition_coef: 1.0
    gradient_chunk_size: 4096   # same single update per epoch, bounded memory
  mlp:
    n_timesteps: !!float 2e5
    policy: MlpPolicy
    n_envs: 4
    env_kwargs:
      n_agents: 4
      visual_range: 1.0
      max_cycles: 200
      action_penalty: 0.1
    policy_kwargs:
      net_arch: [128, 128]      # hidden size 128
      feature_norm: true        # LayerNorm on the inputs
      log_std_init: -0.5
    n_steps: 200
    n_epochs: 5
    learning_rate: lin_5e-4
    critic_learning_rate: lin_5e-4
    clip_range: 0.2
    clip_range_vf: 0.2
    ent_coef: 0.01
    vf_coef: 1.0
    gamma: 0.99
    gae_lambda: 0.95
    huber_delta: 10.0
    max_grad_norm: 10.0
    critic_max_grad_norm: 10.0
  hepn-nopart:                 # HEPN without the partition loss (ablation)
    n_timesteps: !!float 2e5
    policy: HEPNPolicy
    n_envs: 4                   # env copies; SB3 sees n_envs * n_agents rows
    env_kwargs:
      n_agents: 4
      visual_range: 1.0
      max_cycles: 200
      action_penalty: 0.1
    policy_kwargs:
      hidden_dim: 64
      message_dim: 16
      n_layers: 1
      n_high_layers: 1
      n_clusters: 3
      pooling: mean
      sigma: 1.0
      log_std_init: -0.5
    n_steps: 200                # episode length 200
    n_epochs: 5                 # ppo epoch / critic epoch 5
    learning_rate: lin_5e-4     # actor, linear decay
    critic_learning_rate: lin_5e-4
    clip_range: 0.2
    clip_range_vf: 0.2          # clipped value loss
    ent_coef: 0.01
    vf_coef: 1.0
    gamma: 0.99
    gae_lambda: 0.95
    huber_delta: 10.0
    max_grad_norm: 10.0
    critic_max_grad_norm: 10.0
    gradient_chunk_size: 4096   # same single update per epoch, bounded memory
  egnn:
    n_timesteps: !!float 2e5
    policy: EGNNPolicy
    n_envs: 4
    env_kwargs:
      n_agents: 4
      visual_range: 1.0
      max_cycles: 200
      action_penalty: 0.1
    policy_kwargs:
      hidden_dim: 64
      message_dim: 16
      n_layers: 1   # HEPN's low-level EGN, without the hierarchy
      log_std_init: -0.5
    n_steps: 200
    n_epochs: 5
    learning_rate: lin_5e-4
    critic_learning_rate: lin_5e-4
    clip_range: 0.2
    clip_range_vf: 0.2
    ent_coef: 0.01
    vf_coef: 1.0
    gamma: 0.99
    gae_lambda: 0.95
    huber_delta: 10.0
    max_grad_norm: 10.0
    critic_max_grad_norm: 10.0
    gradient_chunk_size: 4096
  gnn:
    n_timesteps: !!float 2e5
    policy: GNNPolicy
    n_envs: 4
    env_kwargs:
      n_agents: 4
      visual_range: 1.0
      max_cycles: 200
      action_penalty: 0.1
    policy_kwargs:
      hidden_dim: 64
      message_dim: 16
      n_layers: 2
      log_std_init: -0.5
    n_steps: 200
    n_epochs: 5
    learning_rate: lin_5e-4
    critic_learning_rate: lin_5e-4
    clip_range: 0.2
    clip_range_vf: 0.2
    ent_coef: 0.01
    vf_coef: 1.0
    gamma: 0.99
    gae_lambda: 0.95
    huber_delta: 10.0
    max_grad_norm: 10.0
    critic_max_grad_norm: 10.0
    gradient_chunk_size: 4096
  esp:                         # MLP + random O(2) augmentation and consistency loss
    n_timesteps: !!float 2e5
    policy: ESPPolicy
    n_envs: 4
    env_kwargs:
      n_agents: 4
      visual_range: 1.0
      max_cycles: 200
      action_penalty: 0.1
    policy_kwargs:
      net_arch: [128, 128]      # hidden size 128
      feature_norm: true        # LayerNorm on the inputs
      log_std_init: -0.5
      consistency_coef: 1.0
    n_steps: 200
    n_epochs: 5
    learning_rate: lin_5e-4
    critic_learning_rate: lin_5e-4
    clip_range: 0.2
    clip_range_vf: 0.2
    ent_coef: 0.01
    vf_coef: 1.0
    gamma: 0.99
    gae_lambda: 0.95
    huber_delta: 10.0
    max_grad_norm: 10.0
    critic_max_grad_norm: 10.0
    partition_coef: 1.0          # weight of the consistency losses
