#!/bin/sh
# Entrypoint of every swarm-sitl container.
#
# SMI transport (SWARM_SITL_SMI=auto): the three containers of an agent share one network namespace.
# The sim container (NET_ADMIN) tries to create vcan0 (CAN FD, MTU 72); the fmu and scm containers wait
# briefly for it. Where the host has no vcan module, or the container no NET_ADMIN, every component
# falls back to udp_multicast on an interface-local IPv6 group (ff11::, never leaves the namespace).
# The chosen URL is appended to the component's command as `--smi URL` and exported as SWARM_SITL_SMI.
set -eu

log() { echo "entrypoint[${SWARM_SITL_COMPONENT:-?}${SWARM_SITL_AGENT:+ agent $SWARM_SITL_AGENT}]: $*" >&2; }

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
  echo "udpmc://"
}

if [ "${SWARM_SITL_SMI:-auto}" = "auto" ] && [ -n "${SWARM_SITL_COMPONENT:-}" ] && [ "${SWARM_SITL_COMPONENT}" != "relay" ]; then
  SWARM_SITL_SMI="$(choose_smi)"
  export SWARM_SITL_SMI
  log "SMI: $SWARM_SITL_SMI"
  exec "$@" --smi "$SWARM_SITL_SMI"
fi
exec "$@"
