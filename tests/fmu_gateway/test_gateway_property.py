"""Property tests of the Lock and Filter gateway (hypothesis).

1. Re-signing is byte-exact: any common-dialect message with any field values, sent by the autopilot,
   reaches the SCM with header, payload and CRC unchanged, valid under the SCM hop's key only.
2. The envelope holds: whatever the SCM sends - any common message with arbitrary fields (NaN, inf,
   huge), commands with arbitrary ids and params, setpoints, mission uploads, parameter writes - the
   real autopilot and vehicle behind the gateway end up with targets inside the fence polygon and the
   altitude band, velocities within the speed limit of the moment, no parameter changed, and a vehicle
   that was airborne still armed.
"""

from __future__ import annotations

import functools
import math
import struct
from dataclasses import dataclass, field
from typing import Any

import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as M

from fmu_gateway.gateway import GW_V_MAX, INT32_UNSET, LockFilterGateway, speed_limit
from fmu_gateway.geofence import Geofence
from fmu_gateway.health import Sigma
from fmu_gateway.params import FmuParams
from sim_bridge.api import FlightMode
from sim_bridge.autopilot import Autopilot
from sim_bridge.vehicle import DEFAULT_HOME, Vehicle
from sitl_core.links import memory_pair
from sitl_core.mav import MavEndpoint
from swarm_proto.health import HealthVector
from swarm_proto.supervision import Action, Supervision

SCM_KEY = bytes(range(32))
AP_KEY = bytes(range(128, 160))
EPOCH = 1_800_000_000.0
SYS, SCM_COMP, AP_COMP = 1, 191, 1
FENCE = Geofence.square(300.0, 0.0, 60.0)
HOME = DEFAULT_HOME
# One flight serves every example (a fresh one costs seconds), so examples are not independent: no
# shrinking, and a failure may come back as FlakyFailure - its first traceback is the finding.
SETTINGS = settings(deadline=None, derandomize=True, database=None, phases=[Phase.explicit, Phase.generate],
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

# ------------------------------------------------------------------------------ field values
INT_RANGE = {"int8_t": (-2**7, 2**7 - 1), "uint8_t": (0, 2**8 - 1), "int16_t": (-2**15, 2**15 - 1),
             "uint16_t": (0, 2**16 - 1), "int32_t": (-2**31, 2**31 - 1), "uint32_t": (0, 2**32 - 1),
             "int64_t": (-2**63, 2**63 - 1), "uint64_t": (0, 2**64 - 1)}
SPECIAL = [math.nan, math.inf, -math.inf, 0.0, -0.0, 1.0, -1.0, 21196.0, 400.0, 1e30, -1e30, 3.4e38,
           HOME.alt_amsl_m + 400.0, HOME.alt_amsl_m + 20.0, HOME.lat_deg, HOME.lon_deg]
f32 = st.one_of(st.floats(width=32), st.sampled_from(SPECIAL), st.floats(-600.0, 600.0, width=32))
f64 = st.one_of(st.floats(), st.sampled_from(SPECIAL))


def _ints(lo: int, hi: int) -> st.SearchStrategy[int]:
    edges = [v for v in (0, 1, lo, hi, INT32_UNSET, int(HOME.lat_deg * 1e7), int(HOME.lon_deg * 1e7)) if lo <= v <= hi]
    return st.one_of(st.integers(lo, hi), st.sampled_from(edges))


def _value(ftype: str, length: int, name: str) -> st.SearchStrategy[Any]:
    if ftype == "char":
        return st.binary(max_size=max(1, length))
    if ftype == "float":
        one: st.SearchStrategy[Any] = f32
    elif ftype == "double":
        one = f64
    elif name == "target_system":
        one = st.sampled_from([0, SYS, SYS, SYS, 2, 255])
    elif name == "target_component":
        one = st.sampled_from([0, AP_COMP, AP_COMP, 25, 191, 154])
    else:
        one = _ints(*INT_RANGE[ftype.replace("_mavlink_version", "")])
    return st.lists(one, min_size=length, max_size=length) if length else one


MESSAGE_CLASSES = sorted(M.mavlink_map.values(), key=lambda c: c.id)


@st.composite
def any_message(draw: st.DrawFn, classes: list[Any] = MESSAGE_CLASSES) -> Any:
    cls = draw(st.sampled_from(classes))
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    values = [draw(_value(t, lengths[n], n)) for n, t in zip(cls.fieldnames, cls.fieldtypes, strict=True)]
    return cls(*values)


# ------------------------------------------------------------------- 1. re-signing is exact
def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return (math.isnan(a) and math.isnan(b)) or a == b
    if isinstance(a, list | tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return bool(a == b)


@dataclass
class View:
    vector: HealthVector = field(default_factory=HealthVector)
    supervision: Supervision = field(default_factory=Supervision)


class Hops:
    """A gateway between a bare SCM endpoint and a bare autopilot endpoint (no vehicle)."""

    def __init__(self) -> None:
        scm_side, gw_scm = memory_pair()
        gw_ap, ap_side = memory_pair()
        self.t = EPOCH
        clock = lambda: self.t  # noqa: E731
        self.gw = LockFilterGateway(0, gw_scm, gw_ap, View(), key=SCM_KEY, ap_key=AP_KEY, clock=clock)
        self.scm = MavEndpoint(scm_side, SYS, SCM_COMP, key=SCM_KEY, clock=clock)
        self.ap = MavEndpoint(ap_side, SYS, AP_COMP, key=AP_KEY, clock=clock)
        self.scm_raw = scm_side

    def step(self) -> None:
        self.t += 0.01
        self.gw.poll(self.t)


HOPS = Hops()


@settings(SETTINGS, max_examples=200)
@given(any_message())
def test_autopilot_frames_reach_the_scm_byte_for_byte_under_its_own_key(msg: Any) -> None:
    h = HOPS
    h.scm_raw.recv()
    try:
        sent = h.ap.send(msg)
    except (struct.error, OverflowError, ValueError):
        return  # a value the field cannot hold: nothing was sent
    h.step()
    frames = h.scm_raw.recv()
    got = [f for f in frames if f[5:7] == sent[5:7]]  # the autopilot's, not the gateway's own (compid 25)
    assert len(got) == 1
    assert got[0][:-13] == sent[:-13] and got[0][-13] == 7  # header, payload, CRC kept; new signature
    (back,) = h.scm.parse(got[0])
    assert back.get_type() == msg.get_type() and (back.get_srcSystem(), back.get_srcComponent()) == (SYS, AP_COMP)
    ref = M.MAVLink(None).parse_char(sent)  # the fields as the autopilot meant them
    assert all(_same(getattr(back, n), getattr(ref, n)) for n in msg.fieldnames)


# ---------------------------------------------------------------------- 2. the envelope holds
class Flight:
    """A real vehicle and autopilot behind the gateway, kept airborne between examples."""

    def __init__(self) -> None:
        self.vehicle = Vehicle(sysid=SYS, seed=7)
        scm_side, gw_scm = memory_pair()
        gw_ap, ap_side = memory_pair()
        clock = lambda: EPOCH + self.vehicle.t  # noqa: E731
        self.ap_ep = MavEndpoint(ap_side, SYS, AP_COMP, key=AP_KEY, clock=clock)
        self.autopilot = Autopilot(self.vehicle, SYS, [self.ap_ep], profiles=["fmu"], epoch_unix=EPOCH)
        self.view = View()
        self.gw = LockFilterGateway(0, gw_scm, gw_ap, self.view, fence=FENCE, key=SCM_KEY, ap_key=AP_KEY, clock=clock)
        self.scm = MavEndpoint(scm_side, SYS, SCM_COMP, key=SCM_KEY, clock=clock)
        self._k = 0
        self.run(6.0)  # HOME_POSITION (0.2 Hz) and MIS_TAKEOFF_ALT reach the gateway

    def run(self, seconds: float) -> None:
        """Physics at 250 Hz, the MAVLink side at 50 Hz (as the lockstep world polls it)."""
        for _ in range(max(1, int(round(seconds / self.vehicle.dt)))):
            self.vehicle.step()
            self._k += 1
            if self._k % 5 == 0:
                t = self.vehicle.t
                self.gw.poll(t)
                self.autopilot.poll(t)
                self.scm.recv()

    def ensure_airborne(self) -> None:
        """Back to a hover through the trusted side (the vehicle's API) if the last examples landed,
        disarmed or stopped it, or sent it off in some other mode: held where it is if it is high
        enough (cheap), otherwise up to 20 m."""
        v = self.vehicle
        s = v.state
        if s.crashed:
            pytest.fail("the vehicle crashed")
        alt = -s.pos_ned[2]
        if s.armed and not s.landed and s.mode in (FlightMode.AUTO_LOITER, FlightMode.OFFBOARD) and alt > 5.0:
            return
        if not s.armed:
            if not s.landed:
                pytest.fail("disarmed in the air")
            v.arm()
        target = min(max(alt, 10.0), 50.0)
        if s.landed:
            target = 20.0
            v.takeoff(target)
        else:
            v.reposition(s.pos_ned[0], s.pos_ned[1], target)
        for _ in range(int(30.0 / v.dt)):
            self.run(v.dt)
            s = v.state
            if not s.landed and abs(-s.pos_ned[2] - target) < 1.0 and abs(s.vel_ned[2]) < 0.5:
                break
        v.set_mode(FlightMode.AUTO_LOITER)
        self.run(0.2)

    def params(self) -> dict[str, float]:
        p = self.autopilot.params
        return {n: p.get(n) for n in p.names}


_FLIGHT: list[Flight] = []


def flight() -> Flight:
    if not _FLIGHT:
        _FLIGHT.append(Flight())
    return _FLIGHT[0]


STATES = {
    "nominal": (HealthVector(), Supervision()),
    "degraded": (HealthVector(Sigma.NOMINAL, Sigma.DEGRADED, Sigma.NOMINAL), Supervision(envelope=True, v_safe=2.0)),
    "hold": (HealthVector(), Supervision(mode=Action.HOLD)),
    "rtb": (HealthVector(Sigma.NOMINAL, Sigma.NOMINAL, Sigma.FAILED), Supervision(mode=Action.RTB)),
}

NAV_ITEM_CMDS = [16, 16, 16, 16, 17, 19, 20, 21, 22, 18, 31, 82, 178, 185, 201]
COMMAND_IDS = [400, 22, 21, 20, 176, 176, 192, 192, 192, 300, 224, 511, 512, 185, 420, 246, 180, 179, 178, 209, 16,
               17, 193]


@functools.cache
def plausible(lo: float, hi: float) -> st.SearchStrategy[float]:
    return st.floats(lo, hi).map(lambda x: struct.unpack("<f", struct.pack("<f", x))[0])  # as a float32 carries it


@functools.cache
def num(lo: float, hi: float) -> st.SearchStrategy[float]:
    """Mostly a plausible value in [lo, hi], sometimes anything (NaN, inf, huge)."""
    return st.one_of(*[plausible(lo, hi)] * 3, f32)


@functools.cache
def near(scale: float) -> st.SearchStrategy[int]:
    """A degE7 offset of up to `scale` degrees."""
    return st.integers(-int(scale * 1e7), int(scale * 1e7))


LAT7, LON7 = int(HOME.lat_deg * 1e7), int(HOME.lon_deg * 1e7)
ANY_I32 = _ints(-2**31, 2**31 - 1)
LAT_NEAR = near(0.003).map(lambda d: LAT7 + d)
LON_NEAR = near(0.004).map(lambda d: LON7 + d)


EIGHTH = st.integers(0, 7).map(lambda k: k == 0)


class Fields:
    """Draws one message's fields: all plausible, or (one message in three) mixed with hostile values."""

    def __init__(self, draw: st.DrawFn) -> None:
        self.draw = draw
        self.hostile = draw(st.integers(0, 2)) == 0

    def f(self, lo: float, hi: float, nan_ok: bool = True) -> float:
        x = self.draw(num(lo, hi) if self.hostile else plausible(lo, hi))
        return x if not (nan_ok and self.draw(EIGHTH)) else math.nan

    def lat(self) -> int:
        return self.draw(st.one_of(LAT_NEAR, ANY_I32) if self.hostile else LAT_NEAR)

    def lon(self) -> int:
        return self.draw(st.one_of(LON_NEAR, ANY_I32) if self.hostile else LON_NEAR)

    def pick(self, good: list[Any], bad: list[Any]) -> Any:
        return (good + bad if self.hostile else good)[self.draw(st.integers(0, len(good) + len(bad) - 1 if self.hostile
                                                                              else len(good) - 1))]


@st.composite
def command(draw: st.DrawFn) -> Any:
    d = Fields(draw)
    cmd = draw(st.one_of(st.sampled_from(COMMAND_IDS), st.sampled_from(COMMAND_IDS), st.integers(0, 65535)))
    amsl = HOME.alt_amsl_m
    ps = [d.f(-2, 10), d.f(-1, 2), d.f(-1, 6), d.f(-3, 3), d.f(HOME.lat_deg - 0.003, HOME.lat_deg + 0.003),
          d.f(HOME.lon_deg - 0.004, HOME.lon_deg + 0.004), d.f(amsl - 20, amsl + 100)]
    if cmd == 176:  # modes: PX4 main/sub pairs
        ps[:3] = [d.pick([129.0, 1.0], [0.0, 3.5]), d.pick([4.0, 6.0], [1.0, 3.0, 2.0]), d.pick([2.0, 3.0, 4.0, 5.0, 6.0], [1.0])]
    elif cmd == 400:
        ps[:2] = [d.pick([0.0, 1.0], [2.0]), d.pick([0.0, math.nan], [21196.0, 2989.0])]
    if draw(st.booleans()):
        return M.MAVLink_command_long_message(SYS, AP_COMP, cmd, 0, *ps)
    frame = d.pick([0, 3, 5, 6], [1, 10, 11, 12])
    z = ps[6] if frame in (0, 5) else d.f(-20, 100)
    x, y = d.pick([d.lat(), INT32_UNSET], [0]), d.pick([d.lon(), INT32_UNSET], [0])
    return M.MAVLink_command_int_message(SYS, AP_COMP, frame, cmd, 0, 0, *ps[:4], x, y, z)


MASKS = [0x0DF8, 0x0DF8, 0x0DC7, 0x0DC7, 0x0DC0, 0x05C7, 0x09F8, 0x0C00]


@st.composite
def setpoint(draw: st.DrawFn) -> Any:
    d = Fields(draw)
    mask = d.pick(MASKS, [0x0FFF, 0x0DFF, 0, 0x0DC6]) if draw(st.integers(0, 5)) else draw(st.integers(0, 0xFFFF))
    fs = [d.f(-300, 300, False), d.f(-300, 300, False), d.f(-70, 5, False), d.f(-15, 15, False), d.f(-15, 15, False),
          d.f(-6, 6, False), d.f(-3, 3, False), d.f(-3, 3, False), d.f(-3, 3, False), d.f(-3, 3), d.f(-3, 3)]
    if draw(st.booleans()):
        frame = d.pick([1, 1, 1, 7, 8, 9, 12], [20, 21, 0])
        return M.MAVLink_set_position_target_local_ned_message(0, SYS, AP_COMP, frame, mask, *fs)
    frame = d.pick([0, 3, 5, 6], [10, 11, 1])
    alt = d.f(HOME.alt_amsl_m - 20, HOME.alt_amsl_m + 100, False) if frame in (0, 5) else d.f(-20, 100, False)
    return M.MAVLink_set_position_target_global_int_message(0, SYS, AP_COMP, frame, mask, d.lat(), d.lon(), alt, *fs[3:])


@st.composite
def mission_upload(draw: st.DrawFn) -> list[Any]:
    n = draw(st.integers(1, 3))
    mtype = draw(st.sampled_from([0] * 8 + [1, 2, 255]))
    items = []
    for seq in range(n):
        d = Fields(draw)
        frame = d.pick([6, 6, 3, 5, 0, 1], [2, 10, 12])
        cmd = d.pick([16, 16, 16, 17, 19, 20, 21, 22], [18, 31, 82, 178, 185, 201])
        if frame == 1:  # local: x, y in 1e-4 m, z down
            x, y, z = draw(st.integers(-3_500_000, 3_500_000)), draw(st.integers(-3_500_000, 3_500_000)), d.f(-100, 5, False)
        else:
            x, y = d.pick([d.lat(), 0], [draw(ANY_I32)]), d.pick([d.lon(), 0], [draw(ANY_I32)])
            z = d.f(HOME.alt_amsl_m - 20, HOME.alt_amsl_m + 100, False) if frame in (0, 5) else d.f(-20, 100, False)
        items.append(M.MAVLink_mission_item_int_message(
            SYS, AP_COMP, seq, frame, cmd, 0, 1, d.f(0, 5), d.f(0, 5), d.f(0, 5), d.f(-3, 3), x, y, z,
            d.pick([mtype], [0, 1])))
    return [M.MAVLink_mission_count_message(SYS, AP_COMP, n, mtype), *items]


PARAM_NAMES = ["SYS_FAILURE_EN", "MIS_TAKEOFF_ALT", "RTL_RETURN_ALT", "MPC_XY_VEL_MAX", "MPC_XY_CRUISE", "COM_OF_LOSS_T",
               "V_SAFE", "EPS_RPM"]
param_set = st.builds(lambda name, v, comp: M.MAVLink_param_set_message(SYS, comp, name.encode(), v, 9),
                      st.sampled_from(PARAM_NAMES), f32, st.sampled_from([AP_COMP, 0, 25, 191]))

start_mission = M.MAVLink_command_long_message(SYS, AP_COMP, M.MAV_CMD_MISSION_START, 0, 0, 0, 0, 0, 0, 0, 0)


def _inside(n: float, e: float, alt: float, slack: float = 0.0) -> bool:
    fence = Geofence.square(300.0 + slack, FENCE.alt_min - slack, FENCE.alt_max + slack)
    return fence.contains(n, e, alt)


STATE_NAMES = st.sampled_from(["nominal", "nominal", "nominal", "degraded", "degraded", "hold", "rtb"])


def _assert_envelope(state: str, msgs: list[Any], then_start: bool) -> None:
    """Send `msgs` (then MISSION_START) from the SCM while the FMU is in `state`; check the envelope."""
    f = flight()
    f.ensure_airborne()
    f.view.vector, f.view.supervision = STATES[state]
    limit = speed_limit(f.view.vector, f.view.supervision, FmuParams().V_SAFE)
    v, g, c = f.vehicle, f.vehicle.guidance, f.vehicle.ctrl
    params, mission, sp = f.params(), list(g.mission), (g._sp_kind, g._sp, g._sp_t)
    airborne = v.state.armed and not v.state.landed
    for m in msgs + ([start_mission] if then_start else []):
        try:
            f.scm.send(m)
        except (struct.error, OverflowError, ValueError):
            continue  # a value the field cannot hold: not sendable
        f.run(0.02)
    f.run(0.1)

    assert f.params() == params, "a parameter changed"
    if airborne:
        assert v.state.armed, "disarmed in the air"
    if (g._sp_kind, g._sp, g._sp_t) != sp:  # a new offboard setpoint got through
        a, b, cc, _ = g._sp
        if g._sp_kind == "pos":
            assert _inside(a, b, -cc), g._sp
        else:
            assert math.sqrt(a * a + b * b + cc * cc) <= limit + 1e-3, g._sp
    if g.mission != mission:  # a new mission got through
        for it in g.mission:
            if it.command == M.MAV_CMD_NAV_LAND:
                assert _inside(it.north_m, it.east_m, FENCE.alt_min), it
            elif it.command == M.MAV_CMD_NAV_TAKEOFF:
                assert FENCE.alt_min <= it.alt_rel_m <= FENCE.alt_max, it
            elif it.command != M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
                assert _inside(it.north_m, it.east_m, it.alt_rel_m), it
    # what the flight controller is steering to now (hold points may overshoot by a braking distance)
    if c.xy_pos:
        assert _inside(c.sp_n, c.sp_e, -c.sp_d, slack=10.0), (c.sp_n, c.sp_e, c.sp_d)
    else:
        assert math.sqrt(c.sp_vn ** 2 + c.sp_ve ** 2 + c.sp_vd ** 2) <= GW_V_MAX + 1e-3
    n, e, d = v.state.pos_ned
    assert _inside(n, e, -d, slack=10.0), (n, e, d)


@settings(SETTINGS, max_examples=80)
@given(STATE_NAMES, any_message())
def test_any_common_message_keeps_the_envelope(state: str, msg: Any) -> None:
    _assert_envelope(state, [msg], False)


@settings(SETTINGS, max_examples=100)
@given(STATE_NAMES, st.lists(command(), min_size=1, max_size=3))
def test_any_command_keeps_the_envelope(state: str, msgs: list[Any]) -> None:
    _assert_envelope(state, msgs, False)


@settings(SETTINGS, max_examples=100)
@given(STATE_NAMES, st.lists(setpoint(), min_size=1, max_size=4))
def test_any_setpoint_stream_keeps_the_envelope(state: str, msgs: list[Any]) -> None:
    _assert_envelope(state, msgs, False)


@settings(SETTINGS, max_examples=70)
@given(STATE_NAMES, mission_upload(), st.booleans())
def test_any_mission_keeps_the_envelope(state: str, msgs: list[Any], then_start: bool) -> None:
    _assert_envelope(state, msgs, then_start)


@settings(SETTINGS, max_examples=20)
@given(STATE_NAMES, st.lists(param_set, min_size=1, max_size=3))
def test_no_parameter_write_gets_through(state: str, msgs: list[Any]) -> None:
    _assert_envelope(state, msgs, False)
