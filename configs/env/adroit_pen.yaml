# D4RL Adroit pen for lerobot-eval / gralp-eval (--env.type=adroit). Use as the evaluation config:
#   gralp-eval --config_path=configs/env/adroit_pen.yaml --policy.path=CKPT [--output_dir=DIR]
# (any field can still be overridden on the command line, e.g. --env.task=door --eval.n_episodes=100).
# gralp-eval writes d4rl_score.json (D4RL-normalized score) beside lerobot-eval's eval_info.json.
env:
  type: adroit
  task: pen              # pen | door | hammer | relocate
  episode_length: null   # null: D4RL horizon of the task (pen 100, door / hammer / relocate 200)
  fps: 100               # control rate (5 x 2 ms MuJoCo steps); informational
  render_width: 256      # eval video frames
  render_height: 256
  fast_render: true      # no shadows / reflections: ~4x faster CPU rendering
eval:
  n_episodes: 25
  batch_size: 5
  use_async_envs: false  # true: one forkserver worker process per env
seed: 0
