#!/usr/bin/env bash
# CI: the Slurm job-array scripts (docs/slurm/) on a real single-node Slurm (Debian's slurm-wlm with
# munge) started here on localhost: a 3-task array builds the Transgraph shards of a small scene, a job
# depending on the array merges them, and the merged file must equal the single build byte for byte;
# then a 3-task drr array must write exactly the single run's per-pose files. Where the daemons cannot
# start, it says why and runs the same scripts with the job-array environment set by hand instead.
# Usage: bash .ci/slurm-test.sh BUILD_DIR (ctest runs it as the test slurm_job_array, label slow).
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
build=$(cd "${1:?usage: slurm-test.sh BUILD_DIR}" && pwd)
export DRRLAB="$build/src/app/drrlab"
work=$(mktemp -d /tmp/drrlab-slurm.XXXXXX)
export DEBIAN_FRONTEND=noninteractive
# Under CI (CI=true) Slurm is installed when missing; elsewhere the test uses what the machine has.
if [[ "${CI:-}" == true ]] && { ! command -v slurmctld > /dev/null || ! command -v munged > /dev/null; }; then
  sudo_cmd=(); [[ $(id -u) -ne 0 ]] && sudo_cmd=(sudo)
  "${sudo_cmd[@]}" apt-get install -y -qq slurm-wlm munge > "$work/apt.log" 2>&1 ||
    { "${sudo_cmd[@]}" apt-get update -qq > /dev/null && "${sudo_cmd[@]}" apt-get install -y -qq slurm-wlm munge > "$work/apt.log" 2>&1; }
fi

# A small scene: a voxelised Shepp-Logan head, one 32 x 32 imager, 5 poses, a coarse Transgraph.
cat > "$work/scene.json" << 'JSON'
{ "scene": "drrlab-1",
  "volume": { "phantom": "shepp-logan", "scale_mm": 50, "voxels": [32, 32, 32],
              "extent": [[-60, -60, -60], [60, 60, 60]] },
  "imagers": [ { "name": "ap", "source": [0, -500, 0],
                 "detector": { "center": [0, 300, 0], "u": [1, 0, 0], "v": [0, 0, -1],
                               "pixels": [32, 32], "spacing": [4, 4] } } ],
  "poses": [ { "parameterization": "euler", "values": [0, 0, 0, 0, 0, 0] },
             { "parameterization": "euler", "values": [1, 0, 0, 0, 2, 0] },
             { "parameterization": "euler", "values": [0, -1, 0, 1, 0, 0] },
             { "parameterization": "euler", "values": [0, 0, 2, 0, 0, -3] },
             { "parameterization": "euler", "values": [1, 1, 1, 1, 1, 1] } ],
  "render": { "method": "exact" },
  "output": { "path": "drr/a.exr" },
  "transgraph": { "nominal_pose": { "parameterization": "euler", "values": [0, 0, 0, 0, 0, 0] },
                  "pose_range": [[-2, 2], [-2, 2], [-2, 2], [-2, 2], [-2, 2], [-2, 2]],
                  "z_t": 1.0, "integrator": "trilinear", "value_type": "float32",
                  "c0_spacing_mm": 4.0, "c1_spacing_mm": 0.05 } }
JSON
cd "$work"
mkdir -p single
"$DRRLAB" -q transgraph build scene.json --out single/t.tg > /dev/null
"$DRRLAB" -q drr scene.json --out single/a.exr > /dev/null

start_slurm() {
  local d="$work/slurm" host
  host=$(hostname -s)
  mkdir -p "$d/state" "$d/spool" /run/munge
  chown munge:munge /run/munge 2> /dev/null || true
  [[ -s /etc/munge/munge.key ]] || { mungekey --create > /dev/null 2>&1 || return 1; }
  pgrep -x munged > /dev/null || runuser -u munge -- /usr/sbin/munged || return 1
  cat > "$d/slurm.conf" << CONF
ClusterName=drrlabci
SlurmctldHost=$host
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
StateSaveLocation=$d/state
SlurmdSpoolDir=$d/spool
SlurmctldPidFile=$d/slurmctld.pid
SlurmdPidFile=$d/slurmd.pid
SlurmctldLogFile=$d/slurmctld.log
SlurmdLogFile=$d/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
ReturnToService=2
MpiDefault=none
NodeName=$host CPUs=$(nproc) State=UNKNOWN
PartitionName=ci Nodes=ALL Default=YES MaxTime=INFINITE State=UP
CONF
  export SLURM_CONF="$d/slurm.conf"
  slurmctld || return 1
  slurmd || return 1
  for _ in $(seq 1 30); do
    sinfo -h -o %t 2> /dev/null | grep -q idle && return 0
    sleep 1
  done
  return 1
}

stop_slurm() {
  [[ -n "${SLURM_CONF:-}" ]] || return 0
  for f in slurmd slurmctld; do
    [[ -f "$work/slurm/$f.pid" ]] && kill "$(cat "$work/slurm/$f.pid")" 2> /dev/null || true
  done
}
trap stop_slurm EXIT

if [[ $(id -u) -eq 0 ]] && command -v slurmctld > /dev/null && start_slurm; then
  echo "slurm: single-node cluster up ($(sinfo -h -o '%P %D %t'))"
  mkdir -p array && cd array
  SUBMIT_WAIT=1 bash "$root/docs/slurm/submit.sh" 3 transgraph ../scene.json t.tg
  cmp t.tg ../single/t.tg
  echo "slurm: the 3-shard array's merged Transgraph equals the single build byte for byte"
  cp ../scene.json .
  SUBMIT_WAIT=1 bash "$root/docs/slurm/submit.sh" 3 drr scene.json
  for f in ../single/a_*.exr; do cmp "$f" "drr/$(basename "$f")"; done
  [[ $(ls drr | wc -l) -eq $(ls ../single/a_*.exr | wc -l) ]]
  echo "slurm: the 3-task drr array wrote exactly the single run's $(ls drr | wc -l) files, byte for byte"
else
  why="the Slurm daemons did not start (need root, munged and slurmd; logs in $work/slurm)"
  command -v slurmctld > /dev/null || why="Slurm is not installed (apt-get install slurm-wlm munge; CI installs it)"
  [[ $(id -u) -ne 0 ]] && why="not root: slurmctld and slurmd cannot be started"
  echo "slurm: $why; running the job-array scripts with SLURM_ARRAY_TASK_ID/COUNT set by hand instead"
  mkdir -p array && cd array
  for i in 0 1 2; do
    SLURM_ARRAY_TASK_ID=$i SLURM_ARRAY_TASK_COUNT=3 bash "$root/docs/slurm/drrlab_shard.sbatch" transgraph ../scene.json t.tg
  done
  "$DRRLAB" -q transgraph merge t.tg t.tg.shard-0-of-3 t.tg.shard-1-of-3 t.tg.shard-2-of-3 > /dev/null
  cmp t.tg ../single/t.tg
  cp ../scene.json .
  for i in 0 1 2; do
    SLURM_ARRAY_TASK_ID=$i SLURM_ARRAY_TASK_COUNT=3 bash "$root/docs/slurm/drrlab_shard.sbatch" drr scene.json > /dev/null
  done
  for f in ../single/a_*.exr; do cmp "$f" "drr/$(basename "$f")"; done
  echo "slurm (by hand): merged Transgraph and sharded DRRs equal the single runs byte for byte"
fi
stop_slurm
trap - EXIT
cd /
rm -rf "$work"
