# GRALP for D4RL-style Adroit and Kitchen data (gralp-convert d4rl|minari): H = 12 for the long-horizon
# Kitchen tasks (the paper fixes H in {8, 12} by domain), dense rewards scaled down for the AWR temperature.
#   lerobot-train --config_path=configs/policy/gralp_d4rl.yaml \
#       --dataset.repo_id=local/kitchen --dataset.root=DATA --output_dir=OUT --policy.device=cuda
# For Adroit pen use --policy.horizon=8 --policy.reward_scale=0.01.
policy:
  type: gralp
  device: cuda
  push_to_hub: false
  horizon: 12
  planner_context: 4
  reward_scale: 1.0
  stage1_steps: 100000
  stage2_steps: 100000
steps: 200000
batch_size: 256
num_workers: 8
log_freq: 500
save_freq: 20000
wandb:
  enable: false
