"""Strategic separation between agents of the swarm, applied to the setpoint the FSM asks for. PURE.

Transit and return fly in per-agent altitude corridors, so two agents meet only while one of them
changes altitude (climbing from the search altitude into its corridor, descending into a sector or
towards home) through another's altitude. Rule, from the peers' last SWARM_AGENT_STATE (position and
velocity): if a peer comes within H_SEP horizontally in the next LOOKAHEAD_S (straight-line
prediction) and its altitude lies in the band this agent is about to sweep (current to target altitude,
widened by V_SEP), the agent with the HIGHER id yields: from a moving peer it stops its altitude change
where it is (and backs away when the peer is also within V_SEP of its altitude); from a peer that stays
(a relay, a hovering agent) it steps aside, since waiting would never end. Backing away goes to the side
that stays clearest of every peer's predicted track. The lower id carries on. One agent of every pair yields, so a pair cannot
deadlock.

Level encounters (one corridor, re-taskings: both agents at one altitude, neither changing it): against a
lower-id peer moving within V_SEP of our altitude, the straight-line tracks of both (ours towards the
setpoint at V_NOMINAL_MS, the speed the autopilot flies a position setpoint, whatever we fly now; the
peer's along its reported velocity at no less than V_NOMINAL_MS: a peer just off a hover is still
gathering speed, and taken at its reported speed it is seen too late) are projected LEVEL_LOOKAHEAD_S
ahead; if they close to within H_SEP at their closest point of approach, the higher id yields: it waits
LEVEL_OFFSET_M abeam of the peer's track line (perpendicular, on the side where its own braking ends,
`stopping_distance`: beyond the line when it can no longer stop short of it) or where its braking ends
when that is already that far off the line, until the predicted approach no longer comes within H_SEP
(the peer has passed). Against several lower ids at once it takes, of their abeam points, the one
farthest from all their tracks. The reactive OD&CAS (`companion.odcas`) is the other, independent layer: it never reads the mesh.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

Vec3 = tuple[float, float, float]  # north, east, altitude up
Vel2 = tuple[float, float]  # north, east m/s
Peer = tuple[int, Vec3] | tuple[int, Vec3, Vel2]

H_SEP_M = 10.0  # against a peer moving horizontally (> 1 m/s)
H_SEP_STILL_M = 5.5  # both only hovering or moving vertically (descents above homes 6 m apart may overlap)
V_SEP_M = 4.0
LOOKAHEAD_S = 2.0
MOVING_MS = 1.0
V_NOMINAL_MS = 12.0  # our own speed in the prediction: the autopilot's MPC_XY_VEL_MAX under a position setpoint
LEVEL_LOOKAHEAD_S = 6.0  # level encounters: 22 m/s closing -> the conflict is seen 130 m out
LEVEL_OFFSET_M = 15.0  # how far abeam of a lower id's track line the higher id waits (1.5 H_SEP)
# Our braking, as the vehicle flies it (odcas-mass-rtb seed 2, strategic only: B yielded at 5.8 m/s, kept
# accelerating 0.4 s, then braked at ~4.7 m/s^2 and stopped 7.6 m on): stopping distance
# v T_BRAKE_S + v^2 / (2 A_BRAKE_MS2) (8.3 m from 5.8 m/s).
T_BRAKE_S = 0.7
A_BRAKE_MS2 = 4.0


def _peer_velocity(v: Vel2) -> Vel2:
    """A moving peer's velocity in the prediction: its direction, at no less than V_NOMINAL_MS. A peer that
    has just left a hover (a mass RTB) is still accelerating towards the cruise speed of the same autopilot;
    its reported speed then puts it metres short of where it will be, and the conflict is seen too late."""
    sp = math.hypot(*v)
    k = max(sp, V_NOMINAL_MS) / sp
    return (v[0] * k, v[1] * k)


def stopping_distance(speed: float) -> float:
    """How far we fly on from `speed` (m/s) once a yield's setpoint goes out: T_BRAKE_S at speed, then
    A_BRAKE_MS2."""
    return speed * T_BRAKE_S + speed * speed / (2.0 * A_BRAKE_MS2)


def _level_conflict(pos: Vec3, setpoint: Vec3, p: Vec3, v: Vel2, h_sep: float, lookahead_s: float) -> float | None:
    """Predicted closest approach (m) of our track towards `setpoint` at V_NOMINAL_MS and a peer's at `v`
    (`_peer_velocity`), if the two are closing and it comes within h_sep in lookahead_s; else None."""
    dn, de = setpoint[0] - pos[0], setpoint[1] - pos[1]
    d = math.hypot(dn, de)
    mine = (dn / d * V_NOMINAL_MS, de / d * V_NOMINAL_MS) if d > 1.0 else (0.0, 0.0)
    v = _peer_velocity(v)
    r = (p[0] - pos[0], p[1] - pos[1])
    u = (v[0] - mine[0], v[1] - mine[1])
    ru, uu = r[0] * u[0] + r[1] * u[1], u[0] * u[0] + u[1] * u[1]
    if ru >= 0.0 or uu < 1e-9:
        return None  # not closing
    t = min(-ru / uu, lookahead_s)
    cpa = math.hypot(r[0] + u[0] * t, r[1] + u[1] * t)
    return cpa if cpa < h_sep else None


def _abeam(pos: Vec3, p: Vec3, v: Vel2, offset: float, stop: tuple[float, float] | None = None) -> Vec3:
    """Where to wait for a peer at `p` flying `v` to pass: `offset` abeam of its track line, level with where
    we are, on the side where our braking ends (`stop`, default here; its right when that is on the line),
    or here if we already are that far off it on that side. A stop across the line is the far side: a yield
    that cannot end short of the track ends beyond it, not on it and back. Placed from where we are, not
    from the stop, so the wait point does not run ahead of us as we fly towards it."""
    x = (pos[0], pos[1]) if stop is None else stop
    sp = math.hypot(*v)
    ux, uy = v[0] / sp, v[1] / sp
    side = ux * (x[1] - p[1]) - uy * (x[0] - p[0])  # > 0: right of its track (NED: east of a northbound peer)
    here = ux * (pos[1] - p[1]) - uy * (pos[0] - p[0])
    sign = 1.0 if side >= 0.0 else -1.0
    off = here * sign  # how far we are off the line on that side (< 0: on the other side of it)
    if off >= offset:
        return (pos[0], pos[1], pos[2])
    nx, ny = -uy * sign, ux * sign  # the unit normal from its line towards that side
    return (pos[0] + nx * (offset - off), pos[1] + ny * (offset - off), pos[2])


def _track(p: Vec3, v: Vel2, horizon: float) -> tuple[tuple[float, float], tuple[float, float]]:
    return (p[0], p[1]), (p[0] + v[0] * horizon, p[1] + v[1] * horizon)


def _dist_to_track(x: Sequence[float], a: tuple[float, float], b: tuple[float, float]) -> float:
    """Horizontal distance from point x to the segment a-b (the peer's predicted track)."""
    dn, de = b[0] - a[0], b[1] - a[1]
    L2 = dn * dn + de * de
    t = 0.0 if L2 < 1e-12 else max(0.0, min(1.0, ((x[0] - a[0]) * dn + (x[1] - a[1]) * de) / L2))
    return math.dist(x[:2], (a[0] + t * dn, a[1] + t * de))


def _stop(pos: Vec3, vel: Vel2 | None) -> tuple[float, float]:
    """Where our braking ends (`stopping_distance` along our velocity); here without a (finite) velocity."""
    if vel is None or not all(math.isfinite(x) for x in vel) or math.hypot(*vel) <= MOVING_MS:
        return (pos[0], pos[1])
    sp = math.hypot(*vel)
    d = stopping_distance(sp)
    return (pos[0] + vel[0] / sp * d, pos[1] + vel[1] / sp * d)


def _level_yield(pos: Vec3, vel: Vel2 | None, conflicts: Sequence[tuple[float, int, Vec3, Vel2]],
                 others: Sequence[tuple[tuple[float, float], tuple[float, float]]]) -> Vec3:
    """The wait point of a level yield to the lower ids in `conflicts` ((cpa, id, position, velocity), the
    closest first): of the points LEVEL_OFFSET_M abeam of each one's track on the side where our braking
    ends (`_abeam`) and here, the one farthest from their predicted tracks and from `others` (every other peer at our
    altitude: its track, or where it hovers), the first of equals. A yield to two peers is one wait point,
    not a setpoint that jumps between two, and it is not where a third agent waits."""
    stop = _stop(pos, vel)
    tracks = [_track(p, _peer_velocity(v), LEVEL_LOOKAHEAD_S) for _, _, p, v in conflicts] + list(others)
    options = [_abeam(pos, p, v, LEVEL_OFFSET_M, stop) for _, _, p, v in conflicts] + [pos]
    return max(options, key=lambda c: min(_dist_to_track(c, a, b) for a, b in tracks))


def deconflict(me: int, pos: Vec3, setpoint: Vec3, peers: Iterable[Peer], h_sep: float = H_SEP_M,
               v_sep: float = V_SEP_M, h_sep_still: float = H_SEP_STILL_M,
               lookahead_s: float = LOOKAHEAD_S, vel: Vel2 | None = None) -> tuple[Vec3, int | None]:
    """(setpoint to fly, id of the peer yielded to or None). A peer is (id, position) or (id, position,
    horizontal velocity); without a velocity it is taken as moving, with no known direction. `vel`, our own
    horizontal velocity, tells where a level yield's braking ends (`stopping_distance`); without it (or not
    finite) we are taken as able to stop where we are."""
    lo = min(pos[2], setpoint[2]) - v_sep
    hi = max(pos[2], setpoint[2]) + v_sep
    me_moving = math.dist(pos[:2], setpoint[:2]) > 1.0  # the small radius only when both go straight up/down
    tracks = []
    levelled: list[tuple[int, Vec3, bool, Vel2]] = []  # every peer at our altitude (the level yield's wait point)
    for peer in peers:
        pid, p = peer[0], peer[1]
        v: Vel2 = peer[2] if len(peer) > 2 else (0.0, 0.0)
        moving = len(peer) < 3 or math.hypot(*v) > MOVING_MS
        tracks.append((pid, p, moving, _track(p, v, lookahead_s)))
        if pid != me and abs(p[2] - pos[2]) < v_sep:
            levelled.append((pid, p, moving, v))
    level: list[tuple[float, int, Vec3, Vel2]] = []
    if abs(setpoint[2] - pos[2]) < v_sep:
        for peer in peers:
            if peer[0] >= me or len(peer) < 3 or abs(peer[1][2] - pos[2]) >= v_sep:
                continue
            pv: Vel2 = peer[2]
            if math.hypot(*pv) <= MOVING_MS:
                continue
            cpa = _level_conflict(pos, setpoint, peer[1], pv, h_sep, LEVEL_LOOKAHEAD_S)
            if cpa is not None:
                level.append((cpa, peer[0], peer[1], pv))
    if level:
        level.sort(key=lambda c: (c[0], c[1]))
        yielded = {c[1] for c in level}
        others = [_track(p, _peer_velocity(v), LEVEL_LOOKAHEAD_S) if moving and math.hypot(*v) > MOVING_MS
                  else ((p[0], p[1]), (p[0], p[1]))
                  for pid, p, moving, v in levelled if pid not in yielded]
        return _level_yield(pos, vel, level, others), level[0][1]
    worst: tuple[float, int, Vec3, bool] | None = None
    for pid, p, moving, (a, b) in tracks:
        if pid >= me:
            continue  # we yield only to lower ids; higher ids yield to us
        dh = _dist_to_track(pos, a, b)
        radius = h_sep if (me_moving or moving) else h_sep_still
        if dh < radius and lo <= p[2] <= hi and (worst is None or dh < worst[0]):
            worst = (dh, pid, p, moving)
    if worst is None:
        return setpoint, None
    dh, pid, p, moving = worst
    too_close = abs(p[2] - pos[2]) < v_sep and dh < (h_sep if moving else h_sep_still)
    if moving and not too_close:
        return (pos[0], pos[1], pos[2]), pid  # stop climbing/descending here until the peer has passed
    # A peer that stays (a relay, a hovering agent) never passes: step aside instead of waiting for it.
    # Too close both ways: back away at our altitude to the side (away from this peer, or one of 8
    # compass directions) that stays farthest from every nearby peer's predicted track.
    near = [(a, b) for q, qp, _, (a, b) in tracks
            if q != me and (q == pid or lo <= qp[2] <= hi or abs(qp[2] - pos[2]) < 2 * v_sep)]
    dn, de = pos[0] - p[0], pos[1] - p[1]
    d0 = math.hypot(dn, de)
    away = (1.0, 0.0) if d0 < 1e-6 else (dn / d0, de / d0)
    options = [away] + [(math.cos(k * math.pi / 4), math.sin(k * math.pi / 4)) for k in range(8)]

    def clearance(u: tuple[float, float]) -> float:
        cand = (pos[0] + u[0] * h_sep, pos[1] + u[1] * h_sep)
        return min(_dist_to_track(cand, a, b) for a, b in near)

    best = max(options, key=clearance)  # max() keeps the first of equals: `away` wins ties
    return (pos[0] + best[0] * h_sep, pos[1] + best[1] * h_sep, pos[2]), pid
