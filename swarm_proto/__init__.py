"""The protocol facts the three parts (sim_bridge, fmu_gateway, companion) share, and nothing else.

- `swarm_proto.geo`: the one WGS-84 local tangent plane (vehicle, fence, scenario, SCM) and `GeoPoint`.
- `swarm_proto.vehicle`: what a companion knows of a vehicle through MAVLink (PX4 `FlightMode`).
- `swarm_proto.smi`: the SMI facts read out of `fmu_gateway/smi.dbc` (cycle times, VAL_ tables as enums).
- `swarm_proto.errors`: the root exception `SwarmError` and `UserError`.

This package imports the standard library and third-party packages only (tests/swarm_proto/test_imports.py).
"""
