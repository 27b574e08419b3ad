#!/usr/bin/env bash
# One long-lived fetalfarm worker per allocated node, each using all of its node's cores,
# pulling tasks from a coordinator until the allocation ends. Never one Slurm job per model
# run: a worker takes thousands of tasks.
#
#   export FETALFARM_COORDINATOR=https://coordinator.example:7070
#   export FETALFARM_WORKER_TOKEN_FILE=$HOME/.fetalfarm/worker-token   # mode 600: the worker
#                                   # refuses a token file others may read; make one with
#                                   # deploy/make-tokens.sh file ~/.fetalfarm/worker-token
#   export FETALFARM_CA=$HOME/.fetalfarm/ca.pem   # a private CA of the coordinator's TLS
#                                                 # certificate (optional)
#   sbatch --nodes=8 deploy/slurm/fetalfarm-workers.sbatch
#
#SBATCH --job-name=fetalfarm-workers
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=1
#SBATCH --exclusive
#SBATCH --time=12:00:00
#SBATCH --signal=TERM@120
#SBATCH --output=fetalfarm-workers-%j.log
set -euo pipefail

: "${FETALFARM_COORDINATOR:?set FETALFARM_COORDINATOR to the URL of the coordinator}"
if [ -z "${FETALFARM_WORKER_TOKEN:-}" ] && [ -z "${FETALFARM_WORKER_TOKEN_FILE:-}" ]; then
    echo "set FETALFARM_WORKER_TOKEN or FETALFARM_WORKER_TOKEN_FILE" >&2
    exit 1
fi
# The workers would refuse it on every node: say so once, here.
if [ -z "${FETALFARM_WORKER_TOKEN:-}" ] && [ -n "$(find "$FETALFARM_WORKER_TOKEN_FILE" -maxdepth 0 -perm /077 2>/dev/null)" ]; then
    echo "$FETALFARM_WORKER_TOKEN_FILE: others may read it; make it private: chmod 600 $FETALFARM_WORKER_TOKEN_FILE" >&2
    exit 1
fi
WORKER="${FETALFARM_WORKER:-fetalfarm-worker}"
CORES="${SLURM_CPUS_ON_NODE:-$(nproc)}"
CA_ARGS=()
if [ -n "${FETALFARM_CA:-}" ]; then
    CA_ARGS=(--ca "$FETALFARM_CA")
fi

# Slurm sends SIGTERM 120 s before the time limit (--signal): the workers drain, finishing
# their tasks or handing them back, well before the allocation is killed.
srun --ntasks-per-node=1 --cpus-per-task="$CORES" --kill-on-bad-exit=0 \
    "$WORKER" --coordinator "$FETALFARM_COORDINATOR" --slots 1 --threads "$CORES" \
    ${CA_ARGS[@]+"${CA_ARGS[@]}"} --drain-timeout 100   # named by host name
