env:
  name: walker2d
  episode_length: 1000
  solver_iterations: 16
  ls_iterations: 8
  reset_noise_scale: null
  rk4_stage_loop: true
train:
  total_steps: 5000000
  num_envs: 32
  log_every: 64000
  checkpoint_every: 64000
  seed: 4
  updates_per_step: 1.0
  keep_checkpoints: 3
  tensorboard: false
  progress: true
  eval_episodes: 2
  scan_unroll: 1
replay:
  capacity: 262144
  start_size: 131072
  refresh_every: 512
vracer:
  gamma: 0.995
  batch_size: 128
  cutoff: 4.0
  target_off_policy: 0.1
  beta: 0.3
  annealing: 0.0
  learning_rate: 0.0001
  adam_b1: 0.9
  adam_b2: 0.999
  adam_eps: 1.0e-08
  distribution: clipped_normal
  initial_std: 0.05
  log_rho_clip: 7.0
  mean_penalty: 0.0
  reward_scale: 1.0
  value_warmup: 0
networks:
  policy_width: 128
  policy_depth: 2
  reward_width: 64
  reward_depth: 2
  output_scale: 0.001
  policy_encoder: mlp
  reward_encoder: mlp
  encoder_width: 64
  encoder_depth: 2
gcl:
  enabled: true
  demos: data/walker2d_expert.npz
  demo_episodes: 50
  demo_min_rotation: 0.8
  demo_seed: 0
  negatives: null
  negative_batch: 16
  reward_input: state_action
  policy_reward: own
  reward_every: 9984
  freeze_after: null
  reward_steps: 1
  warmup_steps: 2000
  demo_batch: 16
  background_batch: 16
  background_size: 512
  background_inserts: 1
  pooling: full
  learning_rate: 0.0001
  weight_temperature: 1000.0
  weight_decay: 0.0
  adam_b1: 0.9
  adam_b2: 0.999
  adam_eps: 1.0e-08
  refresh_chunk: 4096
  bc_steps: 5000
  bc_batch: 256
  bc_learning_rate: 0.001
  bc_fit_std: false
reward:
  from: null
  seed: 0
  step: null
  init_policy: false
warm_start:
  from: null
  step: null
