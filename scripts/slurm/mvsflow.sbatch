#!/bin/bash
# mvsflow on a Slurm cluster: one graph, its reference views split over a
# job array, then one gather job that stitches and evaluates.
#
#   scripts/slurm/submit.sh N GRAPH OUT [mvsflow run options...]
#
# submits both: `sbatch --array=0-(N-1)` of this script in shard mode (task
# I runs `mvsflow run GRAPH --shard I/N --out OUT`: the views at positions
# k % N == I, their per-view outputs, and the gather nodes' inputs in
# OUT/shards/shard-I-of-N/), then this script in gather mode with
# `--dependency=afterok:<array job>` (`mvsflow run GRAPH --gather --out OUT`).
# `bench-shard dtu|tnt [bench options...]` and `bench-gather dtu|tnt ...`
# do the same for a benchmark (`mvsflow bench ... --shard I/N`, then
# `mvsflow bench ... --gather`, which writes the table and fails while a
# scene is unscored); `submit.sh N bench dtu ...` submits both.
# By hand, the same is:
#
#   jid=$(sbatch --parsable --array=0-7 scripts/slurm/mvsflow.sbatch shard g.toml out)
#   sbatch --dependency=afterok:$jid scripts/slurm/mvsflow.sbatch gather g.toml out
#
# OUT must be on a file system every node sees. Options after OUT go to
# every `mvsflow run` (`--set weights=train_DTU.pth`, `--memory-budget 8G`);
# shards and gather must get the same `--set` values (the gather refuses
# shards of another graph). If a shard fails, afterok never releases the
# gather: rerun that shard (`sbatch --array=I ... shard ...`), then submit
# the gather alone. Environment: MVSFLOW (the binary, default `mvsflow` on
# PATH), MVSFLOW_SHARDS (N; submit.sh sets it, else SLURM_ARRAY_TASK_COUNT).
# The resources below suit a CPU node; adjust them (or override them on the
# sbatch command line, e.g. `--gres=gpu:1` for the network on a GPU).
#
#SBATCH --job-name=mvsflow
#SBATCH --cpus-per-task=8
#SBATCH --mem=32G
#SBATCH --time=08:00:00
#SBATCH --output=mvsflow-%x-%A_%a.out

set -euo pipefail

usage() {
    echo "usage: mvsflow.sbatch shard|gather GRAPH OUT [mvsflow run options...]" >&2
    echo "       mvsflow.sbatch bench-shard|bench-gather dtu|tnt [mvsflow bench options...]" >&2
    exit 2
}
[ $# -ge 2 ] || usage
mode=$1
shift
bin=${MVSFLOW:-mvsflow}
threads=${SLURM_CPUS_PER_TASK:-0}

# The array task's shard, I/N.
task_shard() {
    if [ -z "${SLURM_ARRAY_TASK_ID:-}" ]; then
        echo "mvsflow.sbatch $mode: not a job array task (submit with sbatch --array=0-(N-1))" >&2
        exit 2
    fi
    shards=${MVSFLOW_SHARDS:-${SLURM_ARRAY_TASK_COUNT:-}}
    if [ -z "$shards" ]; then
        echo "mvsflow.sbatch $mode: set MVSFLOW_SHARDS to the number of shards" >&2
        exit 2
    fi
    echo "$SLURM_ARRAY_TASK_ID/$shards"
}

case $mode in
shard | gather)
    [ $# -ge 2 ] || usage
    graph=$1
    out=$2
    shift 2
    if [ "$mode" = shard ]; then
        shard=$(task_shard)
        exec "$bin" run "$graph" --out "$out" --shard "$shard" \
            --threads "$threads" --no-progress "$@"
    fi
    exec "$bin" run "$graph" --out "$out" --gather --threads "$threads" --no-progress "$@"
    ;;
bench-shard)
    which=$1
    shift
    shard=$(task_shard)
    exec "$bin" bench "$which" --shard "$shard" --threads "$threads" --no-progress "$@"
    ;;
bench-gather)
    which=$1
    shift
    exec "$bin" bench "$which" --gather --no-progress "$@"
    ;;
*)
    usage
    ;;
esac
