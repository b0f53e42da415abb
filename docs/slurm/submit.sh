#!/usr/bin/env bash
# Submits a drrlab job array of N shards and, for a Transgraph, the merge as a job that depends on
# the whole array (afterok): the merged file is the single-machine build, byte for byte.
#   bash submit.sh N transgraph SCENE.json OUT.tg [sbatch options...]
#   bash submit.sh N drr SCENE.json [sbatch options...]        (per-pose files: nothing to merge)
# Prints the job ids; with SUBMIT_WAIT=1 waits for the last job and returns its exit status.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
DRRLAB=${DRRLAB:-drrlab}
n=${1:?usage: submit.sh N transgraph SCENE OUT | N drr SCENE}
mode=${2:?mode: transgraph or drr}
shift 2
case "$n" in '' | *[!0-9]* | 0) echo "submit.sh: N must be a positive integer, got \"$n\"" >&2; exit 2 ;; esac
wait_flag=()
case "$mode" in
  transgraph)
    scene=${1:?SCENE}
    out=${2:?OUT}
    shift 2
    array=$(DRRLAB="$DRRLAB" sbatch --parsable --export=ALL --array=0-$((n - 1)) "$@" \
      "$here/drrlab_shard.sbatch" transgraph "$scene" "$out")
    shards=()
    for ((i = 0; i < n; ++i)); do shards+=("$out.shard-$i-of-$n"); done
    [[ "${SUBMIT_WAIT:-0}" == 1 ]] && wait_flag=(--wait)
    merge=$(sbatch --parsable "${wait_flag[@]}" --dependency="afterok:${array}" --kill-on-invalid-dep=yes \
      --job-name=drrlab-merge --output="drrlab-merge-%j.out" "$@" \
      --wrap "$(printf '%q ' "$DRRLAB" -q transgraph merge "$out" "${shards[@]}")")
    echo "array ${array} (${n} shards), merge ${merge} -> ${out}"
    ;;
  drr)
    scene=${1:?SCENE}
    shift
    [[ "${SUBMIT_WAIT:-0}" == 1 ]] && wait_flag=(--wait)
    array=$(DRRLAB="$DRRLAB" sbatch --parsable --export=ALL "${wait_flag[@]}" --array=0-$((n - 1)) "$@" \
      "$here/drrlab_shard.sbatch" drr "$scene")
    echo "array ${array} (${n} shards)"
    ;;
  *)
    echo "submit.sh: unknown mode \"$mode\" (transgraph or drr)" >&2
    exit 2
    ;;
esac
