#!/usr/bin/env bash
# Curation as a job array: array task i curates the i-th sequence of SEQUENCES into OUT/tasks/SEQ.
#
#   jid=$(sbatch --parsable --array=0-N slurm/curate.sbatch OUT SEQUENCES CURATE_ARGS...)
#   sbatch --dependency=afterok:$jid --kill-on-invalid-dep=yes --job-name=curate-merge \
#          --output=OUT/merge-%j.out --wrap "curate merge OUT 'OUT/tasks/*'"
#
# SEQUENCES is a comma- or space-separated list (00,01,02); N is its length minus one. CURATE_ARGS go
# to `curate` unchanged (--dataset, --root, --kind, --set ...); --out, --sequences and --workers come
# from here (--workers = the task's CPUs). The merge writes OUT/manifest.parquet over every task's shards.
# Resubmitting the same command after a failure resumes: curate keeps complete shards and skips
# finished sequences (`--array=3,7` resubmits only those tasks).
#SBATCH --job-name=curate
#SBATCH --cpus-per-task=8
#SBATCH --time=24:00:00
#SBATCH --output=curate-%A_%a.out
set -euo pipefail

if [ $# -lt 2 ]; then
  echo "usage: sbatch --array=0-N curate.sbatch OUT SEQUENCES [CURATE_ARGS...] (SEQUENCES: 00,01,...)" >&2
  exit 2
fi
out=$1
sequence_list=$2
IFS=', ' read -r -a sequences <<< "$sequence_list"
shift 2
if [ -z "${SLURM_ARRAY_TASK_ID:-}" ]; then
  echo "curate.sbatch: not an array task; submit with --array=0-$(( ${#sequences[@]} - 1 ))" >&2
  exit 2
fi
if [ "$SLURM_ARRAY_TASK_ID" -ge "${#sequences[@]}" ]; then
  echo "curate.sbatch: array task $SLURM_ARRAY_TASK_ID but only ${#sequences[@]} sequences ($sequence_list)" >&2
  exit 2
fi
sequence=${sequences[$SLURM_ARRAY_TASK_ID]}
workers=${SLURM_CPUS_PER_TASK:-1}

# One thread per worker process: curate's pool already uses every CPU the task was given.
export OMP_NUM_THREADS=1
echo "curate.sbatch: job ${SLURM_ARRAY_JOB_ID}_${SLURM_ARRAY_TASK_ID} on $(hostname -s): sequence $sequence, $workers workers"
exec curate --out "$out/tasks/$sequence" --sequences "$sequence" --workers "$workers" --no-progress "$@"
