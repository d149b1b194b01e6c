"""Fault injection into the vehicle's models, and the FMU's two hardware remedies.

`VehicleFaults.inject_fault(kind, instance, magnitude)` makes a model suffer a `swarm_proto.faults.FaultKind`
(motor, ESC, battery, gauge, GNSS receiver 1/2/both, radio, flight-computer output) and lists it in
`state.faults`; `CLEAR` undoes one group (`CLEAR_ALL`, a motor 1..6, `CLEAR_BATTERY`, `CLEAR_GNSS`,
`CLEAR_RADIO`, `CLEAR_FC`). `_fc_output` is what a faulty flight computer sends the ESCs instead of its
controller's demand. The FMU's remedies: `switch_flight_computer` (to the standby channel, which has no
FC_* fault) and `cut_motor_power` (an ESC's supply, for a motor stuck on).
"""

from __future__ import annotations

import math

from sim_bridge.models import Gnss
from sim_bridge.vehicle_params import finite
from sim_bridge.vehicle_plant import VehiclePlant
from swarm_proto.faults import (
    CLEAR_ALL,
    CLEAR_BATTERY,
    CLEAR_FC,
    CLEAR_GNSS,
    CLEAR_RADIO,
    GNSS_BIAS_INSTANCE_MAX,
    MOTORS,
    FaultKind,
    gnss_bias_of,
)


class VehicleFaults(VehiclePlant):
    """Faults injected into the plant's models, and the FMU's remedies; `state.faults` lists what is active."""

    def inject_fault(self, kind: FaultKind, instance: int = 0, magnitude: float = 1.0) -> None:
        """Make a model suffer `kind`. CLEAR's instance: 0 all, 1..6 that motor, 7 battery, 8 GNSS, 9 radio."""
        mag = finite("magnitude", magnitude)
        if kind in (FaultKind.MOTOR_EFFICIENCY, FaultKind.MOTOR_OFF):
            if not 1 <= instance <= 6:
                raise ValueError(f"motor instance must be 1..6, got {instance}")
            loss = 1.0 if kind is FaultKind.MOTOR_OFF else mag
            if not 0.0 <= loss <= 1.0:
                raise ValueError(f"thrust loss must be 0..1, got {mag}")
            self.motors.set_efficiency(instance - 1, 1.0 - loss)
            self._faults[f"motor{instance}"] = f"{kind.value}:{instance}:{loss:.2f}"
        elif kind is FaultKind.BATTERY_SAG:
            if not 0.0 <= mag <= 1.0:
                raise ValueError(f"battery sag must be 0..1, got {mag}")
            self.battery.set_sag(mag)
            self._faults["battery"] = f"{kind.value}:{mag:.2f}"
        elif kind is FaultKind.GNSS_DEGRADE:  # instance 0: both receivers (the sky's geometry), 1 or 2: that one
            if not self.gnss.params.hdop_nominal <= mag <= 50.0:
                raise ValueError(f"GNSS_DEGRADE target HDOP must be {self.gnss.params.hdop_nominal}..50, got {mag}")
            for g in self._receivers(instance, kind):
                g.degrade(mag)
            self._faults[gnss_key(instance)] = f"{kind.value}:{mag:.1f}" if instance == 0 else f"{kind.value}:{instance}:{mag:.1f}"
        elif kind is FaultKind.GNSS_OFF:  # instance 0: both (jamming), 1 or 2: that receiver
            for g in self._receivers(instance, kind):
                g.enabled = False
            self._faults[gnss_key(instance)] = kind.value if instance == 0 else f"{kind.value}:{instance}"
        elif kind is FaultKind.RADIO_LOSS:
            if not 0.0 <= mag <= 1.0:
                raise ValueError(f"radio loss must be 0..1, got {mag}")
            self.radio.fault_loss = mag
            self._faults["radio"] = f"{kind.value}:{mag:.2f}"
        elif kind is FaultKind.PROP_DAMAGE:
            if not 1 <= instance <= 6 or not 0.0 <= mag <= 1.0:
                raise ValueError(f"prop damage needs motor 1..6 and lift loss 0..1, got {instance}, {mag}")
            self.motors.set_lift(instance - 1, 1.0 - mag)
            self._faults[f"motor{instance}"] = f"{kind.value}:{instance}:{mag:.2f}"
        elif kind in (FaultKind.MOTOR_STUCK, FaultKind.ESC_STALE):
            if not 1 <= instance <= 6:
                raise ValueError(f"motor instance must be 1..6, got {instance}")
            if kind is FaultKind.MOTOR_STUCK:
                if not 0.0 <= mag <= 1.0:
                    raise ValueError(f"stuck rpm must be 0..1 of rpm_max, got {mag}")
                self.motors.set_stuck(instance - 1, mag * self.motors.params.rpm_max)
            else:
                self.esc.frozen[instance - 1] = None  # frozen at its next report
            self._faults[f"motor{instance}"] = f"{kind.value}:{instance}:{mag:.2f}"
        elif kind is FaultKind.BATTERY_CELL_LOSS:
            if not 1 <= instance <= 2:
                raise ValueError(f"cells lost must be 1..2, got {instance}")
            self.battery.set_cells_lost(instance)
            self._faults["battery"] = f"{kind.value}:{instance}"
        elif kind is FaultKind.SOC_WRONG:
            if not 0.0 <= mag <= 1.0:
                raise ValueError(f"reported state of charge must be 0..1, got {mag}")
            self.battery.soc_report = mag
            self._faults["soc"] = f"{kind.value}:{mag:.2f}"
        elif kind is FaultKind.GNSS_BIAS:  # instance = direction + receivers (swarm_proto.faults.gnss_bias_instance)
            if not 0 <= instance <= GNSS_BIAS_INSTANCE_MAX or not 0.0 <= mag <= 20.0:
                raise ValueError(f"GNSS drift needs instance 0..{GNSS_BIAS_INSTANCE_MAX} (direction 0..35 x 10 deg "
                                 f"+ 36 x receiver 0..2) and 0..20 m/s, got {instance}, {mag}")
            bearing_deg, which = gnss_bias_of(instance)
            a = math.radians(bearing_deg)
            for g in self._receivers(which, kind):
                g.drift_ne = (mag * math.cos(a), mag * math.sin(a))
            self._faults[gnss_key(which)] = f"{kind.value}:{instance}:{mag:.2f}"
        elif kind in (FaultKind.FC_OUTPUT_FROZEN, FaultKind.FC_ALLOC_WRONG, FaultKind.FC_OUTPUT_SATURATED,
                      FaultKind.FC_OUTPUT_INVERTED):
            if kind in (FaultKind.FC_ALLOC_WRONG, FaultKind.FC_OUTPUT_SATURATED) and not 1 <= instance <= 6:
                raise ValueError(f"motor instance must be 1..6, got {instance}")
            if not 0.0 <= mag <= (3.0 if kind is FaultKind.FC_ALLOC_WRONG else 1.0):
                raise ValueError(f"{kind.value} magnitude out of range, got {mag}")
            self._fc_fault = (kind, instance, mag)
            self._fc_frozen = []
            self._faults["fc"] = f"{kind.value}:{instance}:{mag:.2f}"
        elif kind is FaultKind.CLEAR:
            self._clear_fault(instance)
        else:
            raise ValueError(f"unknown fault kind {kind!r}")
        self._state = self._gnss_state = self._battery_state = self._radio_state = None
        self.message(4, f"Fault {kind.value} instance {instance} magnitude {mag:g}")

    def _receivers(self, which: int, kind: FaultKind) -> list[Gnss]:
        """The receivers a GNSS fault's `which` names: 0 both, 1 or 2 that one."""
        if not 0 <= which <= 2:
            raise ValueError(f"{kind.value} instance must be 0 (both receivers), 1 or 2, got {which}")
        return [g for i, g in ((1, self.gnss), (2, self.gnss2)) if which in (0, i)]

    def _clear_fault(self, instance: int) -> None:
        if not CLEAR_ALL <= instance <= CLEAR_FC:
            raise ValueError(f"CLEAR instance must be 0 (all), 1..6 motor, 7 battery, 8 GNSS, 9 radio, 10 flight computer; got {instance}")
        motors = range(1, MOTORS + 1) if instance == CLEAR_ALL else ([instance] if instance <= MOTORS else [])
        for i in motors:
            self.motors.set_efficiency(i - 1, 1.0)
            self.motors.set_stuck(i - 1, None)
            self.motors.set_lift(i - 1, 1.0)
            self.esc.frozen.pop(i - 1, None)
            self._faults.pop(f"motor{i}", None)
        if instance in (CLEAR_ALL, CLEAR_BATTERY):
            self.battery.set_sag(0.0)
            self.battery.set_cells_lost(0)
            self.battery.soc_report = None
            self._faults.pop("battery", None)
            self._faults.pop("soc", None)
        if instance in (CLEAR_ALL, CLEAR_FC):
            self._fc_fault = None
            self._faults.pop("fc", None)
        if instance in (CLEAR_ALL, CLEAR_GNSS):
            self.gnss.clear()
            self.gnss2.clear()
            self.nav.reset()
            for which in (0, 1, 2):
                self._faults.pop(gnss_key(which), None)
        if instance in (CLEAR_ALL, CLEAR_RADIO):
            self.radio.fault_loss = 0.0
            self._faults.pop("radio", None)

    def _fc_output(self, thrust: list[float]) -> list[float]:
        """What a faulty flight computer sends the ESCs instead of its controller's demand (FC_* faults).
        The ESCs do as told, so the rpm they report matches the (wrong) command."""
        kind, inst, mag = self._fc_fault  # type: ignore[misc]
        if kind is FaultKind.FC_OUTPUT_FROZEN:
            if not self._fc_frozen:
                self._fc_frozen = list(thrust)
            return self._fc_frozen
        out = list(thrust)
        if kind is FaultKind.FC_ALLOC_WRONG:
            out[inst - 1] *= mag
        elif kind is FaultKind.FC_OUTPUT_SATURATED:
            out[inst - 1] = mag * self.ctrl.thrust_max
        elif kind is FaultKind.FC_OUTPUT_INVERTED:
            act = self.ctrl._active
            live = [i for i in range(6) if act[i]]
            mean = sum(out[i] for i in live) / len(live)
            for i in live:
                out[i] = 2.0 * mean - out[i]
        return out

    def switch_flight_computer(self) -> None:
        """Hand the motors to the standby computer of the dual-redundant flight core (paper Fig. 3): it
        runs its own controller, so an output fault of the active one (FC_*) stays behind. One way only."""
        self.fc_channel = 1
        self._fc_fault = None
        self._faults.pop("fc", None)
        self._state = None  # the snapshot lists the faults: a reader later in this step sees the switch
        self.message(2, "Flight computer: standby channel active")

    def cut_motor_power(self, motor: int) -> None:
        """The FMU cuts the supply of motor `motor`'s (1..6) ESC: it stops, whatever it was stuck at."""
        if not 1 <= motor <= 6:
            raise ValueError(f"motor must be 1..6, got {motor}")
        self.motors.cut_power(motor - 1)
        self.esc_cut |= 1 << (motor - 1)
        self.message(2, f"ESC {motor} supply cut")


def gnss_key(which: int) -> str:
    """The state.faults slot of a GNSS fault on `which` (0 both receivers, 1 or 2)."""
    return "gnss" if which == 0 else f"gnss{which}"
