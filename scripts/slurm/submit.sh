#!/bin/bash
# Submit an mvsflow graph as N shards (a Slurm job array) and a gather job
# that starts when every shard succeeded; prints both job ids.
#
#   scripts/slurm/submit.sh N GRAPH OUT [mvsflow run options...]
#   scripts/slurm/submit.sh N bench dtu|tnt [mvsflow bench options...]
#
# The second form shards a benchmark's scenes (`mvsflow bench ... --shard
# I/N`) and gathers its table (`mvsflow bench ... --gather`); give the same
# bench options (--data, --gt, --out, ...) as for one process.
# Extra sbatch options for both jobs: SBATCH_OPTS="--partition=cpu --account=x".
# See mvsflow.sbatch for what each job runs.
set -euo pipefail

if [ $# -lt 3 ]; then
    echo "usage: submit.sh N GRAPH OUT [mvsflow run options...]" >&2
    echo "       submit.sh N bench dtu|tnt [mvsflow bench options...]" >&2
    exit 2
fi
n=$1
shift
case $n in
'' | *[!0-9]* | 0)
    echo "submit.sh: N must be a positive number of shards, got \`$n\`" >&2
    exit 2
    ;;
esac
here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
script=$here/mvsflow.sbatch
shard=shard
gather=gather
if [ "$1" = bench ]; then
    shift
    shard=bench-shard
    gather=bench-gather
fi
# shellcheck disable=SC2086 # SBATCH_OPTS is a list of options
array=$(sbatch --parsable ${SBATCH_OPTS:-} --export=ALL,MVSFLOW_SHARDS="$n" \
    --array="0-$((n - 1))" "$script" "$shard" "$@")
array=${array%%;*} # --parsable prints `id` or `id;cluster`
# shellcheck disable=SC2086
gather=$(sbatch --parsable ${SBATCH_OPTS:-} --dependency="afterok:$array" \
    --output="mvsflow-gather-%j.out" "$script" "$gather" "$@")
gather=${gather%%;*}
echo "shards: job array $array (0-$((n - 1))); gather: job $gather (after every shard succeeded)"
