# GRALP for RoboSuite Lift / PickPlaceCan as in the paper's protocol (Sec. 4.1): H = 8, 2-layer GRU
# (hidden 256), 3-layer critics (width 256), 8-layer / 8-head planner. Sized for a GPU.
#   lerobot-train --config_path=configs/policy/gralp_robosuite.yaml \
#       --dataset.repo_id=local/can --dataset.root=DATA --output_dir=OUT --policy.device=cuda
policy:
  type: gralp
  device: cuda
  push_to_hub: false
  horizon: 8
  planner_context: 4
  stage1_steps: 100000
  stage2_steps: 100000
steps: 200000
batch_size: 256
num_workers: 8
log_freq: 500
save_freq: 20000
wandb:
  enable: false
