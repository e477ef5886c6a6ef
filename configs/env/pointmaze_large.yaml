# PointMaze Large, the stitching test, for lerobot-eval / gralp-eval (--env.type=pointmaze). Use as:
#   lerobot-eval --config_path=configs/env/pointmaze_large.yaml --policy.path=CKPT [--output_dir=DIR]
# The goal is fixed (cell (7, 9)); starts are drawn from the cells more than 6 moves from it, farther than any
# goal-to-goal segment of `gralp-collect pointmaze --maze large` data. Test seeds start at 200000.
env:
  type: pointmaze
  maze: large            # umaze | medium | large
  episode_length: null   # null: gymnasium-robotics' horizon (umaze 300, medium 600, large 800)
  fps: 100               # control rate; informational
  render_width: 256      # eval video frames
  render_height: 256
eval:
  n_episodes: 50
  batch_size: 10
  use_async_envs: false
seed: 200000
