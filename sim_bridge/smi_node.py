"""The vehicle's side of the SMI: publishes atomic signals, obeys the FMU's supervisory commands.

`SmiNode(vehicle, bus, auth, agent_id).step(now)` is called after every physics step. It

- publishes from `vehicle.state` at the DBC cycle times: MOTOR_RPM and FCS_RATES (gyro, rate
  setpoints, ground contact; same SampleTime) every 4 ms (the FMU's own rate: the RPM mismatch and the
  rotor-torque residual are the fastest faults to diverge, tau_max ≈ 93 ms), BATTERY and FCS_STATUS every
  20 ms (FCS_STATUS also at once when mode, allocation or speed cap change, so the FMU sees an
  enforcement take effect one step after commanding it), GNSS and LINK every 100 ms (the receiver's
  and radio's native rates);
- applies authenticated FMU_SUPERVISORY frames: ENFORCE_SAFE_ENVELOPE → set_velocity_limit(v_safe),
  DEGRADED_ALLOCATION → set_allocation(HEX_TO_QUAD, failed motor), FcBackup → switch_flight_computer()
  (before the mode, which the standby then flies), EscCut → cut_motor_power(i), LAND → land(),
  RTB → return_to_launch(alt), HOLD → AUTO_LOITER; and re-applies them if anything else (a GCS,
  the SCM through a path that bypasses the gateway) moves the vehicle out of the enforced mode;
- lands the vehicle by itself when the FMU heartbeat has been silent for FMU_HB_TIMEOUT (armed by
  the first FMU heartbeat: a vehicle on a bench without an FMU is not "lost").

Only authentic frames count: forged, replayed or tampered ones are refused by the SecOC layer.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import Any

from sim_bridge.api import Allocation, CommandRefused, FlightMode, VehicleAPI
from sitl_core.secoc import SmiAuth
from sitl_core.smi_bus import SmiBus
from sitl_core.smi_endpoint import SmiEndpoint
from swarm_proto import smi
from swarm_proto.errors import SmiConfigError
from swarm_proto.smi import FCS_RATES
from swarm_proto.smi import NAV as NAV_FRAME
from swarm_proto.smi import ModeCmd as Action  # the DBC's ModeCmd (supervision.Action's mode subset)

EventSink = Callable[[dict[str, Any]], None]
REASSERT_PERIOD_S = 0.25
FMU_HB_TIMEOUT = 0.5  # s, the default FMU-silence failsafe (the scenario's FMU parameter of that name)
# Modes compatible with each enforced flight-mode action (an RTL ends in a landing, for instance).
COMPATIBLE = {
    Action.LAND: (FlightMode.AUTO_LAND,),
    Action.RTB: (FlightMode.AUTO_RTL, FlightMode.AUTO_LAND),
    Action.HOLD: (FlightMode.AUTO_LOITER, FlightMode.AUTO_RTL, FlightMode.AUTO_LAND),
}


class _Cycle:
    __slots__ = ("cycle", "next_t")

    def __init__(self, cycle: float) -> None:
        self.cycle = cycle
        self.next_t = -math.inf

    def due(self, now: float) -> bool:
        if now + 1e-9 < self.next_t:
            return False
        self.next_t = self.next_t + self.cycle if now - self.next_t < self.cycle else now + self.cycle
        return True


class SmiNode:
    """SMI node of the flight-critical core (FCS, BMS, GNSS, COM) of one vehicle."""

    def __init__(
        self,
        vehicle: VehicleAPI,
        bus: SmiBus,
        auth: SmiAuth,
        agent_id: int,
        fmu_hb_timeout: float = FMU_HB_TIMEOUT,
        *,
        on_event: EventSink | None = None,
    ) -> None:
        self.vehicle = vehicle
        self.agent_id = agent_id
        if not (math.isfinite(fmu_hb_timeout) and fmu_hb_timeout > 0.0):
            raise SmiConfigError(f"FMU_HB_TIMEOUT {fmu_hb_timeout}: expected a positive number of seconds")
        self.fmu_hb_timeout = fmu_hb_timeout
        self.ep = SmiEndpoint(bus, auth, accept={smi.FMU_SUPERVISORY, smi.FMU_HEARTBEAT, smi.FMU_HEALTH})
        # The FMU's last authentic health vector (sigma_nav, sigma_prop, sigma_comm as 0/1/2), for the
        # autopilot's SYS_STATUS health bits: how a GCS sees the monitor's verdict.
        self.fmu_health: tuple[int, int, int] | None = None
        self.on_event = on_event
        codec = self.ep.codec
        self._cycles = {n: _Cycle(codec.layout(n).cycle_s)
                        for n in (smi.MOTOR_RPM, FCS_RATES, smi.BATTERY, smi.GNSS, smi.GNSS_CHANNELS, NAV_FRAME, smi.LINK,
                                  smi.FCS_STATUS)}
        self._mode_ids = codec.choices(smi.FCS_STATUS, "Mode")
        self.supervision: dict[str, float] | None = None  # last authentic FMU_SUPERVISORY
        self.fmu_hb_t: float | None = None
        self.fmu_lost = False
        self.refused: list[str] = []
        self.applied: list[tuple[float, str]] = []
        self._last_fcs: tuple[Any, ...] | None = None
        self._last_reassert = -math.inf
        self._link_hb_age: float | None = None
        # Cheap per-step views of sim_bridge.vehicle.Vehicle (optional: any VehicleAPI works through `state`).
        self._telemetry: Callable[[], tuple[list[float], list[float], list[float], float]] | None = getattr(
            vehicle, "motor_telemetry", None)
        self._fcs_report: Callable[[], tuple[Any, ...]] | None = getattr(vehicle, "fcs_report", None)
        # Both GNSS receivers and the NAV's verdict (sim_bridge.vehicle.Vehicle.gnss_channels); a vehicle
        # with one receiver has none and sends no GNSS_CHANNELS frame.
        self._channels: Callable[[], tuple[float, ...]] | None = getattr(vehicle, "gnss_channels", None)
        self._rates: Callable[[], tuple[tuple[float, float, float], tuple[float, float, float], bool]] | None = getattr(
            vehicle, "rate_telemetry", None)
        # The cycles checked after the 4 ms frames, and the earliest time one of them is due next.
        self._slow = [self._cycles[n] for n in (smi.BATTERY, smi.GNSS, smi.GNSS_CHANNELS, NAV_FRAME, smi.LINK,
                                                smi.FCS_STATUS) if n != smi.GNSS_CHANNELS or self._channels is not None]
        self._slow_next = -math.inf
        self._rpm_due = self._cycles[smi.MOTOR_RPM].due  # the two 4 ms frames, checked every step
        self._rates_due = self._cycles[FCS_RATES].due

    def set_link_heartbeat_age(self, age_s: float | None) -> None:
        """Age of the last heartbeat heard over the radio (None = not known); sent in LINK.HbAgeMs."""
        self._link_hb_age = age_s

    # ------------------------------------------------------------------------ step
    def step(self, now: float) -> None:
        for name, values in self.ep.poll(now):
            if name == smi.FMU_HEARTBEAT:
                self.fmu_hb_t = now
            elif name == smi.FMU_HEALTH:
                self.fmu_health = (int(values["SigmaNav"]), int(values["SigmaProp"]), int(values["SigmaComm"]))
            elif name == smi.FMU_SUPERVISORY:
                self.fmu_hb_t = now  # a supervisory frame is as good a sign of life
                if self.supervision is None or values != self.supervision:
                    self.supervision = values
                    self._apply(now, values, reassert=False)
        if self.supervision is not None and now - self._last_reassert >= REASSERT_PERIOD_S:
            self._apply(now, self.supervision, reassert=True)
        if self.fmu_hb_t is not None and not self.fmu_lost:
            self._fmu_watchdog(now)
        self._publish(now)

    # ------------------------------------------------------------------ supervision
    def _apply(self, now: float, v: dict[str, float], reassert: bool) -> None:
        """Bring the vehicle in line with the supervisory state; only act where it differs."""
        self._last_reassert = now
        veh, st = self.vehicle, self.vehicle.state
        if v["EnvelopeActive"] and (st.velocity_limit is None or st.velocity_limit > v["VSafe"] + 1e-3):
            self._do(now, "ENFORCE_SAFE_ENVELOPE", lambda: veh.set_velocity_limit(v["VSafe"]))
        mask = int(v["MotorMask"])
        if v["AllocActive"] and mask and st.allocation is not Allocation.HEX_TO_QUAD:
            failed = next(i + 1 for i in range(6) if mask & (1 << i))
            self._do(now, "DEGRADED_ALLOCATION", lambda: veh.set_allocation(Allocation.HEX_TO_QUAD, failed))
        if v.get("FcBackup") and getattr(veh, "fc_channel", 1) == 0:  # first: the modes below go to the standby
            switch: Callable[[], None] = veh.switch_flight_computer  # type: ignore[attr-defined]
            self._do(now, "SWITCH_FC", switch)
        cut = int(v.get("EscCut", 0)) & ~int(getattr(veh, "esc_cut", 0))
        if cut:
            cut_power: Callable[[int], None] = veh.cut_motor_power  # type: ignore[attr-defined]
            for m in (i + 1 for i in range(6) if cut & (1 << i)):
                self._do(now, f"CUT_ESC {m}", functools.partial(cut_power, m))
        mode = Action(int(v["ModeCmd"])) if int(v["ModeCmd"]) in Action._value2member_map_ else Action.NONE
        if mode in COMPATIBLE and st.mode not in COMPATIBLE[mode] and st.armed and not st.landed:
            if mode is Action.LAND:
                self._do(now, "LAND", veh.land)
            elif mode is Action.RTB:
                alt = v["RtbAlt"] or None
                self._do(now, "RTB", lambda: veh.return_to_launch(alt))
            else:
                self._do(now, "HOLD", lambda: veh.set_mode(FlightMode.AUTO_LOITER))

    def _do(self, now: float, what: str, call: Callable[[], None]) -> None:
        try:
            call()
        except (CommandRefused, ValueError) as exc:
            self.refused.append(f"{what}: {exc}")
            self._emit(now, "command_refused", action=what, reason=str(exc))
            return
        self.applied.append((now, what))
        self._emit(now, "supervisory_applied", action=what)

    def _fmu_watchdog(self, now: float) -> None:
        if self.fmu_hb_t is None or self.fmu_lost:
            return
        if now - self.fmu_hb_t > self.fmu_hb_timeout:
            self.fmu_lost = True
            st = self.vehicle.state
            self._emit(now, "fmu_lost", silent_s=round(now - self.fmu_hb_t, 3))
            if st.armed and not st.landed and st.mode is not FlightMode.AUTO_LAND:
                self._do(now, "LAND (FMU silent)", self.vehicle.land)
        # A returning FMU is followed again through its supervisory frames; the landing stands.

    # ---------------------------------------------------------------------- publish
    def _publish(self, now: float) -> None:
        send, due = self.ep.send, self._cycles
        rpm_due = self._rpm_due(now)
        rates_due = self._rates_due(now)
        if rpm_due or rates_due:
            sample = int(round(now * 10_000)) % 65536  # both frames' SampleTime: the FMU pairs them
        if rpm_due:
            if self._telemetry is not None:  # layout order: RpmCmd1..6, RpmMeas1..6, SampleTime, VBus
                cmd, meas, _, vbus = self._telemetry()
                self.ep.send_seq(smi.MOTOR_RPM, [*cmd, *meas, sample, vbus], now)
            else:
                st = self.vehicle.state
                m = st.motors
                self.ep.send_seq(smi.MOTOR_RPM, [*m.rpm_cmd, *m.rpm_meas, sample, st.battery.voltage_v], now)
        if rates_due:  # same SampleTime as the MOTOR_RPM of this step: the FMU pairs them
            if self._rates is not None:
                gyro, rate_sp, contact = self._rates()
            else:
                st = self.vehicle.state
                gyro, rate_sp, contact = st.gyro_meas, st.gyro_meas, st.landed  # no setpoints: none diverge
            self.ep.send_seq(FCS_RATES, [*gyro, *rate_sp, sample, int(contact)], now)
        if now + 1e-9 < self._slow_next:  # no 20/100 ms frame due (none of their due() would say so)
            bat = gnss = chans = nav = link = fcs_due = False
        else:
            bat = due[smi.BATTERY].due(now)
            gnss = due[smi.GNSS].due(now)
            chans = self._channels is not None and due[smi.GNSS_CHANNELS].due(now)
            nav = due[NAV_FRAME].due(now)
            link = due[smi.LINK].due(now)
            fcs_due = due[smi.FCS_STATUS].due(now)
            self._slow_next = min(c.next_t for c in self._slow)
        if self._fcs_report is not None:
            fcs = self._fcs_report()
        else:
            st = self.vehicle.state
            fcs = (st.fcs_ok and not st.crashed, st.mode, st.allocation, st.armed, st.landed, st.velocity_limit)
        fcs = (*fcs, getattr(self.vehicle, "esc_cut", 0), getattr(self.vehicle, "fc_channel", 0))
        if not (bat or gnss or chans or nav or link or fcs_due or fcs != self._last_fcs):
            return  # the 4 ms in 5 that carry only MOTOR_RPM need no vehicle snapshot
        st = self.vehicle.state
        if bat:
            b = st.battery
            send(smi.BATTERY, {"Voltage": b.voltage_v, "Current": b.current_a, "Soc": b.soc * 100.0}, now)
        if gnss:
            g = st.gnss
            send(smi.GNSS, {"Hdop": g.hdop, "Satellites": g.satellites, "FixType": g.fix_type, "Eph": g.eph_m}, now)
        if chans:  # layout order, see the DBC
            self.ep.send_seq(smi.GNSS_CHANNELS, list(self._channels()), now)  # type: ignore[misc]
        if nav:  # the solution the flight core flies on (GNSS-aided estimate)
            n, e, d = st.pos_est_ned
            send(NAV_FRAME, {"PosN": n, "PosE": e, "AltRel": -d}, now)
        if link:
            age = self._link_hb_age
            hb = smi.NOT_AVAILABLE_U16 if age is None else min(age * 1000.0, smi.NOT_AVAILABLE_U16 - 1)
            send(smi.LINK, {"Snr": st.radio.snr_db, "Loss": st.radio.loss * 100.0, "HbAgeMs": hb}, now)
        if fcs_due or fcs != self._last_fcs:
            self._last_fcs = fcs
            send(smi.FCS_STATUS, {
                "FcsOk": int(fcs[0]), "Mode": self._mode_ids.get(st.mode.name, 0),
                "Allocation": 1 if st.allocation is Allocation.HEX_TO_QUAD else 0,
                "Armed": int(st.armed), "Landed": int(st.landed),
                "VelLimit": math.nan if st.velocity_limit is None else st.velocity_limit, "FcChannel": fcs[-1],
                "EscCut": fcs[-2],
            }, now)

    def _emit(self, now: float, event: str, **fields: Any) -> None:
        if self.on_event is not None:
            self.on_event({"t": round(now, 6), "agent": self.agent_id, "event": event, **fields})

    def close(self) -> None:
        self.ep.close()
