#!/usr/bin/env bash
# The main job, end to end on a CPU: scripted RoboSuite demos -> LeRobotDataset -> lerobot-train GRALP
# (both stages, 10% of the episodes held out) -> lerobot-eval in RoboSuite on test seeds -> gralp-diagnose
# on the held-out episodes. Creates/reuses the project venv first.
#
#   scripts/quickstart.sh                   Lift, sized for a 2-core laptop CPU (17 minutes measured, see README)
#   scripts/quickstart.sh --task PickPlaceCan
#   scripts/quickstart.sh --long            4x the training steps
#   scripts/quickstart.sh --out DIR         where data, checkpoints and eval results go (default runs/quickstart)
#
# Anything after `--` is passed to lerobot-train (e.g. `-- --policy.device=cuda`).
set -euo pipefail

repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
task=Lift
scale=1
out="$repo/runs/quickstart"
episodes=""
eval_episodes=25
extra=()
while [[ $# -gt 0 ]]; do
    case "$1" in
        --task) task="$2"; shift 2 ;;
        --long) scale=4; shift ;;
        --out) out="$2"; shift 2 ;;
        --episodes) episodes="$2"; shift 2 ;;
        --eval-episodes) eval_episodes="$2"; shift 2 ;;
        --) shift; extra=("$@"); break ;;
        -h|--help) sed -n '2,11p' "$0"; exit 0 ;;
        *) echo "quickstart: unknown argument $1 (see --help)" >&2; exit 2 ;;
    esac
done

case "$task" in
    Lift) episodes="${episodes:-50}"; stage1=$((1500 * scale)); stage2=$((1500 * scale)) ;;
    PickPlaceCan) episodes="${episodes:-100}"; stage1=$((2500 * scale)); stage2=$((2500 * scale)) ;;
    *) echo "quickstart: --task must be Lift or PickPlaceCan, got $task" >&2; exit 2 ;;
esac

py="$("$repo/scripts/setup_env.sh")"
bin="$(dirname "$py")"
export MUJOCO_GL="${MUJOCO_GL:-egl}" HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 WANDB_MODE=disabled
# Two CPU cores: one intra-op thread per process (trainer + 2 loader workers) avoids oversubscription.
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"

name="$(echo "$task" | tr '[:upper:]' '[:lower:]')"
data="$out/data/$name-scripted"
train_dir="$out/train/$name"
eval_dir="$out/eval/$name"
repo_id="local/$name-scripted"
start=$(date +%s)

echo "== 1/4 collect $episodes scripted $task demos -> $data"
if [[ -f "$data/meta/info.json" ]]; then
    echo "   (reusing the existing dataset)"
else
    "$bin/gralp-collect" robosuite --task "$task" --episodes "$episodes" --seed 0 --root "$data" --repo-id "$repo_id"
fi

echo "== 2/4 lerobot-train --policy.type=gralp: stage 1 $stage1 steps, stage 2 $stage2 steps -> $train_dir"
rm -rf "$train_dir"
"$bin/lerobot-train" \
    --config_path="$repo/configs/policy/gralp_quickstart.yaml" \
    --dataset.repo_id="$repo_id" --dataset.root="$data" \
    --policy.stage1_steps="$stage1" --policy.stage2_steps="$stage2" --steps=$((stage1 + stage2)) \
    --save_freq=$((stage1 + stage2)) --output_dir="$train_dir" --dataset.eval_split=0.1 "${extra[@]}"
ckpt="$train_dir/checkpoints/last/pretrained_model"
train_end=$(date +%s)

# Test seeds (lerobot_gralp/protocol.py): the episodes no setting was chosen on.
echo "== 3/4 lerobot-eval --env.type=robosuite --env.task=$task: $eval_episodes episodes (test seeds) -> $eval_dir"
rm -rf "$eval_dir"
"$bin/lerobot-eval" --policy.path="$ckpt" --env.type=robosuite --env.task="$task" \
    --eval.n_episodes="$eval_episodes" --eval.batch_size=5 --eval.use_async_envs=false \
    --seed=200000 --output_dir="$eval_dir"
end=$(date +%s)

echo "== 4/4 gralp-diagnose: the critic and decoder on the held-out episodes"
"$bin/gralp-diagnose" "$ckpt" --repo-id "$repo_id" --root "$data" | tee "$eval_dir/diagnose.txt" | head -n -1

"$py" - "$eval_dir/eval_info.json" <<'EOF'
import json, sys
info = json.load(open(sys.argv[1]))["overall"]
print(f"success rate: {info['pc_success']:.1f}% over {info['n_episodes']} episodes "
      f"(avg sum reward {info['avg_sum_reward']:.3f})")
EOF
echo "checkpoint:   $ckpt"
echo "eval info:    $eval_dir/eval_info.json"
echo "diagnosis:    $eval_dir/diagnose.txt (its last line is the JSON report)"
echo "videos:       $eval_dir/videos/"
echo "time:         collect+train $(( (train_end - start) / 60 )) min, eval $(( (end - train_end) / 60 )) min, total $(( (end - start) / 60 )) min"
