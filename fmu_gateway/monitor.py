"""The FMU component: the Safety Monitor of one agent (paper §III-C, §IV-A).

`SafetyMonitor.step(now)` is called at FMU_RATE_HZ (lockstep: by the world on the simulated clock;
real time: by `python -m fmu_gateway`). Each tick it

1. drains the SMI and keeps only authentic, fresh frames (everything else is counted and reported);
2. updates the atomic signals and derives H_i (fmu_gateway.health);
3. runs C_prop, C_nav, C_comm and the SCM watchdog (fmu_gateway.contracts);
4. publishes FMU_SUPERVISORY and FMU_HEALTH on change and every DBC cycle, and FMU_HEARTBEAT;
5. emits events and keeps the numbers summary.json needs.

Timing: a fault that trips at tick k is commanded in the FMU_SUPERVISORY sent in the same tick; the
vehicle's SMI node applies it at its next step and reports it in FCS_STATUS, which is when the
detection's `enforced_s` is stamped ("the contract's action took effect on the vehicle").
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from operator import itemgetter
from typing import Any

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from fmu_gateway import nav_consistency
from fmu_gateway.contracts import ContractState, Demand, evaluate_contracts
from fmu_gateway.geofence import Geofence
from fmu_gateway.health import HealthDeriver, HealthReport, Signals, dbc_cycles
from fmu_gateway.params import FmuParams
from sitl_core.secoc import SmiAuth
from sitl_core.smi_bus import SmiBus
from sitl_core.smi_endpoint import SmiEndpoint
from swarm_proto import attestation, smi
from swarm_proto.health import Fault, HealthVector
from swarm_proto.smi import FCS_RATES
from swarm_proto.smi import NAV as NAV_FRAME
from swarm_proto.supervision import Action, Supervision

EventSink = Callable[[dict[str, Any]], None]
REJECTION_EVENT_PERIOD_S = 1.0  # a flood is reported once a second per reason, counted exactly
SAMPLE_TIME_UNIT_S = 1e-4
FAST_REPEATS = 3  # a changed FMU_SUPERVISORY / FMU_HEALTH goes out in this many consecutive ticks
MODULE_FRAMES = {smi.MOTOR_RPM, FCS_RATES, NAV_FRAME, smi.BATTERY, smi.GNSS, smi.GNSS_CHANNELS, smi.LINK, smi.SCM_HEARTBEAT,
                 smi.FCS_STATUS}
_CMD_OF = itemgetter(*(f"RpmCmd{i}" for i in range(1, 7)))  # MOTOR_RPM's six commands, in motor order
_MEAS_OF = itemgetter(*(f"RpmMeas{i}" for i in range(1, 7)))


@dataclass
class Detection:
    """One fault the FMU declared: what summary.json's faults[] needs from the FMU side."""

    fault: str  # health.Fault row name
    detected_s: float
    health_vector: list[str]
    actions: list[str]
    motor: int | None = None
    enforced_s: float | None = None

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass
class FcsView:
    """The flight core's own report (FCS_STATUS), used to confirm enforcement."""

    t: float | None = None
    mode: str = ""
    allocation: str = "HEXA"
    vel_limit: float | None = None
    armed: bool = False
    landed: bool = True
    fc_channel: int = 0  # 1: the standby flight computer drives the motors
    esc_cut: int = 0  # bit i: ESC i+1 without supply


@dataclass(slots=True)
class _Due:
    cycle: float
    next_t: float = -math.inf

    def due(self, now: float) -> bool:
        if now + 1e-9 < self.next_t:
            return False
        # Keep the phase (no drift) unless we fell a whole cycle behind.
        self.next_t = self.next_t + self.cycle if now - self.next_t < self.cycle else now + self.cycle
        return True


@dataclass
class MonitorCounters:
    ticks: int = 0
    frames_accepted: int = 0
    rejected: Counter[str] = field(default_factory=Counter)

    @property
    def rejected_smi_auth(self) -> int:
        return sum(self.rejected.values())


class SafetyMonitor:
    """FMU of agent `agent_id` on SMI `bus`, authenticating with `auth`."""

    def __init__(
        self,
        agent_id: int,
        bus: SmiBus,
        auth: SmiAuth,
        params: FmuParams | None = None,
        *,
        on_event: EventSink | None = None,
        start_t: float = 0.0,
        attest_key: Ed25519PrivateKey | None = None,
        epoch_unix: float = 0.0,
        fence: Geofence | None = None,
    ) -> None:
        """`attest_key`: the FMU's own Ed25519 key (agent<i>.fmu-sign.key); with it the monitor signs its
        health vector for the mesh (swarm_proto.attestation). `epoch_unix`: unix time of `now` = 0."""
        self.agent_id = agent_id
        self.params = params or FmuParams()
        self.params.validate()
        self.ep = SmiEndpoint(bus, auth, on_reject=self._on_reject, accept=MODULE_FRAMES)
        self.on_event = on_event
        self.events: list[dict[str, Any]] = []  # kept only when no on_event sink is given
        self._keep_events = on_event is None
        self._tick_now = start_t
        self.health = HealthDeriver(self.params, start_t, dbc_cycles(), fence)  # fence: run-time containment
        self.signals = Signals()
        self.contracts = ContractState()
        self.report = HealthReport(HealthVector(), Fault.NONE, Fault.NONE, frozenset())
        self.fcs = FcsView()
        self.detections: list[Detection] = []
        self.counters = MonitorCounters()
        self._start_t = start_t
        self._last_sample_raw: int | None = None
        self._last_sample_dt: float | None = None  # spacing of the last two MOTOR_RPM samples
        self._last_rate_raw: int | None = None  # SampleTime of the last FCS_RATES paired with a motor sample
        self._revision = 0
        self._hb_counter = 0
        self._sent_sup: Supervision | None = None
        self._sent_health: tuple[Any, ...] | None = None
        self._repeat_sup = 0
        self._repeat_health = 0
        self._sent_report: HealthReport | None = None
        self._sent_scm_lost = False
        self._health_faults = 0
        lay = self.ep.codec.layout
        self._due_sup, self._due_health, self._due_hb, self._due_scm, self._due_attest = (
            _Due(lay(n).cycle_s) for n in (smi.FMU_SUPERVISORY, smi.FMU_HEALTH, smi.FMU_HEARTBEAT, smi.FMU_SCM_STATUS,
                                           smi.FMU_ATTEST_A))
        self._scm_side = self.ep.auth.holds(lay(smi.FMU_SCM_STATUS).frame_id)  # holds the FMU-SCM key
        self._attest_key = attest_key if self._scm_side else None
        self._epoch_unix = epoch_unix
        self._attest_seq = 0
        self._repeat_scm = 0
        self.attestation: attestation.Attestation | None = None
        self._mode_names = {v: k for k, v in self.ep.codec.choices(smi.FCS_STATUS, "Mode").items()}
        self._alloc_names = {v: k for k, v in self.ep.codec.choices(smi.FCS_STATUS, "Allocation").items()}
        self._rejection_window: dict[str, tuple[float, int]] = {}

    # ------------------------------------------------------------------------- public
    @property
    def vector(self) -> HealthVector:
        return self.report.vector

    @property
    def supervision(self) -> Supervision:
        return self.contracts.supervision

    def step(self, now: float) -> None:
        """One FMU evaluation at time `now` (s)."""
        self.counters.ticks += 1
        self._tick_now = now  # rejections are reported from inside poll()
        for name, values in self.ep.poll(now):
            self.counters.frames_accepted += 1
            self._ingest(now, name, values)
        before = self.report
        self.report = self.health.evaluate(now, self.signals)
        self.contracts, changed = evaluate_contracts(now, self.report, self.signals.scm_t, self.contracts, self.params,
                                                     self.fcs.mode == "AUTO_RTL")
        if self.report.new:
            self._record_detections(now, self.report, changed)
        if changed and any(d.action is Action.HOLD for d in changed):  # the SCM watchdog fired: a fault of its own
            det = Detection("SCM_LOST", now, self.report.vector.as_list(), [Action.HOLD.name])
            self.detections.append(det)
            self._emit(now, "detection", fault=det.fault, motor=None, health_vector=det.health_vector,
                       actions=det.actions)
        rep = self.report
        if rep is not before and (rep.vector != before.vector or rep.faults != before.faults or rep.missing != before.missing):
            self._emit(now, "health_change", health_vector=rep.vector.as_list(), faults=_names(rep.faults),
                       new=_names(rep.new), missing=_names(rep.missing), failed_motor=rep.failed_motor or None)
        for d in changed:
            self._emit(now, "enforcement", action=d.action.name, cause=d.cause, phase="commanded",
                       supervision=_sup_dict(self.contracts.supervision))
        if self.detections:
            self._confirm_enforcement(now)
        self._publish(now)

    def summary_security(self) -> dict[str, int]:
        return {"rejected_smi_auth": self.counters.rejected_smi_auth}

    def close(self) -> None:
        self.ep.close()

    # ------------------------------------------------------------------------- ingest
    def _ingest(self, now: float, name: str, v: dict[str, float]) -> None:
        s = self.signals
        if name == smi.MOTOR_RPM:
            cmd = list(_CMD_OF(v))
            meas = list(_MEAS_OF(v))
            raw = int(v["SampleTime"])
            dt = None if self._last_sample_raw is None else ((raw - self._last_sample_raw) % 65536) * SAMPLE_TIME_UNIT_S
            self._last_sample_raw, self._last_sample_dt = raw, dt
            self.health.on_motor_sample(cmd, meas, dt, v["VBus"])
            s.motors_t, s.rpm_cmd, s.rpm_meas = now, cmd, meas
        elif name == FCS_RATES:
            s.rates_t = now
            raw = int(v["SampleTime"])
            # Paired with the MOTOR_RPM of the same step, and the previous pair was the previous sample.
            paired = raw == self._last_sample_raw
            dt = self._last_sample_dt if paired and self._last_rate_raw is not None else None
            self._last_rate_raw = raw if paired else None
            self.health.on_rate_sample(now, (v["RateP"], v["RateQ"], v["RateR"]), s.rpm_meas, dt,
                                       bool(v["GroundContact"]), (v["RateSpP"], v["RateSpQ"], v["RateSpR"]),
                                       s.rpm_cmd if paired else None)
        elif name == NAV_FRAME:
            s.nav_t, s.pos_n, s.pos_e, s.alt_rel = now, v["PosN"], v["PosE"], v["AltRel"]
        elif name == smi.BATTERY:
            s.battery_t, s.v_batt, s.i_batt, s.soc = now, v["Voltage"], v["Current"], v["Soc"]
        elif name == smi.GNSS:
            s.gnss_t, s.hdop, s.satellites, s.fix_type = now, v["Hdop"], int(v["Satellites"]), int(v["FixType"])
        elif name == smi.GNSS_CHANNELS:
            s.chan_t, s.chan = now, nav_consistency.sample_of(v)
        elif name == smi.LINK:
            s.link_t, s.snr_db = now, v["Snr"]
            s.link_hb_age = None if v["HbAgeMs"] >= smi.NOT_AVAILABLE_U16 else v["HbAgeMs"] / 1000.0
        elif name == smi.SCM_HEARTBEAT:
            s.scm_t = now
            s.mesh_hb_age = None if v["MeshHbAgeMs"] >= smi.NOT_AVAILABLE_U16 else v["MeshHbAgeMs"] / 1000.0
        elif name == smi.FCS_STATUS:
            s.fcs_t, s.fcs_ok = now, bool(v["FcsOk"])
            f = self.fcs
            f.t, f.armed, f.landed = now, bool(v["Armed"]), bool(v["Landed"])
            f.mode = self._mode_names.get(int(v["Mode"]), "")
            f.allocation = self._alloc_names.get(int(v["Allocation"]), "HEXA")
            f.vel_limit = None if v["VelLimit"] >= 655.0 else v["VelLimit"]
            f.fc_channel, f.esc_cut = int(v["FcChannel"]), int(v["EscCut"])
        # FMU_* frames from another FMU on our bus would be ignored here by design.

    # ------------------------------------------------------------------ detections
    def _record_detections(self, now: float, rep: HealthReport, changed: list[Demand]) -> None:
        actions = [a.name for a in self.contracts.supervision.actions()]
        for row in Fault:
            if row and rep.new & row:
                motor = rep.failed_motor if row in (Fault.RPM_MISMATCH, Fault.ROTOR_DIVERGENCE) else None
                if row is Fault.MOTOR_STUCK_ON and rep.stuck_motors:
                    motor = min(rep.stuck_motors)
                det = Detection(str(row.name), now, rep.vector.as_list(), actions, motor)
                self.detections.append(det)
                self._emit(now, "detection", fault=det.fault, motor=motor, health_vector=det.health_vector,
                           actions=actions)

    def _in_effect(self, sup: Supervision) -> bool:
        """Does the flight core's last report show every action of `sup` in effect?"""
        f = self.fcs
        if f.t is None:
            return False
        if sup.allocation and f.allocation != "HEX_TO_QUAD":
            return False
        if sup.fc_backup and f.fc_channel != 1:
            return False
        if sup.esc_cut & ~f.esc_cut:
            return False
        if sup.envelope and (f.vel_limit is None or f.vel_limit > sup.v_safe + 0.01):
            return False
        wanted = {Action.LAND: ("AUTO_LAND",), Action.RTB: ("AUTO_RTL", "AUTO_LAND"),
                  Action.HOLD: ("AUTO_LOITER", "AUTO_RTL", "AUTO_LAND")}.get(sup.mode)
        return wanted is None or f.mode in wanted or (f.landed and not f.armed)

    def _confirm_enforcement(self, now: float) -> None:
        pending = [d for d in self.detections if d.enforced_s is None]
        if pending and self._in_effect(self.contracts.supervision):
            for d in pending:
                d.enforced_s = now
                self._emit(now, "enforcement", phase="in_effect", fault=d.fault,
                           latency_s=round(now - d.detected_s, 6), actions=d.actions)

    # ------------------------------------------------------------------------ publish
    def _publish(self, now: float) -> None:
        sup = self.contracts.supervision
        # Identity first: the pure contracts hand back the very same objects when nothing changed.
        changed_sup = changed_health = False
        if sup is not self._sent_sup and sup != self._sent_sup:
            changed_sup = True
            self._revision = (self._revision + 1) % 256
            self._repeat_sup = FAST_REPEATS
            self._sent_sup = sup
        cyclic = self._due_sup.due(now)
        if self._repeat_sup or cyclic:
            self._repeat_sup = max(0, self._repeat_sup - 1)
            self.ep.send_seq(smi.FMU_SUPERVISORY, [  # layout order, see smi.dbc
                int(sup.mode), int(sup.envelope), int(sup.allocation), sup.motor_mask, sup.v_safe, sup.rtb_alt,
                self._revision, int(sup.fc_backup), sup.esc_cut,
            ], now)
        rep = self.report
        scm_lost = self.contracts.scm_lost_at is not None
        if rep is not self._sent_report or scm_lost != self._sent_scm_lost:
            faults = int(rep.faults) | int(rep.missing) | (int(Fault.SCM_LOST) if scm_lost else 0)
            key = (rep.vector, faults, rep.failed_motor)
            self._sent_report, self._sent_scm_lost, self._health_faults = rep, scm_lost, faults
            if key != self._sent_health:
                changed_health = True
                self._sent_health = key
                self._repeat_health = FAST_REPEATS
        faults = self._health_faults
        cyclic = self._due_health.due(now)
        if self._repeat_health or cyclic:
            self._repeat_health = max(0, self._repeat_health - 1)
            vec = rep.vector
            self.ep.send_seq(smi.FMU_HEALTH, [int(vec.nav), int(vec.prop), int(vec.comm), rep.failed_motor, faults], now)
        if self._scm_side:
            self._publish_scm(now, sup, rep, faults, changed_sup or changed_health)
        if self._due_hb.due(now):
            self._hb_counter = (self._hb_counter + 1) % 256
            state = 2 if sup.actions() else 1
            uptime_ms = int(max(0.0, now - self._start_t) * 1000) & 0xFFFFFFFF
            self.ep.send_seq(smi.FMU_HEARTBEAT, [self._hb_counter, state, uptime_ms], now)

    def _publish_scm(self, now: float, sup: Supervision, rep: HealthReport, faults: int, changed: bool) -> None:
        """The SCM's view (FMU_SCM_STATUS) and the signed attestation, under the FMU-SCM key only."""
        if changed:
            self._repeat_scm = FAST_REPEATS
        vec = rep.vector
        repeat = self._repeat_scm > 0
        self._repeat_scm = max(0, self._repeat_scm - 1)
        if repeat or self._due_scm.due(now):
            self.ep.send_seq(smi.FMU_SCM_STATUS, [
                int(vec.nav), int(vec.prop), int(vec.comm), rep.failed_motor, faults & 0xFFFF, int(sup.mode),
                int(sup.envelope), int(sup.allocation), sup.motor_mask, sup.v_safe, sup.rtb_alt, self._revision,
                faults >> 16,
            ], now)
        if self._attest_key is None:
            return
        fresh = changed or self.attestation is None or self._due_attest.due(now)
        if fresh:
            self._attest_seq += 1
            self.attestation = attestation.make(
                self._attest_key, self.agent_id, (int(vec.nav), int(vec.prop), int(vec.comm)), int(sup.mode),
                rep.failed_motor, attestation.lower_soc(self.signals.soc, self.health.soc_estimate), self._attest_seq,
                self._epoch_unix + now, self._attested_position(now))
        att = self.attestation
        if att is not None and (fresh or repeat):
            words = attestation.sig_words(att.signature)
            self.ep.send_seq(smi.FMU_ATTEST_A, [att.agent, *att.sigmas, att.mode, att.failed_motor, att.soc_pct,
                                                att.seq, att.time_s, att.time_ms, *words[:8]], now)
            self.ep.send_seq(smi.FMU_ATTEST_B, [att.seq & 0xFFFF, *words[8:], att.pos_n_cm, att.pos_e_cm], now)

    def _attested_position(self, now: float) -> tuple[float, float] | None:
        """The navigation solution the FMU fences on (the NAV frame: north, east m of home), if one came within
        attestation.POS_MAX_AGE_S; else None (the attestation says POS_NOT_AVAILABLE: fail closed)."""
        s = self.signals
        if s.nav_t is None or not now - s.nav_t <= attestation.POS_MAX_AGE_S:
            return None
        return (s.pos_n, s.pos_e)

    # -------------------------------------------------------------------------- events
    def _on_reject(self, reason: str, can_id: int) -> None:
        self.counters.rejected[reason] += 1
        t = self._tick_now
        first, n = self._rejection_window.get(reason, (-math.inf, 0))
        if t - first >= REJECTION_EVENT_PERIOD_S:
            self._rejection_window[reason] = (t, 0)
            self._emit(t, "rejection", reason=reason, can_id=can_id, suppressed_before=n,
                       total=self.counters.rejected[reason])
        else:
            self._rejection_window[reason] = (first, n + 1)

    def _emit(self, now: float, event: str, **fields: Any) -> None:
        ev = {"t": round(now, 6), "agent": self.agent_id, "event": event, **fields}
        if self.on_event is not None:
            self.on_event(ev)
        if self._keep_events:
            self.events.append(ev)


def _names(f: Fault) -> list[str]:
    return [str(r.name) for r in Fault if r and f & r]


def _sup_dict(s: Supervision) -> dict[str, Any]:
    return {"mode": s.mode.name, "envelope": s.envelope, "v_safe": s.v_safe, "allocation": s.allocation,
            "motor_mask": s.motor_mask, "fc_backup": s.fc_backup, "esc_cut": s.esc_cut}
