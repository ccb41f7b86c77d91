#!/usr/bin/env bash
# A Slurm cluster for the tests, on this machine: munged, slurmctld and one or two slurmd, each
# slurmd a host of its own (a network namespace with an address on a bridge that slurmctld
# reaches, and a UTS namespace with the node's name). It installs nothing: it needs root,
# Debian's `slurm-wlm` and `munge` (or the same programs from elsewhere) and iproute2.
#
#   cluster.sh start DIR NODES   writes DIR/slurm.conf, starts the daemons, waits until every
#                                node is idle; prints the nodes' names, one a line
#   cluster.sh kill-node DIR N   kills node N's slurmd and everything running on it (a lost host)
#   cluster.sh revive-node DIR N starts node N's slurmd again (the host is back)
#   cluster.sh stop DIR          stops every daemon and process of the cluster and removes its
#                                namespaces, bridge and /etc/hosts lines (safe to repeat)
#
# Clients find the cluster through SLURM_CONF=DIR/slurm.conf.
set -euo pipefail

command=${1:?usage: cluster.sh start|kill-node|revive-node|stop DIR [NODES|N]}
dir=${2:?usage: cluster.sh start|kill-node|revive-node|stop DIR [NODES|N]}

need() {
  command -v "$1" >/dev/null || { echo "cluster.sh: $1 is missing: install $2" >&2; exit 2; }
}

# Names and addresses follow from a tag kept in DIR, so that stop and kill-node find them.
tag_of() { cat "$dir/tag"; }
node_name() { echo "smnode$1-$(tag_of)"; }
netns_of() { echo "smns$1-$(tag_of)"; }
# 10.223.<tag % 250>.0/24: the controller is .1, node i is .(10 + i).
subnet_of() { echo "10.223.$(( $(tag_of) % 250 ))"; }

hosts_marker() { echo "# scenemotion test cluster $(tag_of)"; }

remove_hosts_lines() {
  # /etc/hosts may be a bind mount: rewrite it in place rather than renaming over it.
  local kept
  kept=$(grep -vF "$(hosts_marker)" /etc/hosts || true)
  printf '%s\n' "$kept" > /etc/hosts
}

kill_netns_processes() {
  local ns=$1 pids
  pids=$(ip netns pids "$ns" 2>/dev/null || true)
  [ -z "$pids" ] || kill -KILL $pids 2>/dev/null || true
}

start() {
  local nodes=${1:?usage: cluster.sh start DIR NODES}
  [ "$(id -u)" -eq 0 ] || { echo "cluster.sh: needs root (network namespaces, munged, slurmd)" >&2; exit 2; }
  need munged "Debian's munge package"
  need slurmctld "Debian's slurm-wlm package"
  need slurmd "Debian's slurm-wlm package"
  need sinfo "Debian's slurm-wlm package"
  need ip "Debian's iproute2 package"
  need nsenter "util-linux"
  need unshare "util-linux"

  mkdir -p "$dir"
  dir=$(cd "$dir" && pwd)
  echo $(( $$ % 100000 )) > "$dir/tag"
  local tag subnet bridge
  tag=$(tag_of)
  subnet=$(subnet_of)
  bridge="smbr$tag"
  echo "$nodes" > "$dir/nodes"
  mkdir -p "$dir/munge" "$dir/state" "$dir/log"
  # munged's socket must be reachable by every user; its key stays root's alone.
  chmod 755 "$dir/munge"

  # The network: a bridge in this namespace (the controller's side) and one veth into each node.
  ip link add "$bridge" type bridge
  ip addr add "$subnet.1/24" dev "$bridge"
  ip link set "$bridge" up
  local i
  for ((i = 0; i < nodes; i++)); do
    local ns addr
    ns=$(netns_of "$i")
    addr="$subnet.$((10 + i))"
    ip netns add "$ns"
    ip link add "smv$i-$tag" type veth peer name "eth0" netns "$ns"
    ip link set "smv$i-$tag" master "$bridge" up
    ip -n "$ns" addr add "$addr/24" dev eth0
    ip -n "$ns" link set eth0 up
    ip -n "$ns" link set lo up
    echo "$addr $(node_name "$i") $(hosts_marker)" >> /etc/hosts
  done

  # MUNGE, with a key of its own and its socket in DIR.
  head -c 1024 /dev/urandom > "$dir/munge/munge.key"
  chmod 400 "$dir/munge/munge.key"
  munged --force --key-file="$dir/munge/munge.key" --socket="$dir/munge/munge.socket" \
    --pid-file="$dir/munge/munged.pid" --log-file="$dir/log/munged.log" --seed-file="$dir/munge/seed" \
    < /dev/null > /dev/null 2>&1

  local ctl_port=$(( 17000 + tag % 1000 * 2 )) node_port=$(( 17001 + tag % 1000 * 2 ))
  {
    echo "ClusterName=smtest$tag"
    # The controller runs on this host, under its own name, reached at the bridge's address.
    echo "SlurmctldHost=$(hostname -s)($subnet.1)"
    echo "SlurmctldPort=$ctl_port"
    echo "SlurmdPort=$node_port"
    echo "SlurmUser=root"
    echo "MailProg=/bin/true"
    echo "SlurmdUser=root"
    # A requeued job is held for cred_expire + 1 s (121 s by default); 10 s keeps the tests short.
    echo "AuthType=auth/munge"
    echo "CredType=cred/munge"
    echo "AuthInfo=socket=$dir/munge/munge.socket,cred_expire=10"
    echo "StateSaveLocation=$dir/state"
    echo "SlurmdSpoolDir=$dir/spool-%n"
    echo "SlurmctldPidFile=$dir/slurmctld.pid"
    echo "SlurmdPidFile=$dir/slurmd-%n.pid"
    echo "SlurmctldLogFile=$dir/log/slurmctld.log"
    echo "SlurmdLogFile=$dir/log/slurmd-%n.log"
    echo "SlurmctldDebug=info"
    echo "SlurmdDebug=info"
    # No cgroups here: processes tracked by their parents, tasks not bound.
    echo "ProctrackType=proctrack/linuxproc"
    echo "TaskPlugin=task/none"
    echo "SelectType=select/cons_tres"
    echo "SelectTypeParameters=CR_CPU"
    echo "MpiDefault=none"
    echo "SwitchType=switch/none"
    echo "JobCompType=jobcomp/filetxt"
    echo "JobCompLoc=$dir/log/jobcomp.txt"
    echo "ReturnToService=2"
    echo "InactiveLimit=0"
    echo "KillWait=30"
    # The scheduler looks at pending jobs every few seconds (a requeued job waits for it).
    echo "SchedulerParameters=sched_interval=2,bf_interval=2"
    echo "MinJobAge=3600"
    # A lost node is marked down after 10 s without an answer.
    echo "SlurmdTimeout=10"
    # Four CPUs a node whatever the machine has, so that two nodes of a 2-core machine run two
    # tasks each.
    echo "SlurmdParameters=config_overrides"
    for ((i = 0; i < nodes; i++)); do
      echo "NodeName=$(node_name "$i") NodeAddr=$subnet.$((10 + i)) CPUs=4 State=UNKNOWN"
    done
    echo "PartitionName=test Nodes=ALL Default=YES MaxTime=INFINITE State=UP"
  } > "$dir/slurm.conf"
  export SLURM_CONF="$dir/slurm.conf"

  setsid slurmctld -D -i -f "$dir/slurm.conf" > "$dir/log/slurmctld.out" 2>&1 < /dev/null &
  for ((i = 0; i < nodes; i++)); do start_node "$i"; done

  local waited=0
  until [ "$(timeout 5 sinfo -h -N -t idle -o '%N' 2>/dev/null | sort -u | wc -l)" -eq "$nodes" ]; do
    if [ "$waited" -ge 60 ]; then
      echo "cluster.sh: the nodes did not come up idle within 60 s; sinfo says:" >&2
      timeout 5 sinfo -N >&2 || true
      tail -n 20 "$dir"/log/*.log "$dir"/log/*.out >&2 || true
      exit 1
    fi
    sleep 1
    waited=$((waited + 1))
  done
  for ((i = 0; i < nodes; i++)); do node_name "$i"; done
}

# Node N's slurmd, on its host: its network namespace, under its own host name.
start_node() {
  local i=$1 name
  name=$(node_name "$i")
  # `ip netns exec` would mount a /sys without the cgroup file system, which slurmd needs.
  setsid nsenter --net="/var/run/netns/$(netns_of "$i")" unshare --uts -- \
    sh -c "hostname '$name' && exec slurmd -D -N '$name' -f '$dir/slurm.conf'" \
    >> "$dir/log/slurmd-$name.out" 2>&1 < /dev/null &
}

kill_node() {
  local i=${1:?usage: cluster.sh kill-node DIR N}
  kill_netns_processes "$(netns_of "$i")"
}

stop() {
  [ -f "$dir/tag" ] || return 0
  local nodes i
  nodes=$(cat "$dir/nodes" 2>/dev/null || echo 0)
  for ((i = 0; i < nodes; i++)); do
    kill_netns_processes "$(netns_of "$i")"
    ip netns del "$(netns_of "$i")" 2>/dev/null || true
  done
  for pidfile in "$dir/slurmctld.pid" "$dir/munge/munged.pid"; do
    [ -f "$pidfile" ] && kill -KILL "$(cat "$pidfile")" 2>/dev/null || true
  done
  ip link del "smbr$(tag_of)" 2>/dev/null || true
  remove_hosts_lines
  rm -f "$dir/tag"
}

case "$command" in
  start) start "${3:-}" ;;
  kill-node) kill_node "${3:-}" ;;
  revive-node) dir=$(cd "$dir" && pwd); start_node "${3:?usage: cluster.sh revive-node DIR N}" ;;
  stop) stop ;;
  *) echo "cluster.sh: unknown command $command (start, kill-node, revive-node, stop)" >&2; exit 2 ;;
esac
