# The main job on its built-in default: a small swarm IMARL run sized for a laptop CPU
# (10 fish, 200-step episodes). It first generates 10 zone-model demonstrations (kept when their
# time-averaged rotation exceeds 0.6: short 10-fish episodes rarely reach the paper's 0.8), then
# learns the reward by guided cost learning while V-RACER learns the policy, in one program.
env:
  name: swarm
  num_fish: 10
  episode_length: 200
  reward: global
train:
  total_steps: 60000
  num_envs: 4
  log_every: 4000
  checkpoint_every: 20000
  updates_per_step: 0.25
replay:
  capacity: 16000
  start_size: 4000
  refresh_every: 200
vracer:
  batch_size: 64
gcl:
  enabled: true
  demos: data/quickstart_demos.npz
  demo_episodes: 10
  demo_min_rotation: 0.6
  reward_every: 1000
  background_size: 100       # 10 episodes of 10 agent-trajectories
  demo_batch: 16
  background_batch: 16
  # Exact pooling (1.0) leaves an effective sample size of ~1 here: trajectory log-densities
  # differ by hundreds of nats, so one demonstration dominates Z and the demonstration returns
  # fall below the background's. Pooling per-step geometric means (temperature = T) keeps
  # ~22 of 32 effective samples and the demonstrations' learned return rises above the
  # background's (docs/RESULTS.md).
  weight_temperature: 200
