"""Strategic separation between agents of the swarm, applied to the setpoint the FSM asks for. PURE.

Transit and return fly in per-agent altitude corridors, so two agents meet only while one of them
changes altitude (climbing from the search altitude into its corridor, descending into a sector)
through another's altitude. Rule, from the peers' last SWARM_AGENT_STATE: if a peer is within H_SEP
horizontally and its altitude lies in the band this agent is about to sweep (current to target
altitude, widened by V_SEP), the agent with the HIGHER id yields: it holds its altitude and backs
away horizontally from the peer; the lower id carries on. One agent of every pair yields and it moves
apart, so the pair cannot deadlock. (The paper's reactive OD&CAS layer is the vehicle's; this is the
coordination layer's share.)
"""

from __future__ import annotations

import math
from collections.abc import Iterable

Vec3 = tuple[float, float, float]  # north, east, altitude up

H_SEP_M = 10.0  # against a peer moving horizontally (> 1 m/s)
H_SEP_STILL_M = 5.5  # both only hovering or moving vertically (descents above homes 6 m apart may overlap)
V_SEP_M = 4.0


def deconflict(me: int, pos: Vec3, setpoint: Vec3, peers: Iterable[tuple[int, Vec3] | tuple[int, Vec3, float]],
               h_sep: float = H_SEP_M, v_sep: float = V_SEP_M,
               h_sep_still: float = H_SEP_STILL_M) -> tuple[Vec3, int | None]:
    """(setpoint to fly, id of the peer yielded to or None). A peer is (id, position) or
    (id, position, horizontal speed); without a speed it is taken as moving."""
    lo = min(pos[2], setpoint[2]) - v_sep
    hi = max(pos[2], setpoint[2]) + v_sep
    plist = list(peers)
    worst: tuple[float, int, Vec3, bool] | None = None
    me_moving = math.dist(pos[:2], setpoint[:2]) > 1.0  # the small radius only when both go straight up/down
    for peer in plist:
        pid, p = peer[0], peer[1]
        if pid >= me:
            continue  # we yield only to lower ids; higher ids yield to us
        peer_moving = len(peer) < 3 or peer[2] > 1.0
        dh = math.dist(pos[:2], p[:2])
        radius = h_sep if (me_moving or peer_moving) else h_sep_still
        if dh < radius and lo <= p[2] <= hi and (worst is None or dh < worst[0]):
            worst = (dh, pid, p, peer_moving)
    if worst is None:
        return setpoint, None
    dh, pid, p, peer_moving = worst
    too_close = abs(p[2] - pos[2]) < v_sep and dh < (h_sep if peer_moving else h_sep_still)
    if not too_close:
        return (pos[0], pos[1], pos[2]), pid  # stop climbing/descending here until the peer has passed
    # Too close both ways: back away at our altitude, to the point (away from this peer, or one of
    # 8 compass directions) that stays farthest from every peer near our altitude (not into a third).
    near = [q[1] for q in plist if q[0] != me and abs(q[1][2] - pos[2]) < 2 * v_sep]
    away = (1.0, 0.0) if dh < 1e-6 else ((pos[0] - p[0]) / dh, (pos[1] - p[1]) / dh)
    options = [away] + [(math.cos(k * math.pi / 4), math.sin(k * math.pi / 4)) for k in range(8)]

    def clearance(u: tuple[float, float]) -> float:
        cand = (pos[0] + u[0] * h_sep, pos[1] + u[1] * h_sep)
        return min(math.dist(cand, q[:2]) for q in near)

    best = max(options, key=clearance)  # max() keeps the first of equals: `away` wins ties
    return (pos[0] + best[0] * h_sep, pos[1] + best[1] * h_sep, pos[2]), pid
