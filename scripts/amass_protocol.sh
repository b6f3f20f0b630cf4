#!/usr/bin/env bash
# AvatarPoser's AMASS protocols (ECCV 2022, Table 1): build the data, train, evaluate, print the table.
#   bash scripts/amass_protocol.sh AMASS_DIR BODY_MODEL_DIR [SPLIT_DIR] [WORK_DIR]
# AMASS_DIR       AMASS/<Subset>/<Subject>/<take>_poses.npz (SMPL+H G); subset names of any release
# BODY_MODEL_DIR  SMPL+H models BODY_MODEL_DIR/{male,female,neutral}/model.npz
# SPLIT_DIR       the official data_split folder (github.com/eth-siplab/AvatarPoser) for protocol 1
# WORK_DIR        lists, data sets, runs and eval JSONs (default runs/amass); every step is resumable
# Environment: PROTOCOLS ("1 2"), MODEL (avatarposer|default; avatarposer), ITERS (training steps, else
# MINUTES, default 60, per protocol), BATCH_SIZE (default: the model's preset), WORKERS (data build, 2),
# THREADS (torch threads, 1), IK (none|fast|adam; fast), PYTHON (.venv/bin/python). See docs/amass.md.
set -euo pipefail
if [ $# -lt 2 ] || [ $# -gt 4 ]; then
  sed -n '2,10p' "$0" >&2
  exit 2
fi
AMASS=$(realpath "$1")
BODY=$(realpath "$2")
SPLITS=${3:-}
[ -n "$SPLITS" ] && SPLITS=$(realpath "$SPLITS")
W=${4:+$(realpath -m "$4")}
cd "$(dirname "$0")/.."
W=${W:-$PWD/runs/amass}
PY=${PYTHON:-.venv/bin/python}
A="$PY -m avatarposer"
PROTOCOLS=${PROTOCOLS:-1 2}
MODEL=${MODEL:-avatarposer}
if [ -n "${ITERS:-}" ]; then BUDGET="--iters $ITERS"; else BUDGET="--minutes ${MINUTES:-60}"; fi
WORKERS=${WORKERS:-2}
THREADS=${THREADS:-1}
IK=${IK:-fast}
BATCH=(); [ -n "${BATCH_SIZE:-}" ] && BATCH=(--batch-size "$BATCH_SIZE")
mkdir -p "$W/lists"

# 1. File lists relative to AMASS_DIR: protocol 1 from the official split lists, protocol 2 by subset.
$PY - "$AMASS" "$W/lists" "$SPLITS" $PROTOCOLS <<'EOF'
import json, sys
from avatarposer.evaluate.protocols import write_protocol_lists
amass, out, splits, *protocols = sys.argv[1:]
summary = write_protocol_lists(amass, out, splits or None, tuple(int(p) for p in protocols))
missing = summary.get("protocol2", {}).get("missing_train_subsets")
if missing:
    print(f"protocol 2: training without the subsets absent from {amass}: {', '.join(missing)}", file=sys.stderr)
print("file lists:", json.dumps(summary))
EOF

ROWS=()
for p in $PROTOCOLS; do
  D="$W/protocol$p/data" R="$W/protocol$p/$MODEL"
  # 2. Data at 60 fps with the subjects' own skeletons; the test lists form the test split.
  if [ "$p" = 1 ]; then
    TEST=("$W/lists/protocol1_test.txt")
  else
    TEST=("$W"/lists/protocol2_test_*.txt)
  fi
  $A data build "$W/lists/protocol${p}_train.txt" --test-sources "${TEST[@]}" --out "$D" --fps 60 \
    --body-model "$BODY" --amass-root "$AMASS" --workers "$WORKERS"
  # 3. Train (resume, with the run's saved settings, when a checkpoint is there).
  if [ -f "$R/ckpt.pt" ]; then RUN=(--resume); else RUN=("${BATCH[@]}"); fi
  $A train --data "$D" --out "$R" --model "$MODEL" $BUDGET --threads "$THREADS" "${RUN[@]}"
  # 4. Evaluate: protocol 1 on its whole test split, protocol 2 on each test subset.
  if [ "$p" = 1 ]; then
    $A eval --checkpoint "$R/ckpt.pt" --data "$D" --ik "$IK" --json "$W/protocol1/eval.json" > "$W/protocol1/eval.md"
    ROWS+=("Protocol 1" "CMU+BMLrub+HDM05" "$W/protocol1/eval.json")
  else
    $PY -c 'import sys; from avatarposer.evaluate.protocols import write_subset_splits; print("protocol 2 test clips:", write_subset_splits(sys.argv[1]))' "$D"
    for s in Transitions_mocap HumanEva; do
      $A eval --checkpoint "$R/ckpt.pt" --data "$D" --split "test_$s" --ik "$IK" \
        --json "$W/protocol2/eval_$s.json" > "$W/protocol2/eval_$s.md"
      ROWS+=("Protocol 2" "$s" "$W/protocol2/eval_$s.json")
    done
  fi
done

# 5. Table 1.
$PY - "${ROWS[@]}" <<'EOF' | tee "$W/table1.md"
import sys
from avatarposer.evaluate.protocols import table_1
args = sys.argv[1:]
print(table_1([tuple(args[i:i + 3]) for i in range(0, len(args), 3)]), end="")
EOF
