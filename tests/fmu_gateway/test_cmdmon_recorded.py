"""CMD/MON on recorded inputs: the FMU's false FC_OUTPUT in odcas-mass-rtb (issue 13).

`data/cmdmon_mass_rtb_yield_{C,D}.csv.gz` are the paired MOTOR_RPM + FCS_RATES samples of agents C and D
(`swarm-sitl sim --scenario odcas-mass-rtb --seed 1` on 286a840, SMI captures smi_C.log 31.0-36.064 s and
smi_D.log 28.0-32.712 s): each agent flies its RTB leg, slows to yield to a peer and hovers in calm air.
`data/cmdmon_mass_rtb_seed2_C.csv.gz`: agent C of seed 2 (20.0-41.156 s, flown with the first version of
this fix, e180a79): a hover of ~5 s with its output held up to 1251 samples, over which the MON's
integrator took in the gyro's bias while the offset was not learnt; e180a79 LANDed C at 41.156 s. The live rate loop
then holds its 1-rpm output bit-identical for 20 and 46 samples while its own command wanders inside the
rounding; the frozen test compared the MON's smoothed demand (gyro noise included) with the held output
to 0.08 rad/s^2 and called it frozen at 36.060 and 32.708 s: both LANDed. Decoded as the FMU decodes them,
fed as `SafetyMonitor._ingest` feeds them.

Those loops flew JSBSim's true body rates; the flight computer now flies its gyro and holds no output
for more than a sample or two, and a hold of N_PERSIST_HOLD is called frozen (`test_fc_output.py`). The
recordings stay as the evidence for the drift rule on its own: replayed with the hold rule out of reach
(`P_DRIFT`), a long nominal hold is still no frozen output, and with it they trip, as they should.
"""

from __future__ import annotations

import csv
import gzip
from pathlib import Path

import pytest

from fmu_gateway.health import CmdMon, HealthDeriver, RotorTorque, Signals
from fmu_gateway.params import FmuParams
from swarm_proto.health import Fault

DATA = Path(__file__).parent / "data"
P = FmuParams()
P_DRIFT = P.with_updates(N_PERSIST_HOLD=10**6)  # the drift rule alone, as on the tree that recorded these


def _replay(name: str, params: FmuParams = P_DRIFT) -> tuple[HealthDeriver, int, float]:
    h = HealthDeriver(params, 0.0)
    held_max, t = 0, 0.0
    with gzip.open(DATA / name, "rt", encoding="utf-8") as f:
        for k, row in enumerate(csv.DictReader(f)):
            t, dt = float(row["t"]), float(row["dt"])
            cmd = [float(row[f"cmd{i}"]) for i in range(1, 7)]
            meas = [float(row[f"meas{i}"]) for i in range(1, 7)]
            h.on_motor_sample(cmd, meas, None if k == 0 else dt)
            h.on_rate_sample(t, (float(row["p"]), float(row["q"]), float(row["r"])), meas, None if k == 0 else dt,
                             row["contact"] == "1", (float(row["sp_p"]), float(row["sp_q"]), float(row["sp_r"])), cmd)
            h.evaluate(t, Signals())
            held_max = max(held_max, h._held)
    return h, held_max, t


@pytest.mark.parametrize(("name", "long_hold"), [("cmdmon_mass_rtb_yield_C.csv.gz", 20), ("cmdmon_mass_rtb_yield_D.csv.gz", 46),
                                                  ("cmdmon_mass_rtb_seed2_C.csv.gz", 1000)])
def test_a_live_loop_holding_its_rounded_output_in_a_calm_hover_is_no_frozen_output(name: str, long_hold: int) -> None:
    h, held_max, t = _replay(name)
    assert held_max >= long_hold  # the recording does contain the long hold that was called frozen
    assert not h.evaluate(t, Signals()).faults & Fault.FC_OUTPUT


def test_the_same_recordings_trip_the_hold_rule_a_loop_on_noise_free_rates_could_not_pass() -> None:
    h, _, t = _replay("cmdmon_mass_rtb_yield_D.csv.gz", P)
    assert h.evaluate(t, Signals()).faults & Fault.FC_OUTPUT


def test_the_rounding_bound_is_what_half_an_rpm_on_every_rotor_can_hide() -> None:
    mon = CmdMon(P, RotorTorque(P))
    hover = [3837.0] * 6
    qp, qq = mon.quant_bound(hover)
    out = mon.rotors.alpha_of(hover)
    worst = 0.0, 0.0  # every rotor rounded by 0.5 rpm towards the same roll (pitch) torque
    for axis in (0, 1):
        rpm = [r + (0.5 if mon.rotors.coeff[i][axis] > 0 else -0.5) for i, r in enumerate(hover)]
        worst = (worst[0], mon.rotors.alpha_of(rpm)[1] - out[1]) if axis else (mon.rotors.alpha_of(rpm)[0] - out[0], 0.0)
        assert (qp, qq)[axis] >= abs(worst[axis]) > 0.9 * (qp, qq)[axis]
    assert 0.02 < qp < 0.05 and 0.02 < qq < 0.05  # rad/s^2 at hover: about the old test's whole margin
