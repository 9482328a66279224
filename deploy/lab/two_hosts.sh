#!/usr/bin/env bash
# Two farside hosts on one machine: network namespaces joined by a veth pair.
#
#   farside-remote (10.77.0.1/30)  fs-remote <==veth==> fs-local  farside-local (10.77.0.2/30)
#   `farside remote` router on      ^                              `farside local`, its router
#   tcp/10.77.0.1:7447               `cut` takes the link down      connects to 10.77.0.1:7447
#
# Each site runs in its own namespace with its own loopback, so its services reach their
# router on 127.0.0.1 / its own address exactly as on a real host, and the only path between
# the sites is the veth link: Zenoh over TCP between 10.77.0.2 and 10.77.0.1.
#
# Needs root (ip netns). Usage: deploy/lab/two_hosts.sh COMMAND [ARGS]
#   up                          make both namespaces and the link (removes leftovers first)
#   down                        stop every process in both namespaces, remove them
#   run-remote [-d] [ARGS...]   farside remote --listen tcp/10.77.0.1:7447 LINK ARGS, in farside-remote
#   run-local  [-d] [ARGS...]   farside local --connect tcp/10.77.0.1:7447 LINK ARGS, in farside-local
#                               LINK: --secure $LAB_SECURE when set (a `farside certs` directory made
#                               with --host 10.77.0.1: TLS, mutual authentication, the remote's ACL),
#                               else --insecure for the remote (plain TCP; the veth pair is a private
#                               /30 between two namespaces of this machine, reachable from nowhere else)
#                               (-d: detached, log in $STATE_DIR/SITE.log; else in the foreground)
#   exec remote|local CMD...    any command inside a site's namespace (an operator tool, a client)
#   cut | restore               link down (both veth ends) / up again
#   kill-router remote|local    SIGKILL that site's supervisor (see below)
#   restart-router remote|local kill it, then start it again detached with the same ARGS
#   ping [local|remote]         one ICMP echo from that side to the other (default local)
#   netem 'delay 50ms loss 1%'  kernel netem on both veth ends, where the kernel has it
#   loss PCT | loss off         drop PCT % of the packets arriving on each veth end (both ways),
#                               real kernel loss by nftables (netem is missing on many kernels);
#                               loopback inside each namespace is untouched
#
#   outbound-only on|off        the remote's namespace refuses every inbound connection (nftables:
#                               only packets of connections it opened come in), as a robot behind
#                               carrier NAT or a firewall; use it with LAB_TOPOLOGY=dial-out or relay
#   run-relay [-d] [ARGS...]    farside relay in farside-relay, listening on both of its links
#   status                      namespaces, link state, addresses, reachability, processes
#
# LAB_LINK=udp runs the link over Zenoh's reliable UDP (udp/...?rel=1;multistream=1,
# one stream per priority) instead of TCP; with LAB_SECURE it is QUIC with the certificates.
# LAB_SECURE works in every topology: make the certificates with every address a site dials
# (farside certs DIR --host 10.77.0.1 --host 10.77.0.2 --host 10.77.1.1 --host 10.77.2.1).
#
# LAB_TOPOLOGY says who dials whom (deploy/README.md, "Topologies"):
#   dial-in   (default) the local site dials the remote's router on 10.77.0.1
#   dial-out  the robot dials out: the local router listens on 10.77.0.2 (and on loopback for its
#             services), the remote's router listens on loopback only and connects to it
#   relay     both dial `farside relay` in a third namespace, farside-relay, joined to each site by
#             a veth of its own (remote 10.77.1.2 <-> 10.77.1.1 relay 10.77.2.1 <-> 10.77.2.2 local;
#             it forwards no IP packets, so the sites reach each other only through the relay's router;
#             `cut` the direct veth to be sure)
#
# Killing a router: the Zenoh router lives inside the `farside remote` / `farside local`
# supervisor process, and every service of that site is its child with PR_SET_PDEATHSIG, so
# `kill-router SITE` SIGKILLs the supervisor and the whole site goes down with it (like its
# host losing power); whatever is still alive in that namespace 3 s later is killed too. To
# bring it back: `restart-router SITE` (repeats the ARGS of the last run-SITE), or run
# `run-SITE [ARGS]` yourself. The other site keeps running and reconnects by itself.
#
# Adapting this to two real hosts: skip `up`/`down`; make certificates once
# (`farside certs certs/ --host <robot-ip>`, see the README's Security section), then on the
# robot's host run
#   farside remote --secure certs/ --listen tcp/<robot-ip>:7447
# and on the operator's host
#   farside local --secure certs/ --connect tls/<robot-ip>:7447
# (the Zenoh JSON5 files in deploy/zenoh/ hold the router settings). For `cut`/`restore`
# use `ip link set <iface> down|up` on a link you are not logged in through, or
#   iptables -I INPUT -s <peer-ip> -j DROP   /   iptables -D INPUT -s <peer-ip> -j DROP
# on one host; for kill-router, kill the supervisor PID (systemd: deploy/systemd/).
# Every address and name below can be overridden from the environment.
set -euo pipefail

NS_REMOTE=${NS_REMOTE:-farside-remote}
NS_LOCAL=${NS_LOCAL:-farside-local}
VETH_REMOTE=${VETH_REMOTE:-fs-remote}      # the end inside the remote namespace
VETH_LOCAL=${VETH_LOCAL:-fs-local}         # the end inside the local namespace
ADDR_REMOTE=${ADDR_REMOTE:-10.77.0.1}
ADDR_LOCAL=${ADDR_LOCAL:-10.77.0.2}
PREFIX_LEN=${PREFIX_LEN:-30}               # a private /30: exactly these two hosts
PORT=${PORT:-7447}                         # the remote router's port
LAB_LINK=${LAB_LINK:-tcp}                  # tcp | udp: the link between the routers
UDP_OPTIONS="rel=1;multistream=1"  # as common/zenoh_session.py UDP_LINK_OPTIONS
case $LAB_LINK in
  tcp) LAB_LISTEN=${LAB_LISTEN:-tcp/$ADDR_REMOTE:$PORT} ;;
  udp) LAB_LISTEN=${LAB_LISTEN:-udp/$ADDR_REMOTE:$PORT?$UDP_OPTIONS} ;;
  *) echo "two_hosts.sh: LAB_LINK must be tcp or udp, not '$LAB_LINK'" >&2; exit 1 ;;
esac
LAB_CONNECT=${LAB_CONNECT:-$LAB_LISTEN}   # what the local router connects to (tls/ with LAB_SECURE)
LAB_TOPOLOGY=${LAB_TOPOLOGY:-dial-in}      # dial-in | dial-out | relay: who dials whom
case $LAB_TOPOLOGY in dial-in|dial-out|relay) ;; *) echo "two_hosts.sh: LAB_TOPOLOGY must be dial-in, dial-out or relay, not '$LAB_TOPOLOGY'" >&2; exit 1 ;; esac
NS_RELAY=${NS_RELAY:-farside-relay}
VETH_RELAY_R=${VETH_RELAY_R:-fs-relay-r}   # in the relay, towards the remote
VETH_R_RELAY=${VETH_R_RELAY:-fs-r-relay}   # in the remote, towards the relay
VETH_RELAY_L=${VETH_RELAY_L:-fs-relay-l}   # in the relay, towards the local site
VETH_L_RELAY=${VETH_L_RELAY:-fs-l-relay}   # in the local site, towards the relay
ADDR_RELAY_R=${ADDR_RELAY_R:-10.77.1.1}    # the relay's address on the remote's side (remote: 10.77.1.2)
ADDR_RELAY_L=${ADDR_RELAY_L:-10.77.2.1}    # the relay's address on the local side (local: 10.77.2.2)
LOCAL_SERVICES=tcp/127.0.0.1:7448          # the local site's own services (its site file's default)
link_at() {  # the link endpoint at HOST:PORT over LAB_LINK
  if [[ $LAB_LINK == udp ]]; then echo "udp/$1:$PORT?$UDP_OPTIONS"; else echo "tcp/$1:$PORT"; fi
}
LAB_SECURE=${LAB_SECURE:-}                 # a `farside certs` directory: both sites run --secure with it
STATE_DIR=${STATE_DIR:-/run/farside-lab}   # pid files, saved arguments, logs
REPO_DIR=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
PYTHON=${PYTHON:-python3}
# The farside command; a word list, e.g. FARSIDE=farside once the package is installed.
read -r -a FARSIDE_CMD <<< "${FARSIDE:-$PYTHON -m common.cli}"

die() { echo "two_hosts.sh: $*" >&2; exit 1; }
need_root() { [[ $(id -u) -eq 0 ]] || die "needs root (ip netns); try: sudo $0 $*"; }
ns_of() {
  case ${1:-} in
    remote) echo "$NS_REMOTE" ;;
    local) echo "$NS_LOCAL" ;;
    relay) echo "$NS_RELAY" ;;
    *) die "expected 'remote' or 'local', not '${1:-}'" ;;
  esac
}
ns_exists() { ip netns list | awk '{print $1}' | grep -qx "$1"; }

up() {
  down >/dev/null 2>&1 || true  # leftovers of an earlier run
  ip netns add "$NS_REMOTE"
  ip netns add "$NS_LOCAL"
  ip link add "$VETH_REMOTE" netns "$NS_REMOTE" type veth peer name "$VETH_LOCAL" netns "$NS_LOCAL"
  ip -n "$NS_REMOTE" addr add "$ADDR_REMOTE/$PREFIX_LEN" dev "$VETH_REMOTE"
  ip -n "$NS_LOCAL" addr add "$ADDR_LOCAL/$PREFIX_LEN" dev "$VETH_LOCAL"
  for ns in "$NS_REMOTE" "$NS_LOCAL"; do
    ip -n "$ns" link set lo up  # each site's services reach their own router on loopback
  done
  ip -n "$NS_REMOTE" link set "$VETH_REMOTE" up
  ip -n "$NS_LOCAL" link set "$VETH_LOCAL" up
  # The relay's namespace, a veth to each site; it forwards nothing at the IP level.
  ip netns add "$NS_RELAY"
  ip -n "$NS_RELAY" link set lo up
  ip netns exec "$NS_RELAY" sysctl -qw net.ipv4.ip_forward=0
  local pair relay_dev site_ns site_dev relay_addr
  for pair in "$VETH_RELAY_R:$NS_REMOTE:$VETH_R_RELAY:$ADDR_RELAY_R" "$VETH_RELAY_L:$NS_LOCAL:$VETH_L_RELAY:$ADDR_RELAY_L"; do
    IFS=: read -r relay_dev site_ns site_dev relay_addr <<< "$pair"
    ip link add "$relay_dev" netns "$NS_RELAY" type veth peer name "$site_dev" netns "$site_ns"
    ip -n "$NS_RELAY" addr add "$relay_addr/$PREFIX_LEN" dev "$relay_dev"
    ip -n "$site_ns" addr add "${relay_addr%.1}.2/$PREFIX_LEN" dev "$site_dev"
    ip -n "$NS_RELAY" link set "$relay_dev" up
    ip -n "$site_ns" link set "$site_dev" up
  done
  mkdir -p "$STATE_DIR"
  echo "up: $NS_REMOTE $ADDR_REMOTE/$PREFIX_LEN <-> $NS_LOCAL $ADDR_LOCAL/$PREFIX_LEN;" \
       "relay $NS_RELAY $ADDR_RELAY_R, $ADDR_RELAY_L"
}

stop_namespace() {  # TERM everything in a namespace, KILL what is left after 5 s
  local ns=$1 pids
  ns_exists "$ns" || return 0
  pids=$(ip netns pids "$ns" || true)
  [[ -n $pids ]] || return 0
  kill -TERM $pids 2>/dev/null || true
  for _ in $(seq 50); do
    [[ -z $(ip netns pids "$ns" || true) ]] && return 0
    sleep 0.1
  done
  kill -KILL $(ip netns pids "$ns") 2>/dev/null || true
}

down() {
  for ns in "$NS_REMOTE" "$NS_LOCAL" "$NS_RELAY"; do
    stop_namespace "$ns"
    if ns_exists "$ns"; then ip netns del "$ns"; fi
  done
  # A half-made pair from an interrupted `up` may still sit in the root namespace.
  for dev in "$VETH_REMOTE" "$VETH_LOCAL" "$VETH_RELAY_R" "$VETH_R_RELAY" "$VETH_RELAY_L" "$VETH_L_RELAY"; do
    if ip link show "$dev" >/dev/null 2>&1; then ip link del "$dev"; fi
  done
  rm -rf "$STATE_DIR"
  echo "down"
}

site_command() {  # sets SITE_CMD: the farside command line of a site, with the user's ARGS
  local site=$1; shift
  local link=()
  if [[ -n $LAB_SECURE ]]; then link=(--secure "$LAB_SECURE")
  elif [[ $site == remote ]]; then link=(--insecure)  # a plain listener beyond loopback is refused without it
  fi
  local topology=()
  case $LAB_TOPOLOGY/$site in
    dial-in/remote) topology=(--listen "$LAB_LISTEN") ;;
    dial-in/local) topology=(--connect "$LAB_CONNECT") ;;
    dial-out/remote) topology=(--listen "tcp/127.0.0.1:$PORT" --connect "$(link_at "$ADDR_LOCAL")") ;;
    dial-out/local) topology=(--listen "$(link_at "$ADDR_LOCAL")" --listen "$LOCAL_SERVICES")
                    [[ -n $LAB_SECURE ]] || link=(--insecure) ;;  # the local router listens beyond loopback
    relay/remote) topology=(--listen "tcp/127.0.0.1:$PORT" --connect "$(link_at "$ADDR_RELAY_R")") ;;
    relay/local) topology=(--connect "$(link_at "$ADDR_RELAY_L")") ;;
    */relay) link=(--insecure)  # the relay has the lab's certificates too, or listens in the clear
             [[ -z $LAB_SECURE ]] || link=(--secure "$LAB_SECURE")
             SITE_CMD=("${FARSIDE_CMD[@]}" relay --listen "$(link_at "$ADDR_RELAY_R")" --listen "$(link_at "$ADDR_RELAY_L")"
                       "${link[@]}" "$@")
             return ;;
  esac
  SITE_CMD=("${FARSIDE_CMD[@]}" "$site" "${topology[@]}" "${link[@]}" "$@")
}

run_site() {
  local site=$1; shift
  local ns detach=0
  ns=$(ns_of "$site")
  ns_exists "$ns" || die "namespace $ns does not exist: run '$0 up' first"
  if [[ ${1:-} == -d || ${1:-} == --detach ]]; then detach=1; shift; fi
  mkdir -p "$STATE_DIR"
  if (( $# )); then printf '%q ' "$@"; fi > "$STATE_DIR/$site.args"  # for restart-router
  site_command "$site" "$@"
  cd "$REPO_DIR"
  if (( detach )); then
    # setsid: its own session, so a Ctrl-C in this terminal does not reach it. setsid and
    # `ip netns exec` both exec, so $! is the supervisor's PID.
    setsid ip netns exec "$ns" "${SITE_CMD[@]}" >"$STATE_DIR/$site.log" 2>&1 < /dev/null &
    echo $! > "$STATE_DIR/$site.pid"
    echo "$site site started in $ns, pid $!, log $STATE_DIR/$site.log"
  else
    echo $$ > "$STATE_DIR/$site.pid"  # exec keeps this PID: it becomes the supervisor's
    exec ip netns exec "$ns" "${SITE_CMD[@]}"
  fi
}

kill_router() {
  local site=$1 ns pid
  ns=$(ns_of "$site")
  pid=$(cat "$STATE_DIR/$site.pid" 2>/dev/null || true)
  if [[ -n $pid ]] && kill -0 "$pid" 2>/dev/null; then
    kill -KILL "$pid"
    echo "killed the $site supervisor (pid $pid) and with it its router; its services follow"
  elif [[ -n $(ip netns pids "$ns" 2>/dev/null || true) ]]; then
    echo "no running $site supervisor recorded; killing whatever runs in $ns"
  fi
  for _ in $(seq 30); do
    [[ -z $(ip netns pids "$ns" 2>/dev/null || true) ]] && return 0
    sleep 0.1
  done
  kill -KILL $(ip netns pids "$ns") 2>/dev/null || true
}

restart_router() {
  local site=$1 args
  [[ -f $STATE_DIR/$site.args ]] || die "the $site site was never started by this script: use run-$site"
  kill_router "$site"
  args=$(cat "$STATE_DIR/$site.args")
  eval "run_site $site -d $args"
}

set_link() {  # up|down on both ends
  ip -n "$NS_REMOTE" link set "$VETH_REMOTE" "$1"
  ip -n "$NS_LOCAL" link set "$VETH_LOCAL" "$1"
}

icmp_ping() {  # one echo request from a namespace; `ping` when installed, else raw ICMP in Python
  local ns=$1 target=$2
  if command -v ping >/dev/null 2>&1; then
    ip netns exec "$ns" ping -n -c 1 -W 1 "$target"
    return
  fi
  ip netns exec "$ns" "$PYTHON" - "$target" <<'EOF'
import os, socket, struct, sys, time

def checksum(data: bytes) -> int:
    total = sum(struct.unpack(f"!{len(data) // 2}H", data))
    total = (total >> 16) + (total & 0xFFFF)
    return ~(total + (total >> 16)) & 0xFFFF

target, ident = sys.argv[1], os.getpid() & 0xFFFF
payload = b"farside-lab-ping"
request = struct.pack("!BBHHH", 8, 0, 0, ident, 1) + payload
request = request[:2] + struct.pack("!H", checksum(request)) + request[4:]
with socket.socket(socket.AF_INET, socket.SOCK_RAW, socket.IPPROTO_ICMP) as s:
    start = time.monotonic()
    try:
        s.sendto(request, (target, 0))
    except OSError as exc:
        sys.exit(f"ping {target}: {exc.strerror}")
    while (left := start + 1.0 - time.monotonic()) > 0:
        s.settimeout(left)
        try:
            reply, (source, _) = s.recvfrom(2048)
        except TimeoutError:
            break
        header = (reply[0] & 0x0F) * 4
        kind, _, _, rid, _ = struct.unpack("!BBHHH", reply[header:header + 8])
        if kind == 0 and rid == ident and source == target:
            print(f"reply from {target}: time={(time.monotonic() - start) * 1000:.3f} ms")
            sys.exit(0)
sys.exit(f"ping {target}: no reply within 1 s")
EOF
}

ping_cmd() {
  case ${1:-local} in
    local) icmp_ping "$NS_LOCAL" "$ADDR_REMOTE" ;;
    remote) icmp_ping "$NS_REMOTE" "$ADDR_LOCAL" ;;
    *) die "ping from 'local' or 'remote', not '$1'" ;;
  esac
}

status() {
  for site in remote local; do
    local ns dev
    ns=$(ns_of "$site")
    [[ $site == remote ]] && dev=$VETH_REMOTE || dev=$VETH_LOCAL
    if ! ns_exists "$ns"; then echo "$site: namespace $ns missing (run: $0 up)"; continue; fi
    echo "$site: namespace $ns, $(ip -n "$ns" -br addr show dev "$dev" | tr -s ' ')"
    local pids
    pids=$(ip netns pids "$ns" || true)
    if [[ -n $pids ]]; then ps -o pid=,args= -p "$(echo $pids | tr ' ' ,)" | sed 's/^/    /'; else echo "    no processes"; fi
  done
  if ns_exists "$NS_LOCAL"; then
    if ping_cmd local >/dev/null 2>&1; then echo "link: $ADDR_LOCAL -> $ADDR_REMOTE reachable"
    else echo "link: $ADDR_LOCAL -> $ADDR_REMOTE NOT reachable"; fi
  fi
}

outbound_only() {  # on|off: the remote's namespace takes in only packets of connections it opened
  [[ ${1:-} == on || ${1:-} == off ]] || die "outbound-only takes 'on' or 'off'"
  command -v nft >/dev/null 2>&1 || die "nft is not installed (Debian: apt-get install nftables)"
  ip netns exec "$NS_REMOTE" nft delete table inet farside_lab_out 2>/dev/null || true
  if [[ $1 == on ]]; then
    ip netns exec "$NS_REMOTE" nft add table inet farside_lab_out
    ip netns exec "$NS_REMOTE" nft add chain inet farside_lab_out in "{ type filter hook input priority -10; policy accept; }"
    ip netns exec "$NS_REMOTE" nft add rule inet farside_lab_out in iifname lo accept
    ip netns exec "$NS_REMOTE" nft add rule inet farside_lab_out in ct state established,related accept
    ip netns exec "$NS_REMOTE" nft add rule inet farside_lab_out in counter drop  # anything it did not ask for
    echo "outbound-only: $NS_REMOTE refuses inbound connections"
  else
    echo "outbound-only: off"
  fi
}

loss() {
  [[ $# -eq 1 ]] || die "loss needs a percentage (e.g. 'loss 10') or 'off'"
  command -v nft >/dev/null 2>&1 || die "nft is not installed (Debian: apt-get install nftables)"
  for pair in "$NS_REMOTE:$VETH_REMOTE" "$NS_LOCAL:$VETH_LOCAL"; do
    local ns=${pair%%:*} dev=${pair#*:}
    ip netns exec "$ns" nft delete table inet farside_lab 2>/dev/null || true
    [[ $1 == off ]] && continue
    [[ $1 =~ ^[0-9]+$ && $1 -le 100 ]] || die "loss takes an integer percentage 0..100 or 'off', not '$1'"
    ip netns exec "$ns" nft add table inet farside_lab
    ip netns exec "$ns" nft add chain inet farside_lab in "{ type filter hook input priority 0; }"
    if (( $1 == 100 )); then  # numgen's values are 0..99: everything is a rule without it
      ip netns exec "$ns" nft add rule inet farside_lab in iifname "$dev" counter drop
    elif (( $1 > 0 )); then
      ip netns exec "$ns" nft add rule inet farside_lab in iifname "$dev" numgen random mod 100 "<" "$1" counter drop
    fi
  done
  if [[ $1 == off ]]; then echo "loss: off"; else echo "loss: $1 % of the packets arriving on each veth end"; fi
}

netem() {
  [[ $# -gt 0 ]] || die "netem needs a netem spec, e.g. 'delay 50ms 10ms loss 1%' (or 'off')"
  for pair in "$NS_REMOTE:$VETH_REMOTE" "$NS_LOCAL:$VETH_LOCAL"; do
    if [[ $1 == off ]]; then
      ip netns exec "${pair%%:*}" tc qdisc del dev "${pair#*:}" root 2>/dev/null || true
    else
      # shellcheck disable=SC2086  # the spec is a word list for tc
      ip netns exec "${pair%%:*}" tc qdisc replace dev "${pair#*:}" root netem $* \
        || die "kernel netem unavailable here: use farside's --impair (the user-space proxy) instead"
    fi
  done
}

main() {
  local command=${1:-}
  [[ -n $command ]] || { sed -n '2,/^#   status/p' "$0"; exit 2; }
  shift
  need_root "$command"
  case $command in
    up) up ;;
    down) down ;;
    run-remote) run_site remote "$@" ;;
    run-local) run_site local "$@" ;;
    run-relay) run_site relay "$@" ;;
    outbound-only) outbound_only "$@" ;;
    exec) local ns; ns=$(ns_of "${1:-}"); shift; cd "$REPO_DIR"; exec ip netns exec "$ns" "$@" ;;
    cut) set_link down; echo "link cut" ;;
    restore) set_link up; echo "link restored" ;;
    kill-router) ns_of "${1:-}" >/dev/null; kill_router "$1" ;;
    restart-router) ns_of "${1:-}" >/dev/null; restart_router "$1" ;;
    ping) ping_cmd "$@" ;;
    netem) netem "$@" ;;
    loss) loss "$@" ;;
    status) status ;;
    *) die "unknown command '$command' (run without arguments for help)" ;;
  esac
}

main "$@"
