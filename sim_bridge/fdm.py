"""JSBSim rigid body of the hexa10 airframe, driven by six rotor forces and one yaw moment.

JSBSim does the 6-DOF integration, gravity, ground contact, drag and wind; the rotors live in Python
(sim_bridge.models). This wrapper keeps the hot path cheap: property nodes are looked up once and
their bound get/set methods are kept, because a name lookup per access costs more than the physics
(FACTS.md: ~270k run()/s bare, ~120k/s with 20 reads + 6 writes through cached nodes).

Local frame: NED metres about `home` (flat earth, swarm_proto.geo); d = 0 when the vehicle rests on
its skids at home, so "altitude above home" is -d as PX4 reports it.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from pathlib import Path

import jsbsim

from swarm_proto import geo
from swarm_proto.errors import SwarmError
from swarm_proto.geo import GeoPoint

AIRCRAFT = "hexa10"
ROOT_DIR = Path(__file__).resolve().parent  # holds aircraft/hexa10/hexa10.xml

FT = 0.3048  # m per ft
LBF = 4.4482216152605  # N per lbf
N_TO_LBF = 1.0 / LBF
NM_TO_LBFFT = 1.0 / (LBF * FT)
RAD2DEG = 180.0 / math.pi

# Height of the CG above the ground when resting on the skids (measured: 0.2951 m with 4 x 5000 N/m).
REST_HEIGHT_M = 0.2951
# Mass and inertia as in hexa10.xml; the controller and tests use the same numbers.
MASS_KG = 10.0
IXX = 0.25
IYY = 0.25
IZZ = 0.45
ARM_M = 0.5
N_ROTORS = 6
# Rotor angle from the nose, clockwise seen from above (i = 0..5 for motors 1..6).
ROTOR_ANGLES_RAD = tuple(math.radians(30.0 + 60.0 * i) for i in range(N_ROTORS))


class FdmError(SwarmError, RuntimeError):
    """The JSBSim model could not be loaded or initialised."""


def _quiet_jsbsim() -> None:
    # JSBSim prints a banner and model notes on stdout; the logger is thread-local, so set it in the
    # thread that creates the FDM (the realtime launcher may build vehicles in worker threads).
    logger = jsbsim.DefaultLogger()
    logger.set_min_level(jsbsim.LogLevel.FATAL)
    jsbsim.set_logger(logger)


class HexaFdm:
    """One JSBSim instance of hexa10 with cached property accessors."""

    def __init__(self, home: GeoPoint, dt: float = 1.0 / 250.0, root_dir: Path | None = None) -> None:
        _quiet_jsbsim()
        root = root_dir or ROOT_DIR
        self.exec = jsbsim.FGFDMExec(os.fspath(root))
        self.exec.set_debug_level(0)
        if not self.exec.load_model(AIRCRAFT):
            raise FdmError(f"JSBSim could not load aircraft {AIRCRAFT!r} from {root}/aircraft")
        self.exec.set_dt(dt)
        self.dt = dt
        self.home = home
        self._lat0 = math.radians(home.lat_deg)
        self._lon0 = math.radians(home.lon_deg)
        self._m_per_rad_lat, self._m_per_rad_lon = geo.metres_per_radian(home.lat_deg)
        ex = self.exec
        ex["ic/lat-geod-deg"] = home.lat_deg
        ex["ic/long-gc-deg"] = home.lon_deg
        ex["ic/terrain-elevation-ft"] = home.alt_amsl_m / FT
        ex["ic/h-agl-ft"] = (REST_HEIGHT_M + 0.002) / FT
        ex["ic/psi-true-deg"] = 0.0
        if not ex.run_ic():
            raise FdmError("JSBSim run_ic() failed for hexa10")
        pm = ex.get_property_manager()

        def node(name: str) -> jsbsim.FGPropertyNode:
            n = pm.get_node(name)
            if n is None:
                raise FdmError(f"JSBSim property {name!r} missing in {AIRCRAFT}")
            return n

        self._set_force: list[Callable[[float], object]] = [
            node(f"external_reactions/rotor{i + 1}/magnitude").set_double_value for i in range(N_ROTORS)
        ]
        (self._f1, self._f2, self._f3, self._f4, self._f5, self._f6) = self._set_force
        self._set_yaw = node("external_reactions/yaw/magnitude-lbsft").set_double_value
        g = "get_double_value"
        self._lat = getattr(node("position/lat-geod-rad"), g)
        self._lon = getattr(node("position/long-gc-rad"), g)
        self._hagl = getattr(node("position/h-agl-ft"), g)
        self._vn = getattr(node("velocities/v-north-fps"), g)
        self._ve = getattr(node("velocities/v-east-fps"), g)
        self._vd = getattr(node("velocities/v-down-fps"), g)
        self._phi = getattr(node("attitude/phi-rad"), g)
        self._theta = getattr(node("attitude/theta-rad"), g)
        self._psi = getattr(node("attitude/psi-rad"), g)
        self._p = getattr(node("velocities/p-rad_sec"), g)
        self._q = getattr(node("velocities/q-rad_sec"), g)
        self._r = getattr(node("velocities/r-rad_sec"), g)
        self._wow = getattr(node("gear/wow"), g)
        self._ax = getattr(node("accelerations/a-pilot-x-ft_sec2"), g)
        self._ay = getattr(node("accelerations/a-pilot-y-ft_sec2"), g)
        self._az = getattr(node("accelerations/a-pilot-z-ft_sec2"), g)
        self._wind_n = node("atmosphere/wind-north-fps").set_double_value
        self._wind_e = node("atmosphere/wind-east-fps").set_double_value
        self._wind_d = node("atmosphere/wind-down-fps").set_double_value
        self._run = ex.run
        # State after the last step (plain floats: the controller reads these every step).
        self.n = self.e = self.d = 0.0
        self.vn = self.ve = self.vd = 0.0
        self.phi = self.theta = self.psi = 0.0
        self.p = self.q = self.r = 0.0
        self.ok = True
        self.read()

    def step(self, t1: float, t2: float, t3: float, t4: float, t5: float, t6: float, yaw_nm: float) -> bool:
        """Apply rotor thrusts (N) and yaw torque (N*m), advance one dt, read the state back.

        Returns False once JSBSim produced a non-finite state (a tumbling body on the ground does this);
        the caller must treat that as a crash and stop stepping.
        """
        k = N_TO_LBF
        self._f1(t1 * k)
        self._f2(t2 * k)
        self._f3(t3 * k)
        self._f4(t4 * k)
        self._f5(t5 * k)
        self._f6(t6 * k)
        self._set_yaw(yaw_nm * NM_TO_LBFFT)
        self._run()
        return self.read()

    def read(self) -> bool:
        phi = self._phi()
        if phi != phi:  # NaN: the integration blew up
            self.ok = False
            return False
        self.phi = phi
        self.theta = self._theta()
        self.psi = self._psi()
        self.p = self._p()
        self.q = self._q()
        self.r = self._r()
        self.n = (self._lat() - self._lat0) * self._m_per_rad_lat
        self.e = (self._lon() - self._lon0) * self._m_per_rad_lon
        self.d = REST_HEIGHT_M - self._hagl() * FT
        self.vn = self._vn() * FT
        self.ve = self._ve() * FT
        self.vd = self._vd() * FT
        return True

    def reset_airborne(self, alt_rel_m: float, psi_rad: float = 0.0) -> None:
        """Re-initialise JSBSim `alt_rel_m` above home, at rest, level, heading `psi_rad` (a warm start:
        where a take-off ends, without flying it). Rotor forces keep their last values (zero before the
        first step)."""
        if not (math.isfinite(alt_rel_m) and 0.5 <= alt_rel_m <= 500.0 and math.isfinite(psi_rad)):
            raise ValueError(f"warm start needs 0.5..500 m above home and a finite heading, got {alt_rel_m}, {psi_rad}")
        ex = self.exec
        ex["ic/h-agl-ft"] = (REST_HEIGHT_M + alt_rel_m) / FT
        ex["ic/psi-true-deg"] = math.degrees(psi_rad)
        for name in ("ic/vn-fps", "ic/ve-fps", "ic/vd-fps", "ic/p-rad_sec", "ic/q-rad_sec", "ic/r-rad_sec",
                     "ic/phi-deg", "ic/theta-deg"):
            ex[name] = 0.0
        if not ex.run_ic():
            raise FdmError("JSBSim run_ic() failed for hexa10 (warm start)")
        self.ok = True
        self.read()

    # --- slow-path accessors (not every step) ---
    def weight_on_wheels(self) -> bool:
        return self._wow() > 0.5

    def specific_force_body(self) -> tuple[float, float, float]:
        """Accelerometer reading (m/s^2, body frame) at the CG: what an IMU would measure."""
        return (self._ax() * FT, self._ay() * FT, self._az() * FT)

    def set_wind_ned(self, north_ms: float, east_ms: float, down_ms: float = 0.0) -> None:
        self._wind_n(north_ms / FT)
        self._wind_e(east_ms / FT)
        self._wind_d(down_ms / FT)

    def sim_time(self) -> float:
        return float(self.exec.get_sim_time())
