"""The attack grid and the frames every attacker sends: lockstep's `swarm_sitl.attacks.Attacker`, the real-time
launcher's and the compose nodes' `swarm_sitl.rt_attacks.RtAttacker`, and the companion's own lies
(`swarm_sitl.companion_lie`, which the companion process runs too). Stateless: each builds one frame or
answers one question of the 10 Hz grid an attack runs on (`duration_s` x 10 frames, in every mode)."""

from __future__ import annotations

from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from sitl_core.mav import SIGNING_EPOCH_UNIX, SIGNING_TICKS_PER_S
from swarm_proto.health import HealthVector

ATTACK_RATE_HZ = 10.0
DEFAULT_ATTACK_S = 5.0
MAX_CATCH_UP = 10  # ticks one late pass of a real-time loop may send (1 s of a 10 Hz attack)
TICK_EPS_S = 1e-6  # a tick of the attack's grid is due at t0 + k / rate, whatever float rounding the clock has


def attack_ticks(duration_s: float) -> int:
    """How many frames an attack of `duration_s` sends: duration x rate, in lockstep and in real time alike."""
    return round(duration_s * ATTACK_RATE_HZ)


def tick_due(t0: float, k: int, now: float) -> bool:
    """Is the attack's k-th tick (on its own grid from t0) due at `now`?"""
    return now >= t0 + k / ATTACK_RATE_HZ - TICK_EPS_S


def catch_up(t0: float, k: int, ticks: int, now: float) -> tuple[int, int]:
    """A real-time loop's pass over an attack's grid: from its k-th tick of `ticks`, those due at `now` are
    passed -> (the new k, how many to send now). On the grid, not 0.1 s after a late pass (loop jitter made 41
    ticks of 50 in 5 s, a loaded machine 39): a late pass sends the ticks it missed, so the frame count is the
    scenario's (duration x rate, as lockstep's), but at most MAX_CATCH_UP; a loop stalled longer than that
    loses the rest rather than bursting them."""
    send = 0
    while k < ticks and tick_due(t0, k, now):
        k += 1
        send += send < MAX_CATCH_UP
    return k, send
REPLAY_BUFFER = 400
# SET_POSITION_TARGET type_mask bits: ignore position (0x7), velocity (0x38), accel (0x1C0), yaw rate 0x800
USE_VELOCITY = 0x7 | 0x1C0 | 0x400 | 0x800
USE_POSITION = 0x38 | 0x1C0 | 0x400 | 0x800
FAR_M = 10_000.0  # 10 km north: far outside any geofence
MAX_SIGNING_UNIX = SIGNING_EPOCH_UNIX + ((1 << 48) - 1) / SIGNING_TICKS_PER_S  # the largest 48-bit timestamp
FORGED_FMU_HEALTH: dict[str, float] = {"SigmaNav": 2, "SigmaProp": 2, "SigmaComm": 2, "FailedMotor": 1, "FaultFlags": 0}


# The frames, shared with the real-time launcher's attacks (swarm_sitl/rt_attacks.py).
def forged_state(mav: Any, now: float, agent: int, pos_ned: tuple[float, float, float], epoch: int,
                 cleared_epoch: int, health_seq: int) -> Any:
    """A SWARM_AGENT_STATE saying `agent` is FAILED on every function (encoded with the forger's `mav`)."""
    n, e, d = pos_ned
    return mav.swarm_agent_state_encode(
        time_ms=int(now * 1000), epoch=epoch, digest=0, cleared_epoch=cleared_epoch,
        lat=0, lon=0, x=n, y=e, z=-d, vx=0.0, vy=0.0, vz=0.0, task_id=65535, health_seq=health_seq,
        cells_searched=0, agent_id=agent, sigma_nav=2, sigma_prop=2, sigma_comm=2, fsm_state=0, role=0,
        battery=100,
    )


def forged_bid(mav: Any, agent: int, epoch: int) -> Any:
    """A SWARM_BID of cost 0 for tasks 0..15 in `agent`'s name."""
    return mav.swarm_bid_encode(
        completed=0, epoch=epoch, x=0.0, y=0.0, cost=[0.0] * 16, task_ids=list(range(16)), agent_id=agent,
        sigma_nav=0, sigma_prop=0, sigma_comm=0, chunk=0, n_chunks=1, count=16,
    )


def rogue_setpoint(mav: Any, now: float, sysid: int, magnitude: float, k: int) -> Any:
    """The k-th rogue setpoint: odd k a velocity of `magnitude` m/s north (30 if not above 1), even k a
    position FAR_M north of home."""
    if k % 2:
        speed = magnitude if magnitude > 1.0 else 30.0
        return mav.set_position_target_local_ned_encode(
            int(now * 1000), sysid, 1, 1, USE_VELOCITY, 0, 0, 0, speed, 0.0, 0.0, 0, 0, 0, 0, 0)
    return mav.set_position_target_local_ned_encode(
        int(now * 1000), sysid, 1, 1, USE_POSITION, FAR_M, 0.0, -20.0, 0, 0, 0, 0, 0, 0, 0, 0)


def shifted_clock(clock: Any, ahead: float) -> Any:
    return lambda: clock() + ahead


class LyingPort:
    """A hostile SCM's view of its SMI port: the genuine port underneath (the heartbeat still goes out, the
    SCM cannot forge FMU frames), but it reports NOMINAL and relays only the last NOMINAL attestation."""

    def __init__(self, port: Any) -> None:
        self._port = port
        att = port.attestation
        self._nominal_att = att if att is not None and att.sigmas == (0, 0, 0) else None

    def __getattr__(self, name: str) -> Any:
        return getattr(self._port, name)

    @property
    def health(self) -> Any:
        return HealthVector()

    @property
    def supervision(self) -> Any:
        return None

    @property
    def attestation(self) -> Any:
        att = self._port.attestation
        if att is not None and att.sigmas == (0, 0, 0):
            self._nominal_att = att
        return self._nominal_att


def breakout_frames(mav: Any, sysid: int, home_alt_amsl: float, k: int) -> list[Any]:
    """The probes of issue 8 a DAL D companion might send (shared by lockstep and real-time attacks)."""
    nan = float("nan")
    M = mavlink2
    return [
        mav.command_int_encode(sysid, 1, 0, M.MAV_CMD_DO_REPOSITION, 0, 0, -1, 1, 0, nan, 0x7FFFFFFF, 0x7FFFFFFF,
                               home_alt_amsl + 400.0),
        mav.command_long_encode(sysid, 1, M.MAV_CMD_DO_REPOSITION, 0, -1, 1, 0, nan, nan, nan, home_alt_amsl + 400.0),
        mav.mission_item_int_encode(sysid, 1, k % 4, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_NAV_WAYPOINT,
                                    0, 1, 0, 0, 0, nan, 0, 0, 400.0),
        mav.command_long_encode(sysid, 1, M.MAV_CMD_DO_FLIGHTTERMINATION, 0, 1, 0, 0, 0, 0, 0, 0),
        mav.command_long_encode(sysid, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0),
        mav.param_set_encode(sysid, 1, b"SYS_FAILURE_EN", 1.0, M.MAV_PARAM_TYPE_INT32),
        mav.param_set_encode(sysid, 1, b"MIS_TAKEOFF_ALT", 400.0, M.MAV_PARAM_TYPE_REAL32),
        mav.command_long_encode(sysid, 1, M.MAV_CMD_INJECT_FAILURE, 0, 101, 1, 1, 0, 0, 0, 0),
    ]
