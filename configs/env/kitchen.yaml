# D4RL Franka Kitchen for lerobot-eval / gralp-eval (--env.type=kitchen). Use as the evaluation config:
#   gralp-eval --config_path=configs/env/kitchen.yaml --policy.path=CKPT [--output_dir=DIR]
# The return of an episode is the number of subtasks completed (0-4); gralp-eval writes d4rl_score.json
# with it and the D4RL-normalized score (100 * subtasks / 4).
env:
  type: kitchen
  task: complete           # complete | partial (microwave, kettle, light switch, slide cabinet) | mixed
  episode_length: 280      # D4RL horizon
  fps: 12                  # control rate (40 x 2 ms MuJoCo steps = 12.5 Hz); informational
  observation_noise: true  # D4RL's observation noise
  render_width: 256        # eval video frames
  render_height: 256
  fast_render: true        # no shadows / reflections: ~10x faster CPU rendering
eval:
  n_episodes: 10
  batch_size: 5
  use_async_envs: false
seed: 0
