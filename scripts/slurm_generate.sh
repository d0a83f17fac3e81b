#!/bin/bash
# Generate a thickgen split as a SLURM array job: each array task builds a range of shards.
#
#   sbatch --array=0-49 scripts/slurm_generate.sh shapenet:/data/ShapeNetCore.v2 /data/sn train
#
# Arguments: SOURCE OUT [SPLIT] [extra `thickgen generate` flags...]
# Environment:
#   SHARDS_PER_TASK  shards per array task (default 10): task i runs --shard-range
#                    i*SHARDS_PER_TASK:(i+1)*SHARDS_PER_TASK of the global, deterministic plan
#   THICKGEN         the thickgen executable (default: thickgen on PATH)
#
# Every task plans the same shards (the plan depends only on the configuration and the
# source), writes only its own range, atomically, and skips shards that are already complete,
# so a failed or pre-empted task is simply resubmitted (`sbatch --array=17 ...`). The bytes
# do not depend on how the shards were split across tasks.
#
# Exit status 75 means a fault of the node (no working OpenGL, a missing library, out of
# memory, a full disk): nothing was blamed on a model; resubmit the task on another node
# (e.g. `sbatch --exclude=NODE --array=17 ...`) and it resumes.
#
# When all tasks are done, rebuild the manifest once (it lists every complete shard) and
# verify:
#   sbatch --dependency=afterany:$JOBID --wrap \
#       "thickgen generate SOURCE --out OUT --split SPLIT [same flags] && thickgen verify OUT"
# The final run skips every complete shard (and redoes any that are missing).
#
#SBATCH --job-name=thickgen
#SBATCH --cpus-per-task=16
#SBATCH --mem=32G
#SBATCH --time=04:00:00
#SBATCH --output=logs/thickgen-%A_%a.out
#SBATCH --requeue

set -euo pipefail

SOURCE=${1:?usage: slurm_generate.sh SOURCE OUT [SPLIT] [flags...]}
OUT=${2:?usage: slurm_generate.sh SOURCE OUT [SPLIT] [flags...]}
SPLIT=${3:-train}
shift $(( $# >= 3 ? 3 : $# ))
PER=${SHARDS_PER_TASK:-10}
TASK=${SLURM_ARRAY_TASK_ID:-0}
A=$(( TASK * PER ))
B=$(( A + PER ))
WORKERS=${SLURM_CPUS_PER_TASK:-$(nproc)}
THICKGEN=${THICKGEN:-thickgen}

export PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl}
mkdir -p logs "$OUT"
echo "task $TASK on $(hostname): shards $A:$B of $SOURCE -> $OUT ($SPLIT), $WORKERS workers"
exec "$THICKGEN" generate "$SOURCE" --out "$OUT" --split "$SPLIT" --workers "$WORKERS" \
    --shard-range "$A:$B" --no-progress "$@"
