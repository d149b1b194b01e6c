"""The mesh dialect: generated from XML, ids above 60100, round trip through a signed MavEndpoint."""

import os

from companion.dialect import GENERATED_DIR, MSG_BID, load_dialect
from sitl_core.links import memory_pair
from sitl_core.mav import MavEndpoint


def test_generated_module_has_mesh_messages_above_60100() -> None:
    d = load_dialect()
    ids = [d.MAVLINK_MSG_ID_SWARM_AGENT_STATE, d.MAVLINK_MSG_ID_SWARM_TASK_ANNOUNCE, d.MAVLINK_MSG_ID_SWARM_BID,
           d.MAVLINK_MSG_ID_SWARM_AWARD, d.MAVLINK_MSG_ID_SWARM_COVERAGE, d.MAVLINK_MSG_ID_SWARM_TARGET_REPORT]
    assert all(i > 60100 for i in ids) and len(set(ids)) == 6
    assert MSG_BID == d.MAVLINK_MSG_ID_SWARM_BID
    assert (GENERATED_DIR / "swarm_mesh.py").exists()
    # common.xml came along: a HEARTBEAT encoder exists in the same module
    assert hasattr(d.MAVLink(None, 1, 1), "heartbeat_encode")


def test_bid_round_trip_signed() -> None:
    d = load_dialect()
    key = os.urandom(32)
    a, b = memory_pair()
    t = [1_800_000_000.0]  # signing clocks are Unix time
    tx = MavEndpoint(a, 2, 191, dialect=d, key=key, clock=lambda: t[0])
    rx = MavEndpoint(b, 3, 191, dialect=d, key=key, clock=lambda: t[0])
    costs = [float(i) for i in range(16)]
    tx.send(tx.mav.swarm_bid_encode(0b101, 7, 1.5, -2.5, costs, list(range(16)), 1, 0, 1, 0, 0, 1, 16))
    (m,) = rx.recv()
    assert m.get_type() == "SWARM_BID" and m.epoch == 7 and list(m.cost) == costs and m.completed == 0b101
    assert rx.counters.accepted_signed == 1
