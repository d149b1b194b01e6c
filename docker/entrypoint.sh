#!/bin/sh
# Entrypoint of every swarm-sitl container.
#
# SMI transport (SWARM_SITL_SMI=auto): the three containers of an agent share one network namespace.
# The sim container (NET_ADMIN) tries to create vcan0 (CAN FD, MTU 72); the fmu and scm containers wait
# briefly for it. Where the host has no vcan module, or the container no NET_ADMIN, every component
# falls back to udp_multicast on an interface-local IPv6 group (ff11::, never leaves the namespace).
# The chosen URL is appended to the component's command as `--smi URL` and exported as SWARM_SITL_SMI.
# The fallback needs IPv6, which Docker disables in containers on a bridge without it: the compose file
# sets net.ipv6.conf.{all,lo}.disable_ipv6=0 on the sim service; this script says so when it is still off.
#
# The world (SWARM_SITL_COMPONENT=world: relay, faults, run folder) needs no SMI and is exec'ed as is.
# umask 022: what the containers write into the bind-mounted ./runs is readable by the host user (the
# world also hands the run folder to the owner of ./runs when the run ends).
#
# Scenario: when SWARM_SITL_SCENARIO_TOML is set (compose embeds a scenario that is not a built-in of the
# image), its text is written to $SWARM_SITL_SCENARIO_FILE (default /run/swarm-sitl/scenario.toml),
# which the component's `--scenario` names.
set -eu
umask 022

log() { echo "entrypoint[${SWARM_SITL_COMPONENT:-?}${SWARM_SITL_AGENT:+ agent $SWARM_SITL_AGENT}]: $*" >&2; }

if [ -n "${SWARM_SITL_SCENARIO_TOML:-}" ]; then
  f="${SWARM_SITL_SCENARIO_FILE:-/run/swarm-sitl/scenario.toml}"
  mkdir -p "$(dirname "$f")"
  printf '%s\n' "$SWARM_SITL_SCENARIO_TOML" >"$f"
fi

ipv6_off() {  # IPv6 disabled in this network namespace (the udpmc:// SMI cannot work then)
  d="${SWARM_SITL_SYSCTL_DIR:-/proc/sys}/net/ipv6/conf/lo/disable_ipv6"
  [ ! -e "$d" ] || [ "$(cat "$d" 2>/dev/null)" = "1" ]
}

vcan_up() { ip link show vcan0 >/dev/null 2>&1; }

choose_smi() {
  case "${SWARM_SITL_COMPONENT:-}" in
    sim)
      if vcan_up || { ip link add dev vcan0 type vcan 2>/dev/null && ip link set vcan0 mtu 72 && ip link set up vcan0; }; then
        echo "socketcan://vcan0"; return
      fi
      log "no vcan (host module 'vcan' missing or no NET_ADMIN): SMI on udp_multicast ff11::"
      ;;
    fmu|scm)
      i=0
      while [ $i -lt 30 ]; do  # up to 3 s for the sim container to bring vcan0 up
        if vcan_up; then echo "socketcan://vcan0"; return; fi
        i=$((i + 1)); sleep 0.1
      done
      ;;
  esac
  if ipv6_off; then
    log "ERROR: IPv6 is disabled here (net.ipv6.conf.lo.disable_ipv6=1 or no IPv6): the udpmc:// SMI" \
        "(ff11::) cannot work; give the sim service sysctls net.ipv6.conf.all.disable_ipv6=0 and" \
        "net.ipv6.conf.lo.disable_ipv6=0 (swarm-sitl compose does), or load the vcan module on the host"
  fi
  echo "udpmc://"
}

if [ "${SWARM_SITL_SMI:-auto}" = "auto" ] && [ -n "${SWARM_SITL_COMPONENT:-}" ] && [ "${SWARM_SITL_COMPONENT}" != "world" ]; then
  SWARM_SITL_SMI="$(choose_smi)"
  export SWARM_SITL_SMI
  log "SMI: $SWARM_SITL_SMI"
  exec "$@" --smi "$SWARM_SITL_SMI"
fi
exec "$@"
