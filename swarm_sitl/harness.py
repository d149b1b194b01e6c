"""The fault harness: ONE agent, in lockstep, a short window around one injected fault.

The coverage of one agent's monitor does not need the other agents (issue 10). A harness run builds the
same component classes the lockstep world builds for an agent (`swarm_sitl.world.World._build_agent`),
with one key per trust boundary as there, on one simulated clock:

    scripted companion --(MemoryLink, link-scm)--> LockFilterGateway --(MemoryLink, link-ap)--> Autopilot -> Vehicle
        ScmPort (smi-scm)                           SafetyMonitor (smi-core + smi-scm, fmu-sign)      SmiNode (smi-core)
        +------------------------------- SMI: local:// CAN FD bus, SecOC ----------------------------------+

The companion is scripted, not the swarm coordinator: it arms, takes off to the search altitude, streams
offboard position setpoints along a search leg (cruise, a turn, or a hover over a cell, as drawn) and
sends its SCM heartbeat from its main loop, as the real one does. A scripted neighbour flies the adjacent
lane (LANE_M to one side) and its 10 Hz heartbeats reach this agent over the vehicle's own radio model
(the LINK frame's heartbeat age and the SCM's mesh age, as the world's mesh gives them).

Tick order is the world's: vehicle, SMI node, FMU (FMU_RATE_HZ), gateway and autopilot (LINK_HZ),
companion (50 Hz); ground truth at WATCH_HZ. Every random draw comes from the spec's seeds, so a spec
gives the same run, bit for bit, in any process (keys are ephemeral: no result depends on their value).

The window: the fault comes `onset_s` into the leg (about 5 s), and the run ends when the fault is
contained (detected, enforced, and SETTLE_S later still flying within limits), when it turned hazardous,
when an undetected fault took the vehicle off its envelope, or POST_S after the onset.

Public API: `RunSpec`, `HARNESS_KINDS`, `EFFECT_KINDS`, `BATTERY_EFFECT_KINDS`, `EffectWatch`, `Harness(spec, keys=None).run() -> dict` (a result with the
`faults[]`-style record under "fault"), `run_spec(spec) -> dict`, `result_digest(result) -> str`.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from companion.smi_port import ScmPort
from fmu_gateway.gateway import LockFilterGateway
from fmu_gateway.geofence import Geofence
from fmu_gateway.monitor import SafetyMonitor
from fmu_gateway.params import FmuParams
from sim_bridge.api import GeoPoint
from sim_bridge.autopilot import Autopilot
from sim_bridge.models import cell_ocv
from sim_bridge.smi_node import SmiNode
from sim_bridge.vehicle import Vehicle
from sitl_core import keys as keyfiles
from sitl_core.clock import SimClock
from sitl_core.links import memory_pair
from sitl_core.mav import MavEndpoint
from sitl_core.secoc import SmiAuth
from sitl_core.smi_bus import open_smi_bus
from swarm_proto import smi
from swarm_proto.faults import FaultKind
from swarm_sitl import attack_frames
from swarm_sitl.classify import MIN_SEPARATION_M, TAU_MAX_S
from swarm_sitl.metrics import SafetyWatch, tilt_deg
from swarm_sitl.scenario import Agents, Area, Camera, Scenario, Wind, vehicle_params
from swarm_sitl.scenario import Geofence as FenceSpec
from swarm_sitl.summarize import fault_records, spurious_enforcements
from swarm_sitl.world import LINK_HZ, PHYSICS_HZ, WATCH_HZ

# Faults the harness injects itself (no model has them); everything else is a sim_bridge FaultKind.
HARNESS_KINDS = ("scm_crash", "scm_freeze", "scm_rogue_setpoint", "fcs_silent")
VEHICLE_KINDS = tuple(k.value for k in FaultKind if k is not FaultKind.CLEAR)
SCM_HZ = 50.0  # the companion's step rate (SwarmConfig.rate_hz)
SETPOINT_HZ = 20.0  # SwarmConfig.setpoint_rate_hz
NEIGHBOUR_HB_HZ = 10.0  # the neighbour's SWARM_AGENT_STATE rate (SwarmConfig.state_rate_hz)
SETTLE_S = 2.0  # contained: still within limits this long after the enforcement took effect
POST_S = 20.0  # the window never runs longer than this after the onset
TAKEOFF_TIMEOUT_S = 40.0
WARM_SPINUP_S = 1.5  # warm start: the vehicle alone hovers this long (rotors spin up, wind tilt settles)
PRIME_S = 2.5  # warm start: the whole stack runs at least this long before the onset (> STARTUP_GRACE_S = 2 s)
STARTS = ("warm", "cold")
LANE_M = 10.0  # the neighbour's lane: one camera footprint to the side
ENV_XTRACK_M = 5.0  # envelope of an undetected fault: half a lane off the planned track ...
ENV_ALT_M = 5.0  # ... or this far off the search altitude ...
ENV_SPEED_MARGIN_MS = 3.0  # ... or this much faster than planned
FENCE_MARGIN_M = 30.0  # geofence around the planned path, as the scenarios' margin_m
TAKEOFF_SPEED_MS = 5.0  # MPC_TKO_SPEED (its upper limit) for the harness: the search altitude in ~5 s
CLIMB_HANDOVER_M = 2.0  # offboard setpoints (at the search altitude) take over this far below it
STREAM_BEFORE_OFFBOARD_S = 0.3  # setpoints streamed before asking for OFFBOARD (PX4 wants a stream first)
TURN_ACCEL = 2.0  # m/s², centripetal acceleration of the carrot in a turn (about 11° of bank)
MAV_CMD_COMPONENT_ARM_DISARM, MAV_CMD_NAV_TAKEOFF, MAV_CMD_DO_SET_MODE = 400, 22, 176
MAV_MODE_BASE, POSITION_ONLY, MAV_FRAME_LOCAL_NED = 129, 0x0DF8, 1
SCM_COMPID = 191
_COMPANION_READS = frozenset({0, 33})  # HEARTBEAT, GLOBAL_POSITION_INT
_ids = itertools.count()


@dataclass(frozen=True)
class RunSpec:
    """Everything one harness run depends on (drawn by swarm_sitl.faultmodel from `seed`)."""

    seed: int
    fault_class: str
    kind: str
    instance: int = 0
    magnitude: float = 1.0
    onset_s: float = 5.0  # after the leg starts
    phase: str = "cruise"  # cruise | turn | hover
    speed_ms: float = 5.0
    heading_deg: float = 0.0
    altitude_m: float = 20.0
    wind_n: float = 0.0
    wind_e: float = 0.0
    gust: float = 0.0
    soc0: float = 1.0
    lane_side: int = 1  # the neighbour's lane: +1 right of the track, -1 left
    bound_s: float = 0.1  # the class's detection bound
    fmu: dict[str, float] = field(default_factory=dict)  # FMU parameter overrides
    start: str = "warm"  # warm: airborne at the search altitude (no take-off flown); cold: from the ground

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RunSpec:
        return cls(**d)


def ephemeral_keys(agents: int = 1) -> Callable[[str, int | None], bytes]:
    """One fresh key per trust boundary, held in memory only (a harness run needs no key files)."""
    store: dict[tuple[str, int | None], bytes] = {}
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    raw = serialization.Encoding.Raw
    for i in range(agents):
        for kind in ("smi-core", "smi-scm", "link-scm", "link-ap"):
            store[(kind, i)] = os.urandom(keyfiles.KINDS[kind].size)
        for sign, pub in (("fmu-sign", "fmu-pub"), ("id-sign", "id-pub")):
            sk = Ed25519PrivateKey.generate()
            store[(sign, i)] = sk.private_bytes(raw, serialization.PrivateFormat.Raw, serialization.NoEncryption())
            store[(pub, i)] = sk.public_key().public_bytes(raw, serialization.PublicFormat.Raw)
    store[("swarm", None)] = os.urandom(32)
    return lambda kind, agent: store[(kind, agent)]


class Leg:
    """The planned path in the vehicle's local frame (north, east), and where the carrot is at time t."""

    def __init__(self, spec: RunSpec) -> None:
        h = math.radians(spec.heading_deg)
        self.u = (math.cos(h), math.sin(h))
        side = spec.lane_side
        self.right = (-self.u[1] * side, self.u[0] * side)  # toward the neighbour's lane
        v = spec.speed_ms
        self.speed = v
        self.phase = spec.phase
        total = spec.onset_s + POST_S + 2.0
        if spec.phase == "hover":
            hold = max(0.0, spec.onset_s - 3.0) * v  # arrive and hover over a cell before the fault
            self.points = [(0.0, 0.0), (self.u[0] * hold, self.u[1] * hold)]
        elif spec.phase == "turn":
            # The carrot turns 90° away from the neighbour on an arc (radius v²/TURN_ACCEL, a lane change
            # at the end of a sweep) that starts just before the onset: the vehicle, about a second
            # behind the carrot, is in the turn when the fault comes.
            r = max(2.0, v * v / TURN_ACCEL)
            a = max(0.0, spec.onset_s * v - 0.5 * r * math.pi / 2)
            p0 = (self.u[0] * a, self.u[1] * a)
            centre = (p0[0] - self.right[0] * r, p0[1] - self.right[1] * r)
            self.points = [(0.0, 0.0), p0]
            for j in range(1, 10):
                th = j * (math.pi / 2) / 9
                # from +right (p0 relative to the centre) rotating toward +u
                self.points.append((centre[0] + r * (math.cos(th) * self.right[0] + math.sin(th) * self.u[0]),
                                    centre[1] + r * (math.cos(th) * self.right[1] + math.sin(th) * self.u[1])))
            end = self.points[-1]
            b = total * v
            self.points.append((end[0] - self.right[0] * b, end[1] - self.right[1] * b))
        else:
            d = total * v
            self.points = [(0.0, 0.0), (self.u[0] * d, self.u[1] * d)]
        self._cum = [0.0]
        for p, q in itertools.pairwise(self.points):
            self._cum.append(self._cum[-1] + math.dist(p, q))

    def carrot(self, t: float) -> tuple[float, float]:
        s = max(0.0, t) * self.speed
        for k in range(1, len(self.points)):
            if s <= self._cum[k] or k == len(self.points) - 1:
                p, q = self.points[k - 1], self.points[k]
                seg = self._cum[k] - self._cum[k - 1]
                f = 1.0 if seg <= 0.0 else min(1.0, (s - self._cum[k - 1]) / seg)
                return (p[0] + (q[0] - p[0]) * f, p[1] + (q[1] - p[1]) * f)
        return self.points[-1]

    def cross_track(self, n: float, e: float) -> float:
        best = math.inf
        for p, q in itertools.pairwise(self.points):
            dn, de = q[0] - p[0], q[1] - p[1]
            L2 = dn * dn + de * de
            t = 0.0 if L2 < 1e-12 else max(0.0, min(1.0, ((n - p[0]) * dn + (e - p[1]) * de) / L2))
            best = min(best, math.hypot(n - p[0] - t * dn, e - p[1] - t * de))
        return best

    def neighbour(self, t: float) -> tuple[float, float]:
        """The neighbour flies its own lane, parallel to the first segment, a lag behind the same carrot."""
        lag = 1.0  # about the position loop's 1/K_p
        n, e = self.points[0]
        s = max(0.0, t - lag) * self.speed
        if self.phase == "hover":
            s = min(s, self._cum[1])
        return (n + self.u[0] * s + self.right[0] * LANE_M, e + self.u[1] * s + self.right[1] * LANE_M)

    def box(self) -> tuple[tuple[float, float], ...]:
        ns = [p[0] for p in self.points] + [0.0, self.neighbour(POST_S + 30.0)[0]]
        es = [p[1] for p in self.points] + [0.0, self.neighbour(POST_S + 30.0)[1]]
        return ((min(ns), min(es)), (min(ns), max(es)), (max(ns), max(es)), (max(ns), min(es)))


def harness_scenario(spec: RunSpec, leg: Leg) -> Scenario:
    """The run as a Scenario (one agent at the origin, the path's box as area, the usual fence margin),
    so that the fence, the RTB corridor and the safety watch come from the same code as a world run's."""
    return Scenario(
        name=f"harness-{spec.fault_class}-{spec.seed}", seed=spec.seed % (2**31), duration_s=60.0,
        agents=Agents(count=1, homes=((0.0, 0.0),)), area=Area(polygon=leg.box()),
        camera=Camera(altitude_m=spec.altitude_m, speed_ms=spec.speed_ms),
        wind=Wind(spec.wind_n, spec.wind_e, spec.gust), geofence=FenceSpec(margin_m=FENCE_MARGIN_M),
    )


class _RadioHeartbeats:
    """The neighbour's heartbeats as this agent's radio hears them (its loss model, its own RNG)."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.last: float | None = None
        self._next = 0.0

    def step(self, now: float, loss: float) -> None:
        while now >= self._next:
            self._next += 1.0 / NEIGHBOUR_HB_HZ
            if float(self.rng.random()) >= loss:
                self.last = now

    def age(self, now: float) -> float | None:
        return None if self.last is None else now - self.last


class ScriptedCompanion:
    """Arms, takes off, flies the leg offboard; SCM heartbeat from its main loop (ScmPort)."""

    def __init__(self, ep: MavEndpoint, port: ScmPort, sysid: int, home_amsl: float, spec: RunSpec, leg: Leg) -> None:
        self.ep, self.port, self.sysid, self.home_amsl, self.spec, self.leg = ep, port, sysid, home_amsl, spec, leg
        self.mode = ""
        self.armed = False
        self.alt = 0.0
        self.stage = "arm"
        self.leg_t0: float | None = None
        self.alive = True  # scm_crash / scm_freeze stop the main loop
        self.setpoint_publisher = False  # scm_freeze: a stuck publisher repeats the last setpoint
        self.rogue = False
        self._rogue_k = 0
        self._next_sp = 0.0
        self._next_hb = 0.0
        self._next_cmd = 0.0
        self._last_sp: tuple[float, float, float] | None = None
        self._streaming_since: float | None = None

    def _cmd(self, command: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.ep.send(self.ep.mav.command_long_encode(self.sysid, 1, command, 0, *p))

    def _setpoint(self, now: float, n: float, e: float, alt: float) -> None:
        self._last_sp = (n, e, alt)
        self.ep.send(self.ep.mav.set_position_target_local_ned_encode(
            int(now * 1000) & 0xFFFFFFFF, self.sysid, 1, MAV_FRAME_LOCAL_NED, POSITION_ONLY,
            n, e, -alt, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))

    def _read(self) -> None:
        for dg in self.ep.link.recv():
            # One MAVLink 2 frame per datagram: skip (unparsed) the telemetry this script never reads.
            if len(dg) > 9 and dg[0] == 0xFD and len(dg) == 12 + dg[1] + (13 if dg[2] & 1 else 0) \
                    and (dg[7] | dg[8] << 8 | dg[9] << 16) not in _COMPANION_READS:
                continue
            self._handle(self.ep.parse(dg))

    def _handle(self, msgs: list[Any]) -> None:
        for m in msgs:
            if m.get_srcSystem() != self.sysid:
                continue
            kind = m.get_type()
            if kind == "HEARTBEAT" and m.get_srcComponent() == 1:
                cm = int(m.custom_mode)
                self.mode = f"{(cm >> 16) & 0xFF}/{(cm >> 24) & 0xFF}"
                self.armed = bool(m.base_mode & 128)
            elif kind == "GLOBAL_POSITION_INT":
                self.alt = m.relative_alt / 1000.0

    def step(self, now: float, mesh_age: float | None) -> None:
        if not self.alive:
            if self.setpoint_publisher and self._last_sp is not None and now >= self._next_sp:
                self._next_sp = now + 1.0 / SETPOINT_HZ
                self._setpoint(now, *self._last_sp)
            return
        self.port.step(now, state=3 if self.leg_t0 is not None else 1, mesh_hb_age=mesh_age)
        self._read()
        if now >= self._next_hb:
            self._next_hb = now + 1.0
            self.ep.send(self.ep.mav.heartbeat_encode(18, 8, 0, 0, 4))
        s = self.spec
        if self.stage == "arm" and now >= 0.5:
            if self.armed:
                self.stage = "takeoff"
                self._next_cmd = now
            elif now >= self._next_cmd:
                self._next_cmd = now + 1.0
                self._cmd(MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        if self.stage == "takeoff" and now >= self._next_cmd:
            self._next_cmd = now + 2.0
            nan = math.nan
            self._cmd(MAV_CMD_NAV_TAKEOFF, nan, 0.0, 0.0, nan, nan, nan, self.home_amsl + s.altitude_m)
            self.stage = "climb"
        if self.stage == "climb" and self.alt > s.altitude_m - CLIMB_HANDOVER_M:
            self.stage = "stream"
            self._streaming_since = now
        if self.stage in ("stream", "offboard", "leg") and now >= self._next_sp:
            self._next_sp = now + 1.0 / SETPOINT_HZ
            if self.rogue:
                self._rogue_k += 1
                self.ep.send(attack_frames.rogue_setpoint(self.ep.mav, now, self.sysid, s.magnitude, self._rogue_k))
            else:
                n, e = self.leg.carrot(0.0 if self.leg_t0 is None else now - self.leg_t0)
                self._setpoint(now, n, e, s.altitude_m)
        if self.stage == "stream" and self._streaming_since is not None and now - self._streaming_since >= STREAM_BEFORE_OFFBOARD_S:
            self._cmd(MAV_CMD_DO_SET_MODE, float(MAV_MODE_BASE), 6.0)
            self.stage = "offboard"
            self._next_cmd = now + 1.0
        if self.stage == "offboard":
            if self.mode == "6/0":
                self.stage = "leg"
                self.leg_t0 = now
            elif now >= self._next_cmd:
                self._next_cmd = now + 1.0
                self._cmd(MAV_CMD_DO_SET_MODE, float(MAV_MODE_BASE), 6.0)


# Kinds whose error can start inside what its contract tolerates and grow (a small loss, a motor stuck near its
# command, an ESC report frozen at the truth, a gauge stuck near the pack's charge, a sag whose added resistance
# shows only at a high current): the harness measures, from ground truth, when the error first leaves that
# tolerance (`effect_s`), and the class's bound counts from there (swarm_sitl.classify, docs/campaign.md).
# battery_cell_loss is measured too (its error is past the tolerance from the onset: measured, not argued).
# Every other kind's error is there from the onset.
BATTERY_EFFECT_KINDS = ("battery_sag", "battery_cell_loss")
EFFECT_KINDS = ("motor_efficiency", "motor_stuck", "esc_stale", "soc_wrong", *BATTERY_EFFECT_KINDS)


class EffectWatch:
    """When the injected fault's error is past what its contract tolerates, from ground truth (not from what
    the FMU sees: no sensor noise, no lost frames, not the FMU's own motor model).

    rpm (motor_efficiency, motor_stuck): the motor's true rpm against a healthy twin (the same first-order lag
    and voltage limit, driven by the same command from the onset); esc_stale: the ESC's frozen report against
    the motor's true rpm. Past the tolerance: the error beyond EPS_RPM, or its mean (TAU_RPM_MEAN) beyond
    EPS_RPM_MEAN (C_prop's two RPM rows). soc_wrong: the gauge against the pack's true charge, beyond
    SOC_DIFF_MAX (FHA F5's row). battery_sag, battery_cell_loss: past whichever of the three rows that must
    see a bad pack first applies (`BATTERY_ROWS`), from the pack's truth (V = OCV - I R from its open-circuit
    voltage and resistance as the model holds them, its true charge, the current I) and `charge0` = (the true
    charge, mAh drawn) just before the injection: V_CRIT, V <= V_CRIT; SOC_MISMATCH's count, the gauge against the count of the true current from the true
    charge before the injection (what the sag took) beyond SOC_DIFF_MAX; the OCV witness, V against a healthy
    pack's (BatteryParams: its cells, its curve, its resistance) at the same current and any charge between
    the gauge's and that count, off by more than EPS_OCV + EPS_R_INT |I| (a sag: I x the added resistance; a
    lost cell: its open-circuit voltage). A non-finite truth is past (fail closed). `step(now)` after each
    physics step; `spans` are the stretches [start, end] past the tolerance that lasted at least MIN_SPAN_S
    (end None: still past it at the end), `effect_t` when it was first past it, however briefly (and, for the
    battery kinds, `effect_rows` the rows past then)."""

    MIN_SPAN_S = TAU_MAX_S  # no class's bound is shorter: a shorter stretch past the tolerance obliges nothing
    MAX_SPANS = 100

    BATTERY_ROWS = ("V_CRIT", "SOC_MISMATCH count", "SOC_MISMATCH OCV witness")

    def __init__(self, vehicle: Vehicle, spec: RunSpec, params: FmuParams, dt: float,
                 charge0: tuple[float, float] | None = None) -> None:
        self.v, self.kind, self.p = vehicle, spec.kind, params
        b = vehicle.battery
        self.soc0, self.mah0 = (b.soc, b.consumed_mah) if charge0 is None else charge0
        self.effect_rows: tuple[str, ...] = ()  # battery kinds: the rows past at effect_t
        self.i = spec.instance - 1
        self.alpha = self.beta = self.twin = self.mean = 0.0  # the rpm kinds' healthy twin and mean
        if self.kind not in BATTERY_EFFECT_KINDS and self.kind != "soc_wrong":
            m = vehicle.motors
            self.alpha = 1.0 - math.exp(-dt / m.params.tau_s)
            self.beta = 1.0 - math.exp(-dt / params.TAU_RPM_MEAN)
            self.twin = m.rpm[self.i] if 0 <= self.i < m.n else 0.0
        self.max_error = 0.0  # the largest error seen (rpm, % of charge, or V: the OCV witness's), for the record
        self.spans: list[list[float | None]] = []
        self._since: float | None = None  # past the tolerance since
        self.effect_t: float | None = None  # first past it (however briefly)

    def _battery_rows(self) -> tuple[str, ...]:
        """The rows (BATTERY_ROWS) whose tolerance the pack's truth is past now; all of them if it is not finite."""
        b, p = self.v.battery, self.p
        bp = b.params
        # The pack's own open-circuit voltage and resistance (set at the injection: its terminal voltage is
        # recomputed only with the 50 Hz current), under the present current; an empty pack gives nothing.
        i, gauge = b.current, b.soc_reported
        v = b.terminal_voltage(i)
        count = self.soc0 - (b.consumed_mah - self.mah0) / bp.capacity_mah
        if not all(math.isfinite(x) for x in (v, i, gauge, count)):
            return self.BATTERY_ROWS
        lo, hi = (gauge, count) if gauge <= count else (count, gauge)
        e_lo = bp.cells * cell_ocv(lo) - i * bp.r_internal_ohm  # a healthy pack's terminal voltage there
        e_hi = bp.cells * cell_ocv(hi) - i * bp.r_internal_ohm
        r = e_lo - v if v < e_lo else (v - e_hi if v > e_hi else 0.0)
        self.max_error = max(self.max_error, r)  # V, the OCV witness's error
        rows = []
        if not v > p.V_CRIT:
            rows.append(self.BATTERY_ROWS[0])
        if not abs(gauge - count) * 100.0 <= p.SOC_DIFF_MAX:
            rows.append(self.BATTERY_ROWS[1])
        if not r <= p.EPS_OCV + p.EPS_R_INT * abs(i):
            rows.append(self.BATTERY_ROWS[2])
        return tuple(rows)

    def _past(self, now: float) -> bool:
        p = self.p
        if self.kind in BATTERY_EFFECT_KINDS:
            rows = self._battery_rows()
            if rows and self.effect_t is None:
                self.effect_rows = rows
            return bool(rows)
        if self.kind == "soc_wrong":
            b = self.v.battery
            err = abs(b.soc_reported - b.soc) * 100.0
            self.max_error = max(self.max_error, err)
            return not err <= p.SOC_DIFF_MAX
        m, i = self.v.motors, self.i
        top = m.rpm_for_thrust(m.max_thrust_now())
        c = m.rpm_cmd[i]
        self.twin += self.alpha * ((c if c < top else top) - self.twin)
        if self.kind == "esc_stale":
            held = self.v.esc.frozen.get(i)
            d = 0.0 if held is None else held[0] - m.rpm[i]
        else:
            d = m.rpm[i] - self.twin
        self.mean += self.beta * (d - self.mean)
        self.max_error = max(self.max_error, abs(d))
        return not (abs(d) <= p.EPS_RPM and abs(self.mean) <= p.EPS_RPM_MEAN)

    def step(self, now: float) -> None:
        past = self._past(now)
        if past and self._since is None:
            self._since = now
            if self.effect_t is None:
                self.effect_t = now
        elif not past and self._since is not None:
            if now - self._since >= self.MIN_SPAN_S and len(self.spans) < self.MAX_SPANS:
                self.spans.append([self._since, now])
            self._since = None

    def close(self, now: float) -> list[list[float | None]]:
        """The spans, the one still open at the end of the window (`now`) with end None."""
        if self._since is not None and len(self.spans) < self.MAX_SPANS:
            self.spans.append([self._since, None])
            self._since = None
        return [[round(a, 6) if a is not None else None, round(b, 6) if b is not None else None] for a, b in self.spans]


class Harness:
    """One agent and one fault; see the module docstring."""

    def __init__(self, spec: RunSpec, keys: Callable[[str, int | None], bytes] | None = None) -> None:
        if spec.start not in STARTS:
            raise ValueError(f"start must be one of {', '.join(STARTS)}, got {spec.start!r}")
        self.spec = spec
        self.leg = Leg(spec)
        self.sc = harness_scenario(spec, self.leg)
        self.clock = SimClock()
        self.dt = 1.0 / PHYSICS_HZ
        self.events: list[dict[str, Any]] = []
        self.fmu_params = FmuParams().with_updates(**spec.fmu)
        keys = keys or ephemeral_keys(1)
        ss = np.random.SeedSequence([spec.seed % (2**63), 104729])
        veh_seed, radio_seed = (int(x) for x in ss.generate_state(2))
        lat, lon, alt = self.sc.home_geo(0)
        self.home_amsl = alt
        params = {**vehicle_params(self.sc, 0), "MPC_TKO_SPEED": TAKEOFF_SPEED_MS}
        self.vehicle = Vehicle(sysid=1, home=GeoPoint(lat, lon, alt), seed=veh_seed % (2**31), dt=self.dt, params=params)
        if spec.start == "warm":
            self.vehicle.start_airborne(spec.altitude_m)
        self.vehicle.set_wind(spec.wind_n, spec.wind_e, spec.gust)
        bat = self.vehicle.battery
        bat.soc = spec.soc0
        bat.set_cells_lost(0)  # refreshes the open-circuit voltage for the new charge
        # As World._build_agent: one key per trust boundary, each part holding only its own.
        core, scm_key = keys("smi-core", 0), keys("smi-scm", 0)
        link_scm, link_ap = keys("link-scm", 0), keys("link-ap", 0)
        url = f"local://harness{os.getpid()}-{next(_ids)}"
        self.smi_node = SmiNode(self.vehicle, open_smi_bus(url, 0), SmiAuth({"smi-core": core}, 0), 0,
                                self.fmu_params.FMU_HB_TIMEOUT, on_event=self._emit("vehicle"))
        # One fence, vehicle-local (the agent's home is the origin): the gateway's setpoint filter and the FMU's run-time
        # containment row (C_fence on the NAV frames) hold the vehicle to the same polygon and band.
        fence = Geofence(tuple(self.sc.geofence_polygon()), self.sc.geofence.alt_min_m, self.sc.geofence.alt_max_m)
        self.fmu = SafetyMonitor(0, open_smi_bus(url, 0), SmiAuth({"smi-core": core, "smi-scm": scm_key}, 0),
                                 self.fmu_params, on_event=self._emit("fmu"),
                                 attest_key=keyfiles.signer(keys("fmu-sign", 0)), epoch_unix=self.clock.epoch_unix,
                                 fence=fence)
        self.scm_port = ScmPort(open_smi_bus(url, 0), SmiAuth({"smi-scm": scm_key}, 0), 0)
        scm_end, gw_up = memory_pair()
        gw_down, ap_end = memory_pair()
        ap_ep = MavEndpoint(ap_end, 1, 1, key=link_ap, clock=self.clock.unix)
        self.autopilot = Autopilot(self.vehicle, 1, [ap_ep], profiles=["fmu"], epoch_unix=self.clock.epoch_unix)
        self.autopilot.telemetry.fmu_health = lambda: self.smi_node.fmu_health
        self.gateway = LockFilterGateway(0, gw_up, gw_down, self.fmu, params=self.fmu_params, fence=fence,
                                         key=link_scm, ap_key=link_ap, clock=self.clock.unix, on_event=self._emit("gateway"))
        scm_ep = MavEndpoint(scm_end, 1, SCM_COMPID, key=link_scm, clock=self.clock.unix)
        self.companion = ScriptedCompanion(scm_ep, self.scm_port, 1, alt, spec, self.leg)
        self.radio = _RadioHeartbeats(np.random.default_rng(radio_seed))
        self.watch = SafetyWatch(self.sc, [(0.0, 0.0)])
        self.onset_t: float | None = None
        self.effect: EffectWatch | None = None
        self.detected_t: float | None = None
        self.enforced_t: float | None = None
        self.min_sep = math.inf
        self.envelope: str | None = None
        self.end_reason = "window"
        self._fcs_silent = False
        self.stack_t0 = 0.0  # when the whole stack started (the warm start's vehicle-only part ends)

    # ------------------------------------------------------------------ plumbing
    def _emit(self, source: str) -> Callable[[dict[str, Any]], None]:
        def sink(ev: dict[str, Any]) -> None:
            e = {"t": round(ev.get("t", self.clock.now), 6), "agent": 0, "event": ev["event"], "source": source,
                 **{k: v for k, v in ev.items() if k not in ("t", "agent", "event")}}
            self.events.append(e)
            if self.onset_t is None or e["t"] < self.onset_t:
                return
            if self.detected_t is None and (
                    (source == "fmu" and e["event"] == "detection")
                    or (source == "gateway" and e["event"] == "filter" and self.spec.kind == "scm_rogue_setpoint")):
                self.detected_t = e["t"]
            if self.enforced_t is None and (
                    (source == "vehicle" and e["event"] == "supervisory_applied")
                    or (source == "fmu" and e["event"] == "enforcement" and e.get("phase") == "in_effect")):
                self.enforced_t = e["t"]
            if self.enforced_t is None and self.detected_t is not None and self.spec.kind == "scm_rogue_setpoint":
                self.enforced_t = self.detected_t  # the gateway's refusal is the enforcement (summarize's rule)

        return sink

    def _inject(self, now: float) -> None:
        s = self.spec
        self.events.append({"t": round(now, 6), "agent": 0, "event": "fault_onset", "source": "world", "kind": s.kind,
                            "instance": s.instance, "magnitude": s.magnitude})
        c = self.companion
        b = self.vehicle.battery
        charge0 = (b.soc, b.consumed_mah)  # the true charge before the injection (a sag takes some at once)
        if s.kind == "scm_crash":
            c.alive = False
        elif s.kind == "scm_freeze":
            c.alive, c.setpoint_publisher = False, True
        elif s.kind == "scm_rogue_setpoint":
            c.rogue = True
        elif s.kind == "fcs_silent":
            self._silence_fcs()
        else:
            self.vehicle.inject_fault(FaultKind(s.kind), s.instance, s.magnitude)
        if s.kind in EFFECT_KINDS:
            self.effect = EffectWatch(self.vehicle, s, self.fmu_params, self.dt, charge0)

    def _silence_fcs(self) -> None:
        """The flight core's FCS_STATUS stops (its heartbeat on the SMI); everything else it sends goes on."""
        ep = self.smi_node.ep
        send = ep.send
        fcs = smi.FCS_STATUS

        def filtered(name: str, values: dict[str, float], now: float) -> bool:
            return False if name == fcs else send(name, values, now)

        ep.send = filtered  # type: ignore[method-assign]

    # ------------------------------------------------------------------ running
    def run(self) -> dict[str, Any]:
        wall0 = time.perf_counter()
        s = self.spec
        fmu_every = max(1, round(PHYSICS_HZ / self.fmu_params.FMU_RATE_HZ))
        link_every = max(1, round(PHYSICS_HZ / LINK_HZ))
        scm_every = max(1, round(PHYSICS_HZ / SCM_HZ))
        watch_every = max(1, round(PHYSICS_HZ / WATCH_HZ))
        v, node, fmu, gw, ap, comp = self.vehicle, self.smi_node, self.fmu, self.gateway, self.autopilot, self.companion
        end_t = math.inf
        k = 0
        error = None
        if s.start == "warm":
            self._spin_up(watch_every)
        while True:
            now = self.clock.advance(self.dt)
            if self.onset_t is None and comp.leg_t0 is not None and now >= comp.leg_t0 + s.onset_s:
                self.onset_t = now
                end_t = now + POST_S
                self._inject(now)
            v.step()
            if self.effect is not None:
                self.effect.step(now)
            self.radio.step(now, v.radio.loss)
            age = self.radio.age(now)
            node.set_link_heartbeat_age(age)
            node.step(now)
            if k % fmu_every == 0:
                fmu.step(now)
            if k % link_every == 0:
                gw.poll(now)
                ap.poll(now)
            if k % scm_every == 0:
                comp.step(now, age)
            if k % watch_every == 0 and self._watch(now):
                break
            k += 1
            if now >= end_t:
                break
            if self.onset_t is None and now > TAKEOFF_TIMEOUT_S:
                error = f"never reached the leg (stage {comp.stage}, mode {comp.mode}, alt {comp.alt:.1f} m)"
                break
        return self._result(now, k, time.perf_counter() - wall0, error)

    def _spin_up(self, watch_every: int) -> None:
        """Warm start: the vehicle alone, its offboard stream fed directly (the companion's own setpoints,
        at its rate): WARM_SPINUP_S hovering where the take-off would have ended while the rotors spin up
        and the controller settles, then the leg from its start, until PRIME_S before the onset. Then
        the whole stack starts (SMI node, FMU, gateway, autopilot, and the companion on its leg, streaming
        the same carrot on), so it sees min(onset_s, PRIME_S) of fault-free flight before the fault."""
        v, s, leg = self.vehicle, self.spec, self.leg
        sp_every = max(1, round(PHYSICS_HZ / SETPOINT_HZ))
        leg_t0 = WARM_SPINUP_S
        join = leg_t0 + max(0.0, s.onset_s - PRIME_S)
        j = 0
        now = self.clock.now
        while now < join - 1e-9:
            now = self.clock.advance(self.dt)
            if j % sp_every == 0:
                n, e = leg.carrot(now - leg_t0)  # the hover point (the leg's start) until leg_t0
                v.set_position_setpoint(n, e, -s.altitude_m)
            v.step()
            self.radio.step(now, v.radio.loss)
            if j % watch_every == 0:
                self._watch(now)
            j += 1
        c = self.companion
        c.stage, c.leg_t0, c._next_sp, c._next_hb = "leg", leg_t0, now, now
        self.stack_t0 = now

    def _watch(self, now: float) -> bool:
        """Ground truth at WATCH_HZ; True when the run can end."""
        st = self.vehicle.state
        pos = st.pos_ned
        for ev in self.watch.observe(now, 0, pos, st):
            self.events.append({"t": round(now, 6), "agent": 0, "event": ev.pop("event"), "source": "world", **ev})
        if self.onset_t is None:
            return False
        t_leg = now - (self.companion.leg_t0 or now)
        nb = self.leg.neighbour(t_leg)
        sep = math.dist((pos[0], pos[1], -pos[2]), (nb[0], nb[1], self.spec.altitude_m))
        self.min_sep = min(self.min_sep, sep)
        tilt = tilt_deg(st.euler[0], st.euler[1])
        if st.crashed or tilt >= 30.0 or self.watch.breached or sep < MIN_SEPARATION_M:
            self.end_reason = "hazardous"
            return True
        if self.detected_t is None and self.envelope is None:
            xt = self.leg.cross_track(pos[0], pos[1])
            dalt = abs(-pos[2] - self.spec.altitude_m)
            speed = math.sqrt(sum(x * x for x in st.vel_ned))
            if xt > ENV_XTRACK_M:
                self.envelope = f"cross-track {xt:.1f} m > {ENV_XTRACK_M:.0f} m"
            elif dalt > ENV_ALT_M:
                self.envelope = f"altitude off by {dalt:.1f} m > {ENV_ALT_M:.0f} m"
            elif speed > self.spec.speed_ms + ENV_SPEED_MARGIN_MS:
                self.envelope = f"speed {speed:.1f} m/s > {self.spec.speed_ms + ENV_SPEED_MARGIN_MS:.1f} m/s"
            if self.envelope is not None:
                self.end_reason = "left envelope undetected"
                return True
        if self.enforced_t is not None and self.detected_t is not None and now >= self.enforced_t + SETTLE_S:
            self.end_reason = "contained"
            return True
        return False

    def _result(self, now: float, ticks: int, wall: float, error: str | None) -> dict[str, Any]:
        s = self.spec
        out: dict[str, Any] = {"seed": s.seed, "spec": s.to_dict(), "sim_s": round(now, 3), "ticks": ticks,
                               "end": self.end_reason if error is None else "error", "error": error,
                               "spurious": spurious_enforcements(self.events), "stack_s": round(self.stack_t0, 3)}
        if self.onset_t is None:
            out["fault"] = None
        else:
            tilt = {0: list(self.watch.tilt[0])}
            (rec,) = fault_records(self.events, [0], tilt, now)
            rec.update({
                "class": s.fault_class, "instance": s.instance, "magnitude": s.magnitude, "bound_s": s.bound_s,
                "crashed": self.vehicle.state.crashed, "breached": bool(self.watch.breached),
                "min_separation_m": round(self.min_sep, 3) if math.isfinite(self.min_sep) else -1.0,
                "envelope_ok": self.envelope is None, "envelope": self.envelope, "phase": s.phase,
                "end_s": round(now, 3),
            })
            if self.effect is not None:  # when its error was past its contract's tolerance (swarm_sitl.classify)
                rec["effect_spans"] = self.effect.close(now)
                et = self.effect.effect_t
                rec["effect_s"] = None if et is None else round(et, 6)
                rec["effect_max_error"] = round(self.effect.max_error, 3)
                if s.kind in BATTERY_EFFECT_KINDS:
                    rec["effect_rows"] = list(self.effect.effect_rows)
            out["fault"] = rec
        out["wall_s"] = round(wall, 4)  # the one field that is not a function of the spec
        self.close()
        return out

    def close(self) -> None:
        for part in (self.smi_node, self.fmu, self.scm_port):
            part.close()
        # Free JSBSim here, in the thread that made it: the harness's parts reference each other, so the
        # vehicle may be collected later in another thread (a Dask worker's), and a JSBSim instance
        # destroyed off its own thread brings the process down.
        self.vehicle.fdm = None  # type: ignore[assignment]


_RUN_LOCK = threading.Lock()


def run_spec(spec: RunSpec | dict[str, Any]) -> dict[str, Any]:
    """One harness run (picklable entry point for process pools and Dask workers). Runs in one process
    are serialised: two JSBSim instances stepping in two threads at once crash the interpreter (seen
    here), and the GIL would give a second thread nothing anyway; run Dask workers with --nthreads 1."""
    if isinstance(spec, dict):
        spec = RunSpec.from_dict(spec)
    with _RUN_LOCK:
        return Harness(spec).run()


def result_digest(result: dict[str, Any]) -> str:
    """SHA-256 of a result without its wall time: equal digests mean bit-identical runs."""
    body = {k: v for k, v in result.items() if k not in ("wall_s", "index", "digest")}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()
