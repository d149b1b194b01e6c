"""Dual-channel navigation in the harness (issue 13, Navigation; paper F2, SSR-FLT-01): one receiver
drifting is excluded and the agent flies on, sigma_nav DEGRADED; both failing lands (C_nav); a nominal
flight trips nothing."""

from __future__ import annotations

import math

from swarm_proto.faults import FaultKind
from swarm_sitl.classify import Outcome, classify
from swarm_sitl.harness import ENV_XTRACK_M, Harness, RunSpec


def spec(instance: int, magnitude: float, kind: str = "gnss_bias", **kw: object) -> RunSpec:
    base: dict[str, object] = {"seed": 12345, "fault_class": "gnss_drift", "kind": kind, "instance": instance,
                               "magnitude": magnitude, "onset_s": 2.0, "altitude_m": 15.0, "speed_ms": 5.0,
                               "heading_deg": 40.0, "bound_s": 1.0}
    base.update(kw)
    return RunSpec(**base)  # type: ignore[arg-type]


class Tracked(Harness):
    """The harness, also recording the true cross-track and the navigation error after the onset (the
    harness itself stops watching the envelope once a fault is detected)."""

    max_xt = 0.0
    max_nav_err = 0.0
    second: tuple[FaultKind, int, float] | None = None  # a second fault injected with the first

    def _inject(self, now: float) -> None:
        super()._inject(now)
        if self.second is not None:
            self.vehicle.inject_fault(*self.second)

    def _watch(self, now: float) -> bool:
        if self.onset_t is not None:
            st = self.vehicle.state
            self.max_xt = max(self.max_xt, self.leg.cross_track(st.pos_ned[0], st.pos_ned[1]))
            self.max_nav_err = max(self.max_nav_err, math.hypot(st.pos_est_ned[0] - st.pos_ned[0],
                                                                st.pos_est_ned[1] - st.pos_ned[1]))
        return super()._watch(now)


def _detections(h: Harness) -> list[dict[str, object]]:
    return [e for e in h.events if e.get("event") == "detection" and e.get("source") == "fmu"]


def test_one_receiver_drifting_is_excluded_and_the_agent_flies_on_in_its_envelope() -> None:
    # Class gnss_drift (receiver 1, 1.5 m/s toward 90 deg): one receiver alone kept walking it off its lane
    # (docs/campaign.md: 68 hazardous, 0 detected); now the NAV excludes it and the FMU sees one channel lost.
    h = Tracked(spec(9, 1.5))
    nav = h.vehicle.nav
    r = h.run()
    f = r["fault"]
    assert nav.excluded == 1 and nav.channel == 2
    assert f["detected_s"] is not None and f["health_vector"] == ["DEGRADED", "NOMINAL", "NOMINAL"]
    assert [d["fault"] for d in _detections(h)] == ["GNSS_CHANNEL"]
    assert not any(e.get("event") == "supervisory_applied" and e.get("action") == "LAND" for e in h.events)
    assert h.max_xt < ENV_XTRACK_M and h.max_nav_err < 3.5 and r["spurious"] == 0
    assert classify(f).outcome in (Outcome.COVERED, Outcome.LATE)  # not hazardous; latency: docs/safety_monitor.md


def test_both_receivers_failing_lands() -> None:
    # Receiver 1 east and receiver 2 west, 1.5 m/s each: the pair disagrees and both left the inertial
    # track, so the NAV cannot tell which is right; the FMU finds the inconsistency unresolved -> LAND.
    h = Tracked(spec(9, 1.5))
    h.second = (FaultKind.GNSS_BIAS, 36 + 27, 1.5)
    r = h.run()
    f = r["fault"]
    assert h.vehicle.nav.inconsistent and h.vehicle.nav.excluded == 0
    assert f["health_vector"][0] == "FAILED"
    assert "NAV_INCONSISTENT" in [d["fault"] for d in _detections(h)]
    assert any(e.get("event") == "supervisory_applied" and e.get("action") == "LAND" for e in h.events)
    assert classify(f).outcome is not Outcome.HAZARDOUS and h.max_xt < ENV_XTRACK_M


def test_nominal_flight_trips_no_navigation_row() -> None:
    # No loss at all (a 0 % thrust loss on motor 1): the consistency check runs on every GNSS_CHANNELS frame
    # and never trips.
    h = Tracked(spec(1, 0.0, kind="motor_efficiency", phase="turn"))
    r = h.run()
    nc = h.fmu.health.nav_consistency
    assert nc.sample_t is not None and nc.sigma.name == "NOMINAL" and 0.0 < nc.ratio < 1.0
    assert _detections(h) == [] and r["spurious"] == 0 and r["fault"]["detected_s"] is None
    assert h.vehicle.nav.excluded == 0 and not h.vehicle.nav.inconsistent
