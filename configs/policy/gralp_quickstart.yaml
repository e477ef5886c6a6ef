# GRALP sized for the CPU quickstart (scripts/quickstart.sh): scripted RoboSuite demos, a 2-core CPU.
#   lerobot-train --config_path=configs/policy/gralp_quickstart.yaml \
#       --dataset.repo_id=local/lift-scripted --dataset.root=DATA --output_dir=OUT
# Command-line flags override any value here; --steps must be stage1_steps + stage2_steps.
# On 2 CPU cores LeRobotDataset loading is the bottleneck (~14 ms per sample for this 17-frame window): two loader
# workers with one torch thread per process (OMP_NUM_THREADS=1, set by the quickstart) give ~2 steps/s
# (docs/RESULTS.md, "Training throughput"). The planner context is 2 chunks; configs/policy/gralp_robosuite.yaml
# is the paper-sized run.
policy:
  type: gralp
  device: cpu
  push_to_hub: false
  horizon: 8
  planner_context: 2
  stage1_steps: 1500
  stage2_steps: 1500
steps: 3000
batch_size: 64
num_workers: 2
log_freq: 100
save_freq: 3000
seed: 1000
wandb:
  enable: false
