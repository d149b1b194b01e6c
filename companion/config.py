"""Configuration of one Swarm Coordination Module (all agents of a run share everything but `agent_id`).

`SwarmConfig.from_scenario(scenario)` reads a `swarm_sitl.scenario.Scenario` (duck-typed: only its
attributes are used, so this module does not import the launcher). Planner parameters from the
scenario's `[params.planner]` table override the defaults by name (W_D, LAMBDA_DEG, W_WORK,
AGENT_TIMEOUT_S, RATE_HZ, STATE_RATE_HZ, RTB_BASE_ALT_M, RTB_STEP_M, RELAY_HOP_M, BAT_CRIT_THR,
BAT_EMERGEN_THR, CONTINGENCY_WAIT_S, START_S, ROSTER_GRACE_S). BAT_CRIT_THR, as PX4 names the level at which
it returns, is both the FSM's return threshold and the bids' reserve.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

from companion.auction import AuctionParams
from companion.fsm import FsmParams
from companion.mission import MissionSpec, Point, Target
from companion.odcas import OdcasParams

# The FMU's C_fence breach margin below the ceiling (fmu_gateway.params.FmuParams.FMU_GF_MARGIN, which the
# companion does not import: a scenario's [params.fmu] value is read instead when it sets one), and the
# altitude-hold clearance kept under it by the highest corridor.
FMU_GF_MARGIN_M = 5.0
CORRIDOR_CLEARANCE_M = 3.0


@dataclass(frozen=True)
class SwarmConfig:
    agents: tuple[int, ...]  # every agent of the swarm, 0-based (A = 0)
    mission: MissionSpec
    origin: tuple[float, float, float] = (47.397742, 8.545594, 488.0)  # lat, lon, alt AMSL of the swarm frame
    homes: dict[int, Point] = field(default_factory=dict)  # swarm-frame homes (fallback if no HOME_POSITION)
    targets: tuple[Target, ...] = ()  # simulated ground truth the camera model looks for
    auction: AuctionParams = field(default_factory=AuctionParams)
    fsm: FsmParams = field(default_factory=FsmParams)
    odcas: OdcasParams = field(default_factory=OdcasParams)  # reactive / strategic avoidance layers ([odcas])
    # An operator's re-taskings ([[retasks]]): (agent, from t_s, north, east, altitude above home), by time.
    retasks: tuple[tuple[int, float, float, float, float], ...] = ()
    rate_hz: float = 50.0  # step() rate the driver should keep (the market re-sends on this tick)
    state_rate_hz: float = 10.0  # SWARM_AGENT_STATE (mesh heartbeat)
    setpoint_rate_hz: float = 20.0  # SET_POSITION_TARGET_LOCAL_NED stream (PX4 needs >= 2 Hz, we send 20)
    coverage_period_s: float = 1.0  # full re-broadcast of the coverage view (loss repair)
    camera_hz: float = 5.0  # detection frames per second
    detect_p_max: float = 0.9
    agent_timeout_s: float = 1.5  # mesh heartbeat timeout: agent removed from the roster
    start_s: float = 0.0  # simulated time the mission starts (IDLE -> PREFLIGHT)
    roster_grace_s: float = 2.0  # first auction when every agent was heard, or this long after start
    mark_radius_m: float | None = None  # how close to a cell centre counts as imaged (None = cell/2)
    autopilot_sysid: int | None = None  # None = agent_id + 1 (PX4 SITL instance convention)
    autopilot_compid: int = 1
    mesh_compid: int = 191  # onboard computer

    def ap_sysid(self, agent_id: int) -> int:
        return self.autopilot_sysid if self.autopilot_sysid is not None else agent_id + 1

    @staticmethod
    def mesh_sysid(agent_id: int) -> int:
        return agent_id + 1

    @classmethod
    def from_scenario(cls, sc: Any, **overrides: Any) -> SwarmConfig:
        planner = dict(getattr(sc.params, "planner", {}) or {})
        p = {k.upper(): float(v) for k, v in planner.items()}
        mission = MissionSpec(
            polygon=tuple((float(a), float(b)) for a, b in sc.area.polygon),
            sectors=int(sc.sector_count),
            altitude_m=float(sc.camera.altitude_m),
            footprint_m=float(sc.camera.footprint_m),
            cell_m=float(sc.area.cell_m) if sc.area.cell_m else None,
            speed_ms=float(sc.camera.speed_ms),
            relay_hop_m=p.get("RELAY_HOP_M", 0.4 * float(sc.mesh.range_m)),
        )
        n = int(sc.agents.count)
        # Corridors start one step above the search altitude, so no transit crosses a sweeping agent.
        base = p.get("RTB_BASE_ALT_M", float(sc.camera.altitude_m) + 5.0)
        step = p.get("RTB_STEP_M", 5.0)
        fence = getattr(getattr(sc, "geofence", None), "alt_max_m", None)
        if fence is not None and n > 1 and "RTB_STEP_M" not in p:
            # Keep every corridor under the geofence ceiling by the FMU's breach margin (its C_fence row
            # sends a vehicle within FMU_GF_MARGIN of the ceiling home) plus CORRIDOR_CLEARANCE_M of
            # altitude hold; the step shrinks for big swarms, but never below 2 m of vertical separation.
            fmu = dict(getattr(sc.params, "fmu", {}) or {})
            top = float(fence) - float(fmu.get("FMU_GF_MARGIN", FMU_GF_MARGIN_M)) - CORRIDOR_CLEARANCE_M
            step = max(2.0, min(step, (top - base) / (n - 1)))
        od = getattr(sc, "odcas", None)
        if od is not None and getattr(od, "one_corridor", False):
            step = 0.0  # [odcas] one_corridor: every agent transits and returns at one altitude (no corridors)
        fsm = FsmParams(
            search_alt_m=float(sc.camera.altitude_m),
            rtb_base_alt_m=base,
            rtb_step_m=step,
            bat_crit_thr=p.get("BAT_CRIT_THR", FsmParams.bat_crit_thr),
            bat_emergen_thr=p.get("BAT_EMERGEN_THR", FsmParams.bat_emergen_thr),
            contingency_wait_s=p.get("CONTINGENCY_WAIT_S", FsmParams.contingency_wait_s),
        )
        auction = AuctionParams(
            w_d=p.get("W_D", 1.0), lambda_deg=p.get("LAMBDA_DEG", AuctionParams.lambda_deg), w_work=p.get("W_WORK", 1.0)
        )
        targets = tuple(Target(i, float(n), float(e)) for i, (n, e) in enumerate(sc.target_positions()))
        odcas = OdcasParams(reactive=bool(od.reactive), strategic=bool(od.strategic)) if od is not None else OdcasParams()
        cfg = cls(
            agents=tuple(range(int(sc.agents.count))),
            mission=mission,
            origin=(float(sc.origin.lat), float(sc.origin.lon), float(sc.origin.alt)),
            homes={i: (float(h[0]), float(h[1])) for i, h in enumerate(sc.homes())},
            targets=targets,
            auction=auction,
            fsm=fsm,
            odcas=odcas,
            retasks=tuple((r.agent, r.t_s, r.to[0], r.to[1], r.alt_m) for r in getattr(sc, "retasks", ())),
            rate_hz=p.get("RATE_HZ", 50.0),
            state_rate_hz=p.get("STATE_RATE_HZ", 10.0),
            agent_timeout_s=p.get("AGENT_TIMEOUT_S", 1.5),
            start_s=p.get("START_S", 0.0),
            roster_grace_s=p.get("ROSTER_GRACE_S", 2.0),
        )
        return replace(cfg, **overrides) if overrides else cfg
