#!/usr/bin/env bash
# A single-node Slurm cluster (slurmctld + slurmd + munged) on loopback,
# without systemd, all state under DIR. Used by tests/slurm_executor.rs.
#   tests/slurm/cluster.sh start DIR   install if missing, start, wait for the node
#   tests/slurm/cluster.sh stop DIR    stop the daemons started by `start` (by pid)
#   tests/slurm/cluster.sh logs DIR    print the daemons' logs
# After `start`, clients need SLURM_CONF=DIR/slurm.conf.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
cmd="${1:?usage: cluster.sh start|stop|logs DIR}"
dir="${2:?usage: cluster.sh start|stop|logs DIR}"
mkdir -p "$dir"
dir="$(cd "$dir" && pwd)"
# The daemons run as root (slurmd starts jobs as the submitting user).
if [ "$(id -u)" -ne 0 ]; then as_root=sudo; else as_root=; fi

install_missing() {
  local missing=()
  command -v slurmctld >/dev/null 2>&1 && command -v slurmd >/dev/null 2>&1 \
    && command -v sbatch >/dev/null 2>&1 || missing+=(slurm-wlm)
  command -v munged >/dev/null 2>&1 || missing+=(munge)
  if [ ${#missing[@]} -gt 0 ]; then
    echo "cluster: installing ${missing[*]}" >&2
    $as_root apt-get update -q
    DEBIAN_FRONTEND=noninteractive $as_root apt-get install -y -q "${missing[@]}"
  fi
}

free_port() {
  python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])'
}

stop_pid() {
  local f="$1"
  [ -f "$f" ] || return 0
  local pid
  pid="$(cat "$f")"
  if [ -n "$pid" ] && $as_root kill -0 "$pid" 2>/dev/null; then
    $as_root kill "$pid" 2>/dev/null || true
    for _ in $(seq 50); do $as_root kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
    $as_root kill -0 "$pid" 2>/dev/null && $as_root kill -9 "$pid" 2>/dev/null || true
  fi
  rm -f "$f"
}

case "$cmd" in
start)
  install_missing
  mkdir -p "$dir/munge" "$dir/state" "$dir/spool"
  if [ ! -f "$dir/munge/key" ]; then
    $as_root dd if=/dev/urandom bs=1 count=1024 of="$dir/munge/key" status=none
    $as_root chmod 0400 "$dir/munge/key"
  fi
  # The key stays private (0400); clients need to reach the socket.
  chmod 0755 "$dir/munge"
  $as_root munged --force --key-file "$dir/munge/key" --socket "$dir/munge/munge.socket" \
    --pid-file "$dir/munge/munged.pid" --log-file "$dir/munge/munged.log" \
    --seed-file "$dir/munge/seed"
  # munged daemonizes and writes its own pid file.
  for _ in $(seq 50); do [ -S "$dir/munge/munge.socket" ] && break; sleep 0.1; done
  cp "$dir/munge/munged.pid" "$dir/munged.pid.started"
  sed -e "s|@DIR@|$dir|g" -e "s|@CPUS@|$(nproc)|g" \
      -e "s|@CTLD_PORT@|$(free_port)|g" -e "s|@SLURMD_PORT@|$(free_port)|g" \
      "$here/slurm.conf.in" > "$dir/slurm.conf"
  export SLURM_CONF="$dir/slurm.conf"
  $as_root slurmctld -D -i -f "$dir/slurm.conf" > "$dir/slurmctld.out" 2>&1 &
  echo $! > "$dir/slurmctld.pid.started"
  $as_root slurmd -D -f "$dir/slurm.conf" -N localhost > "$dir/slurmd.out" 2>&1 &
  echo $! > "$dir/slurmd.pid.started"
  for i in $(seq 120); do
    state="$(sinfo -h -N -n localhost -o %t 2>/dev/null || true)"
    if [ "$state" = "idle" ]; then
      echo "cluster: node localhost idle after ${i} checks; SLURM_CONF=$SLURM_CONF" >&2
      exit 0
    fi
    sleep 0.5
  done
  echo "cluster: node did not become idle (last state: '${state:-none}')" >&2
  exit 1
  ;;
stop)
  stop_pid "$dir/slurmd.pid.started"
  stop_pid "$dir/slurmctld.pid.started"
  stop_pid "$dir/munged.pid.started"
  ;;
logs)
  for f in slurmctld.log slurmd.log slurmctld.out slurmd.out munge/munged.log; do
    [ -f "$dir/$f" ] || continue
    echo "===== $dir/$f"
    tail -n 200 "$dir/$f"
  done
  ;;
*)
  echo "usage: cluster.sh start|stop|logs DIR" >&2
  exit 2
  ;;
esac
