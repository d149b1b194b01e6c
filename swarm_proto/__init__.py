"""The protocol facts the three parts (sim_bridge, fmu_gateway, companion) share, and nothing else.

- `swarm_proto.geo`: the one WGS-84 local tangent plane (vehicle, fence, scenario, SCM) and `GeoPoint`.
- `swarm_proto.vehicle`: what a companion knows of a vehicle through MAVLink (PX4 `FlightMode`).
- `swarm_proto.smi`: the SMI as `swarm_proto/smi.dbc` defines it, the one reader of that file: frame names,
  cycle times, VAL_ tables as enums, the SecOC trailer's size and the frame codec compiled from the DBC.
- `swarm_proto.attestation`: the FMU's signed health vector (format, sign, verify, `AttestationBook`).
- `swarm_proto.errors`: the root exception `SwarmError`, `UserError`, and the SMI's errors.

The SMI's transport (bus, SecOC, the authenticated endpoint) is mechanism, in `sitl_core`. This package imports
the standard library and third-party packages only (tests/swarm_proto/test_imports.py).
"""
