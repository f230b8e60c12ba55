# Expert for the swimmer validation task (SPEC 6): V-RACER on the environment reward of
# Gymnasium's Swimmer-v4 on MJX. The paper trained for 10 M steps with one environment; an expert is
# only a demonstrator, so this runs 32 environments in parallel (one policy update per environment
# step still, as in the paper: 32 updates per iteration) to reach a strong policy sooner on a GPU.
env:
  name: swimmer
  episode_length: 1000
  solver_iterations: 16      # Gymnasium's XML says 100 / 50; same parity and return (docs/RESULTS.md)
  ls_iterations: 8
train:
  total_steps: 10000000
  num_envs: 32
  log_every: 64000
  checkpoint_every: 1024000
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
  initial_std: 0.2
networks:
  policy_width: 128
  policy_depth: 2
