"""The air between radios: a log-distance path-loss model with a logistic packet-loss curve in SNR.

One model for every radio of the simulation: the vehicle's link to its ground station
(`sim_bridge.models.RadioLink` adds slow fading and the RADIO_LOSS fault), the lockstep mesh between
agents (`companion.mesh.radio_link_model`) and the real-time Mesh Hub. Pure functions of distance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class RadioParams:
    tx_power_dbm: float = 20.0
    freq_mhz: float = 2400.0
    path_loss_exponent: float = 2.5  # log-distance model; 2 = free space, 2.5..3 over open ground
    noise_floor_dbm: float = -105.0
    snr_50_db: float = 4.0  # SNR at which half of the packets are lost
    snr_width_db: float = 1.5  # steepness of the loss curve
    shadowing_db: float = 2.0  # 1-sigma log-normal fading added by RadioLink


def radio_link(
    distance_m: float, params: RadioParams = RadioParams(), extra_loss_db: float = 0.0
) -> tuple[float, float]:
    """(SNR dB, packet loss probability) of a link over `distance_m` (log-distance path loss).

    PL(d) = FSPL(1 m) + 10 n log10(d / 1 m); loss follows a logistic curve in SNR centred on
    snr_50_db. Pure, so the mesh can apply the same model between agents.
    """
    d = distance_m if distance_m > 1.0 else 1.0
    fspl_1m = 20.0 * math.log10(params.freq_mhz) - 27.55  # free-space loss at 1 m, dB
    path_loss = fspl_1m + 10.0 * params.path_loss_exponent * math.log10(d) + extra_loss_db
    snr = params.tx_power_dbm - path_loss - params.noise_floor_dbm
    x = (snr - params.snr_50_db) / params.snr_width_db
    loss = 1.0 / (1.0 + math.exp(x)) if x > -50.0 else 1.0
    if x > 50.0:
        loss = 0.0
    return snr, loss


def radio_rssi_dbm(snr_db: float, params: RadioParams = RadioParams()) -> float:
    return snr_db + params.noise_floor_dbm
