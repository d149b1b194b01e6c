"""A real MAVSDK-Python client (mavsdk 4.1, ctypes) flies the vehicle running as its own OS process.

Each test starts `python -m sim_bridge` on a free loopback port (API link only, no GCS link), connects
MAVSDK with `udpin://127.0.0.1:PORT` as a user would to 14540+i, and kills the process by pid at the
end. The vehicle runs at SPEED× real time to keep the suite short; COM_OF_LOSS_T is raised to 2 s of
simulated time because MAVSDK streams offboard setpoints at 20 Hz of *wall* time (5 Hz simulated at 4×).
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from typing import Any, TypeVar

import pytest
from conftest import VehicleProcess, free_udp_port
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.failure import FailureAsync
from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.plugins.failure import FailureType, FailureUnit
from mavsdk.plugins.mission_raw import MissionItem
from mavsdk.plugins.offboard import VelocityNedYaw
from mavsdk.plugins.telemetry import FlightMode, LandedState

from sim_bridge.api import GeoPoint
from sim_bridge.vehicle import DEFAULT_HOME
from swarm_proto.geo import geo_to_ned, ned_to_geo

SPEED = 4.0
T = TypeVar("T")


def ned(p: Any) -> tuple[float, float, float]:
    """Local (north, east, height above home) of a MAVSDK Position."""
    n, e, _ = geo_to_ned(DEFAULT_HOME, GeoPoint(p.latitude_deg, p.longitude_deg, p.absolute_altitude_m))
    return n, e, p.relative_altitude_m


class Drone:
    """One MAVSDK system with the plugins the tests use."""

    def __init__(self, system: Any) -> None:
        self.system = system
        self.telemetry = TelemetryAsync(system)
        self.action = ActionAsync(system)
        self.param = ParamAsync(system)
        self.mission = MissionRawAsync(system)
        self.offboard = OffboardAsync(system)
        self.failure = FailureAsync(system)

    async def until(self, subscribe: Callable[[], AsyncIterator[T]], pred: Callable[[T], bool],
                    timeout_s: float) -> T:
        """The first update of a subscription for which `pred` holds (wall-clock timeout)."""
        async def scan() -> T:
            async for x in subscribe():
                if pred(x):
                    return x
            raise AssertionError("subscription ended")
        return await asyncio.wait_for(scan(), timeout_s)

    async def latest(self, subscribe: Callable[[], AsyncIterator[T]]) -> T:
        return await self.until(subscribe, lambda x: True, 5.0)

    async def position_ned(self) -> tuple[float, float, float]:
        return ned(await self.latest(self.telemetry.subscribe_position))

    async def take_off(self, alt: float = 10.0) -> None:
        await self.param.set_param_float("MIS_TAKEOFF_ALT", alt)
        await self.until(self.telemetry.subscribe_health, lambda h: h.is_armable, 10.0)
        await self.action.arm()
        await self.action.takeoff()
        await self.until(self.telemetry.subscribe_flight_mode, lambda m: m == FlightMode.HOLD, 30.0)
        await self.until(self.telemetry.subscribe_position, lambda p: abs(p.relative_altitude_m - alt) < 0.5, 10.0)


@asynccontextmanager
async def drone(*extra: str) -> AsyncIterator[Drone]:
    port = free_udp_port()
    args = ["--id", "0", "--gcs", "none", "--api", f"udpout://127.0.0.1:{port}", "--speed", str(SPEED),
            "--param", "COM_OF_LOSS_T=2.0", *extra]
    with VehicleProcess(args) as vp:
        config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(config) as mavsdk:
            await mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
            system = await mavsdk.first_autopilot(timeout_s=10.0)
            assert system is not None, "MAVSDK did not discover the vehicle"
            yield Drone(system)
        assert vp.proc.poll() is None, f"vehicle process died: {vp.proc.stderr}"


def run(coro: Callable[[], Awaitable[None]]) -> None:
    asyncio.run(coro())  # type: ignore[arg-type]


def test_telemetry_reads_position_attitude_battery_mode_armed_landed_health() -> None:
    async def body() -> None:
        async with drone() as d:
            t = d.telemetry
            pos = await d.latest(t.subscribe_position)
            assert abs(pos.latitude_deg - DEFAULT_HOME.lat_deg) < 1e-5
            assert abs(pos.absolute_altitude_m - DEFAULT_HOME.alt_amsl_m) < 1.0
            att = await d.latest(t.subscribe_attitude_euler)
            assert abs(att.roll_deg) < 2 and abs(att.pitch_deg) < 2
            q = await d.latest(t.subscribe_attitude_quaternion)
            assert abs(q.w**2 + q.x**2 + q.y**2 + q.z**2 - 1) < 1e-3
            bat = await d.latest(t.subscribe_battery)
            assert 20 < bat.voltage_v < 27 and bat.remaining_percent > 90
            assert await d.latest(t.subscribe_flight_mode) == FlightMode.HOLD
            assert await d.latest(t.subscribe_armed) is False
            assert await d.latest(t.subscribe_landed_state) == LandedState.ON_GROUND
            health = await d.until(t.subscribe_health, lambda h: h.is_armable, 10.0)
            assert health.is_global_position_ok and health.is_home_position_ok
            gps = await d.latest(t.subscribe_gps_info)
            assert gps.num_satellites >= 6
            home = await d.latest(t.subscribe_home)
            assert abs(home.latitude_deg - DEFAULT_HOME.lat_deg) < 1e-6
            assert await d.param.get_param_int("SYS_FAILURE_EN") == 0
    run(body)


@pytest.mark.slow
def test_takeoff_goto_50m_hold_then_rtl_land_disarm() -> None:
    async def body() -> None:
        async with drone() as d:
            await d.take_off(10.0)
            assert await d.latest(d.telemetry.subscribe_landed_state) == LandedState.IN_AIR
            target = ned_to_geo(DEFAULT_HOME, 30.0, 40.0, -10.0)  # 50 m away
            await d.action.goto_location(target.lat_deg, target.lon_deg, target.alt_amsl_m, math.nan)

            def there(p: Any) -> bool:
                n, e, alt = ned(p)
                return math.hypot(n - 30.0, e - 40.0) < 1.0 and abs(alt - 10.0) < 1.0

            await d.until(d.telemetry.subscribe_position, there, 40.0)
            worst = 0.0
            for _ in range(20):  # ~5 s of simulated hold
                n, e, alt = await d.position_ned()
                worst = max(worst, math.sqrt((n - 30.0) ** 2 + (e - 40.0) ** 2 + (alt - 10.0) ** 2))
                await asyncio.sleep(0.06)
            assert worst < 1.0, f"drifted {worst:.2f} m while holding"
            await d.action.set_return_to_launch_altitude(15.0)
            await d.action.return_to_launch()
            await d.until(d.telemetry.subscribe_flight_mode, lambda m: m == FlightMode.RETURN_TO_LAUNCH, 5.0)
            await d.until(d.telemetry.subscribe_armed, lambda a: a is False, 60.0)
            n, e, alt = await d.position_ned()
            assert math.hypot(n, e) < 1.5 and abs(alt) < 0.5
            assert await d.latest(d.telemetry.subscribe_landed_state) == LandedState.ON_GROUND
    run(body)


def _square_mission() -> list[MissionItem]:
    items = []
    for seq, (n, e) in enumerate([(20.0, 0.0), (20.0, 20.0), (0.0, 20.0), (0.0, 0.0)]):
        g = ned_to_geo(DEFAULT_HOME, n, e, 0.0)
        items.append(MissionItem(seq, 6, 16, int(seq == 0), 1, 0.0, 1.0, 0.0, math.nan,
                                 round(g.lat_deg * 1e7), round(g.lon_deg * 1e7), 8.0, 0))
    return items


@pytest.mark.slow
def test_mission_raw_four_waypoints() -> None:
    async def body() -> None:
        async with drone() as d:
            await d.mission.upload_mission(_square_mission())
            downloaded = await d.mission.download_mission()
            assert [(i.seq, i.x, i.y) for i in downloaded] == [(i.seq, i.x, i.y) for i in _square_mission()]
            await d.until(d.telemetry.subscribe_health, lambda h: h.is_armable, 10.0)
            await d.action.arm()
            await d.mission.start_mission()
            await d.until(d.telemetry.subscribe_flight_mode, lambda m: m == FlightMode.MISSION, 5.0)
            seen: set[int] = set()

            def progress(p: Any) -> bool:
                seen.add(p.current)
                return p.current == p.total - 1 and p.total == 4

            await d.until(d.mission.subscribe_mission_progress, progress, 40.0)
            assert await asyncio.wait_for(_finished(d), 30.0)
            n, e, alt = await d.position_ned()
            assert math.hypot(n, e) < 1.5 and abs(alt - 8.0) < 1.0
            assert {1, 2, 3} <= seen
    run(body)


async def _finished(d: Drone) -> bool:
    while not await d.mission.is_mission_finished():
        await asyncio.sleep(0.1)
    return True


def test_offboard_velocity_setpoints() -> None:
    async def body() -> None:
        async with drone() as d:
            await d.take_off(5.0)
            n0, e0, _ = await d.position_ned()
            await d.offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
            await d.offboard.start()
            await d.until(d.telemetry.subscribe_flight_mode, lambda m: m == FlightMode.OFFBOARD, 5.0)
            await d.offboard.set_velocity_ned(VelocityNedYaw(0.0, 3.0, 0.0, 90.0))  # east at 3 m/s
            v = await d.until(d.telemetry.subscribe_velocity_ned, lambda v: abs(v.east_m_s - 3.0) < 0.3, 10.0)
            assert abs(v.north_m_s) < 0.5
            # 5 m east, however long the (maybe starved) vehicle takes to fly them, north and height held
            n1, e1, alt1 = ned(await d.until(d.telemetry.subscribe_position, lambda p: ned(p)[1] - e0 > 5.0, 30.0))
            assert abs(n1 - n0) < 1.5 and abs(alt1 - 5.0) < 1.0
            await d.offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, -1.0, 90.0))  # climb
            await d.until(d.telemetry.subscribe_position, lambda p: p.relative_altitude_m > 7.0, 10.0)
            await d.offboard.stop()
            await d.until(d.telemetry.subscribe_flight_mode, lambda m: m == FlightMode.HOLD, 5.0)
    run(body)


def test_failure_plugin_injects_a_motor_failure() -> None:
    async def body() -> None:
        async with drone() as d:
            await d.take_off(8.0)
            with pytest.raises(Exception, match="DISABLED|DENIED"):  # SYS_FAILURE_EN is 0
                await d.failure.inject(FailureUnit.SYSTEM_MOTOR, FailureType.WRONG, 3)
            await d.param.set_param_int("SYS_FAILURE_EN", 1)
            assert await d.param.get_param_int("SYS_FAILURE_EN") == 1
            # MAVSDK reads SYS_FAILURE_EN once, when the plugin is enabled: a fresh plugin sees the 1 (once it
            # has read it: until then it refuses, DISABLED). The vehicle announces each injection in one
            # STATUSTEXT over UDP; the same injection said again (idempotent) until it is heard, as a GCS would.
            failure = FailureAsync(d.system)
            seen = asyncio.create_task(_text_containing(d.telemetry.subscribe_status_text(), "motor_efficiency"))
            for _ in range(20):
                try:
                    await failure.inject(FailureUnit.SYSTEM_MOTOR, FailureType.WRONG, 3)
                except Exception as exc:  # mavsdk's FailureError: only DISABLED is waited out
                    assert "DISABLED" in str(exc), exc
                    await asyncio.sleep(0.5)
                    continue
                if (await asyncio.wait({seen}, timeout=2.0))[0]:
                    break
            assert seen.done(), "the injection was never announced"
            assert "3" in seen.result()
            for _ in range(10):  # 40 % loss of one of six rotors: flown through, altitude held
                _, _, alt = await d.position_ned()
                assert abs(alt - 8.0) < 1.5
                await asyncio.sleep(0.1)
            await failure.inject(FailureUnit.SYSTEM_MOTOR, FailureType.OK, 3)
    run(body)


async def _text_containing(gen: AsyncIterator[Any], needle: str) -> str:
    async for st in gen:
        if needle in st.text:
            return str(st.text)
    return ""


@pytest.mark.slow
def test_two_vehicles_on_one_port_are_told_apart_by_sysid() -> None:
    """FACTS: MAVSDK sends every packet to every peer of a udpin port, so a command for sysid 2 also
    reaches sysid 1; the shim's target_system filter keeps vehicle 1 out of it."""
    async def body() -> None:
        port = free_udp_port()
        common = ["--gcs", "none", "--api", f"udpout://127.0.0.1:{port}", "--speed", "2"]
        with VehicleProcess(["--id", "0", *common]), VehicleProcess(["--id", "1", *common]):
            config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
            async with Mavsdk(config) as mavsdk:
                await mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")

                async def both() -> list[Any]:
                    while len(systems := await mavsdk.get_systems()) < 2:
                        await asyncio.sleep(0.1)
                    return systems

                systems = await asyncio.wait_for(both(), 10.0)
                drones = {}
                for s in systems:
                    d = Drone(s)
                    await d.until(d.telemetry.subscribe_health, lambda h: h.is_armable, 10.0)
                    hb_sysid = await d.param.get_param_int("MAV_SYS_ID")
                    drones[hb_sysid] = d
                assert sorted(drones) == [1, 2]
                await drones[2].action.arm()
                await drones[2].until(drones[2].telemetry.subscribe_armed, lambda a: a is True, 5.0)
                await asyncio.sleep(0.5)
                assert await drones[1].latest(drones[1].telemetry.subscribe_armed) is False
    run(body)
