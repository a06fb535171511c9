#!/usr/bin/env bash
# Multi-node DDP training, one srun task per GPU, preemption-safe: requeued and resumed.
#
#   sbatch --nodes=4 slurm/train.sbatch CONFIG [key=value ...]
#   sbatch --nodes=1 --ntasks-per-node=2 --gpus-per-node=0 --cpus-per-task=1 slurm/train.sbatch CONFIG device=cpu
#
# --ntasks-per-node must equal the GPUs per node (each rank takes the GPU of its SLURM_LOCALID).
# rap-train reads its rank from SLURM_PROCID / SLURM_STEP_NUM_TASKS / SLURM_LOCALID and rendezvous on
# the step's first host (train/distributed.py); device=cpu (or a node without GPUs) uses gloo.
#
# Stop and requeue. --signal=B:USR1@120 sends SIGUSR1 to this batch shell 120 s before the time limit;
# the trap below forwards it (and SIGTERM) to srun, which relays it to every task on every node. The
# ranks agree at the next step boundary, rank 0 writes a checkpoint and, after SIGUSR1, runs `scontrol
# requeue $SLURM_JOB_ID` (train/trainer.py); all exit with 75. The requeued job runs this script again
# and `--resume auto` continues from the newest valid checkpoint in the run's out_dir. The batch shell
# is the one signalled (B:) so that both ways of sending the warning by hand work:
#   scancel --signal=USR1 --batch JOB   this shell forwards it: checkpoint, requeue
#   scancel --signal=USR1 JOB           the steps directly: checkpoint, requeue
#   scancel JOB                         SIGTERM everywhere: checkpoint (if a step boundary comes before
#                                       SLURM's KillWait), no requeue (loop.requeue_on_sigterm=false)
# Without B:, a USR1 sent to the batch shell would kill it (bash's default action) and end the job
# without a checkpoint.
#SBATCH --job-name=rap-train
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=8
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=8
#SBATCH --time=48:00:00
#SBATCH --requeue
#SBATCH --signal=B:USR1@120
#SBATCH --open-mode=append
#SBATCH --output=rap-train-%j.out
set -uo pipefail

if [ $# -lt 1 ]; then
  echo "usage: sbatch [--nodes=N ...] train.sbatch CONFIG [key=value ...]" >&2
  exit 2
fi
config=$1
shift
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-${SLURM_CPUS_PER_TASK:-1}}

echo "train.sbatch: job $SLURM_JOB_ID (restart ${SLURM_RESTART_COUNT:-0}) on $SLURM_JOB_NODELIST:" \
     "$SLURM_NTASKS tasks, config $config $*"
step=""  # srun's pid, once it runs
forward() {
  echo "train.sbatch: SIG$1 received, forwarding it to the training ranks"
  interrupted=1
  kill -s "$1" "$step" 2>/dev/null
}
trap 'forward USR1' USR1
trap 'forward TERM' TERM

# srun runs in the background because bash runs no trap while a foreground command runs; a trapped
# signal ends `wait` early (status > 128), so wait again until the step itself has ended.
# srun --cpus-per-task: Slurm >= 22.11 no longer passes the job's value on to steps.
srun --cpus-per-task="${SLURM_CPUS_PER_TASK:-1}" rap-train --config "$config" --resume auto "$@" &
step=$!
while true; do
  interrupted=0
  wait "$step"
  rc=$?
  [ "$interrupted" = 1 ] || break
done
echo "train.sbatch: rap-train exited with $rc"
exit "$rc"
