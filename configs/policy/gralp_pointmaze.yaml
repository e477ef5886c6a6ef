# GRALP for stitching data on a CPU: random-goal navigation (gralp-collect pointmaze, D4RL maze2d's recipe), where
# no demonstration goes from the evaluation starts to the goal and the planner must chain pieces of them.
#   lerobot-train --config_path=configs/policy/gralp_pointmaze.yaml \
#       --dataset.repo_id=local/maze-medium --dataset.root=DATA --output_dir=OUT
#   lerobot-eval --policy.path=OUT/checkpoints/last/pretrained_model --env.type=pointmaze --env.maze=medium
# The quickstart's sizes, 2000 + 2000 steps (the maze runs' budget) and V's expectile at 0.9 instead of 0.7
# (IQL's AntMaze value), chosen on validation episodes: at 0.7, V stays near the value of the data's random-goal
# wandering and GRALP gets stuck pushing into the wall beyond which the goal lies (docs/RESULTS.md,
# "Stitching"; docs/method.md, "Expectile, and stitching data"). Measured with in-process training
# (scripts/sweep.py); this preset through lerobot-train is not measured yet.
# Command-line flags override any value here; --steps must be stage1_steps + stage2_steps.
policy:
  type: gralp
  device: cpu
  push_to_hub: false
  horizon: 8
  planner_context: 2
  expectile: 0.9
  stage1_steps: 2000
  stage2_steps: 2000
steps: 4000
batch_size: 64
num_workers: 2
log_freq: 100
save_freq: 4000
seed: 1000
wandb:
  enable: false
