# Hopper IRL from a behaviour-cloning start (not in SPEC 5; RESULTS session 35): configs/hopper_irl.yaml
# plus the three changes of configs/walker2d_irl_bc.yaml. The policy starts from 5,000 cloning steps on the
# demonstrations (gcl.bc_steps), the reward takes 2,000 steps when GCL starts (gcl.warmup_steps), and the
# exploration std is 0.05. The clone falls once policy updates start (the background set is its own expert-like
# episodes, so the reward cannot yet tell them from the demonstrations) and climbs back as the reward learns
# from the fallen episodes; checkpoints every 128k are kept, for `evaluate --step` and
#   python -m imarl_jax.selection --rewards runs/NAME --candidates runs/NAME@STEP ... runs/NAME
# Record the demonstrations first:
#   python -m imarl_jax.demos from-run --run runs/hopper_rl --episodes 100 --out data/hopper_expert.npz
env:
  name: hopper
  episode_length: 1000
  solver_iterations: 16      # Gymnasium's XML says 100 / 50; same parity and return (docs/RESULTS.md)
  ls_iterations: 8
train:
  total_steps: 5000000
  num_envs: 32
  log_every: 64000
  checkpoint_every: 128000
  keep_checkpoints: 40
  updates_per_step: 1.0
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
  learning_rate: 1.0e-4
  distribution: clipped_normal
  initial_std: 0.05         # as configs/walker2d_irl_bc.yaml
networks:
  policy_width: 128
  policy_depth: 2
  reward_width: 64
  reward_depth: 2
gcl:
  enabled: true
  demos: data/hopper_expert.npz
  reward_input: state_action
  reward_every: 9984          # a multiple of num_envs near SPEC 5's 10,000
  demo_batch: 16
  background_batch: 16
  background_size: 512
  pooling: full
  learning_rate: 1.0e-4
  weight_temperature: 1000   # as the runs in docs/RESULTS.md; 1 (exact, SPEC 5) had an ESS ~1 on the swarm
  bc_steps: 5000
  warmup_steps: 2000
