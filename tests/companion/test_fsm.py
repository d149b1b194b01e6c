"""Agent FSM fault stories on a stepped clock (pure: inputs in, state + commands + setpoint out)."""

import math
from dataclasses import replace

from companion.fsm import SOC_GRACE_S, FsmInput, FsmParams, FsmState, Role, State, decision_charge, step
from companion.health import Health, Sigma

P = FsmParams(search_alt_m=20.0, rtb_base_alt_m=20.0, rtb_step_m=5.0)
NOM = Health()


class Story:
    """Steps the FSM at 10 Hz; the test plays the vehicle by editing `inp` between steps."""

    def __init__(self, agent: int = 2) -> None:
        self.s = FsmState(agent_id=agent)
        self.t = 0.0
        self.inp = FsmInput(now=0.0, health=NOM, pos=(0.0, 0.0, 0.0), home=(0.0, 0.0))
        self.commands: list[str] = []
        self.setpoint: tuple[float, float, float] | None = None
        self.states: list[State] = []

    def run(self, seconds: float, **changes: object) -> State:
        self.inp = replace(self.inp, **changes)  # type: ignore[arg-type]
        for _ in range(round(seconds * 10)):
            self.t += 0.1
            out = step(self.s, replace(self.inp, now=self.t), P)
            self.s = out.state
            self.commands += out.commands
            self.setpoint = out.setpoint
            self.states += [b for _, b, _ in out.transitions]
            if out.setpoint is not None and self.inp.streaming_since is None:
                self.inp = replace(self.inp, streaming_since=self.t)
        return self.s.state


def flying_search(agent: int = 2) -> Story:
    st = Story(agent)
    st.run(0.2, start=True)
    st.run(0.2, armed=True, landed=False)
    corridor = P.corridor_alt(agent)
    st.run(0.2, pos=(0.0, 0.0, corridor), mode="AUTO_LOITER")
    assert st.run(1.0, role=Role.SEARCH, goal=(40.0, 0.0), mode="OFFBOARD", cleared_epoch=1) == State.TRANSIT
    assert st.run(0.2, pos=(40.0, 0.0, corridor)) == State.SEARCH
    return st


def test_nominal_flow_arm_takeoff_offboard_search_return_land() -> None:
    st = Story(agent=2)
    assert st.run(0.5) == State.IDLE and st.commands == []
    assert st.run(0.3, start=True) == State.PREFLIGHT and "arm" in st.commands
    assert st.run(0.2, armed=True, landed=False) == State.TAKEOFF and "takeoff" in st.commands
    st.run(0.2, pos=(0.0, 0.0, 29.0), mode="AUTO_TAKEOFF")
    assert st.s.state == State.TRANSIT  # corridor of agent 2: 20 + 5*2 = 30 m
    st.run(1.0, role=Role.SEARCH, goal=(60.0, 0.0), cleared_epoch=1)
    assert st.setpoint == (60.0, 0.0, 30.0)  # transit in the corridor
    assert "offboard" in st.commands  # requested only after setpoints streamed >= 0.5 s
    assert st.run(0.2, pos=(60.0, 0.0, 30.0), mode="OFFBOARD") == State.SEARCH
    assert st.setpoint == (60.0, 0.0, 20.0)  # sweep at the search altitude
    assert st.run(0.2, role=Role.NONE, goal=None, mission_complete=True, pos=(60.0, 0.0, 20.0)) == State.RETURN
    assert st.setpoint == (60.0, 0.0, 30.0)  # first climb into the corridor where it is
    st.run(0.2, pos=(60.0, 0.0, 30.0))
    assert st.setpoint == (0.0, 0.0, 30.0)  # then home at the corridor altitude
    assert st.run(0.2, pos=(0.5, 0.0, 30.0)) == State.RETURN
    assert st.setpoint == (0.0, 0.0, 4.0)  # offboard descent to the hand-over altitude
    assert st.run(0.2, pos=(0.5, 0.0, 4.5)) == State.LAND and "land" in st.commands
    assert st.run(0.2, mode="AUTO_LAND") == State.LAND
    assert st.run(0.2, landed=True, armed=False) == State.LANDED and st.setpoint is None


def test_nav_failed_emergency_lands_where_it_is() -> None:
    st = flying_search()
    n = len(st.commands)
    assert st.run(0.1, health=Health(Sigma.FAILED, Sigma.NOMINAL, Sigma.NOMINAL)) == State.EMERGENCY_LAND
    assert State.EXECUTE_CONTINGENCY in st.states
    assert "land" in st.commands[n:] and st.setpoint is None


def test_comm_failed_returns_in_own_corridor() -> None:
    st = flying_search(agent=3)
    assert st.run(0.1, health=Health(Sigma.NOMINAL, Sigma.NOMINAL, Sigma.FAILED), pos=(40.0, 0.0, 20.0)) == State.RETURN
    assert st.setpoint == (40.0, 0.0, 35.0)  # 20 + 5*3
    # the FMU's mode lock took over with AUTO_RTL: the companion stops streaming and does not fight it
    st.run(0.5, mode="AUTO_RTL")
    assert st.setpoint is None and st.s.state == State.RETURN
    assert st.run(0.2, landed=True, armed=False) == State.LANDED


def test_prop_degraded_becomes_relay_when_awarded() -> None:
    st = flying_search()
    assert st.run(0.1, health=Health(Sigma.NOMINAL, Sigma.DEGRADED, Sigma.NOMINAL), pos=(41.0, 1.0, 20.0)) == \
        State.EXECUTE_CONTINGENCY
    assert st.setpoint == (41.0, 1.0, 20.0)  # holds while the swarm re-auctions
    assert st.run(0.3, role=Role.RELAY, goal=(10.0, 0.0), cleared_epoch=2) == State.TRANSIT
    assert st.setpoint == (41.0, 1.0, 30.0)  # first up into the corridor where it is
    st.run(0.2, pos=(41.0, 1.0, 30.0))
    assert st.setpoint == (10.0, 0.0, 30.0)  # then across to the relay point
    assert st.run(0.2, pos=(10.0, 0.0, 30.0)) == State.RELAY
    assert st.run(1.0) == State.RELAY  # stays a relay (fail-operational)
    assert st.run(0.2, mission_complete=True, role=Role.NONE, goal=None) == State.RETURN


def test_prop_degraded_without_relay_award_returns() -> None:
    st = flying_search()
    st.run(0.1, health=Health(Sigma.NOMINAL, Sigma.DEGRADED, Sigma.NOMINAL))
    assert st.run(0.5, role=Role.NONE, goal=None, cleared_epoch=2) == State.RETURN
    st2 = flying_search()
    st2.run(0.1, health=Health(Sigma.NOMINAL, Sigma.DEGRADED, Sigma.NOMINAL))
    assert st2.run(2.5) == State.EXECUTE_CONTINGENCY  # no new assignment yet: keeps holding
    assert st2.run(1.0) == State.RETURN  # contingency_wait_s ran out


def test_low_battery_returns_then_lands_during_rtb() -> None:
    st = flying_search()
    assert st.run(0.1, battery=0.2) == State.RETURN
    assert st.run(0.1, battery=0.05) == State.LAND


def test_the_return_threshold_is_bat_crit_thr_and_the_landing_one_bat_emergen_thr() -> None:
    p = FsmParams()
    assert (p.bat_crit_thr, p.bat_emergen_thr) == (0.25, 0.10)
    st = flying_search()
    assert st.run(0.5, battery=0.26) == State.SEARCH
    assert st.run(0.1, battery=0.25) == State.RETURN and st.s.reason == "battery 25%: RTB possible"
    assert st.run(0.5, battery=0.11) == State.RETURN
    assert st.run(0.1, battery=0.10) == State.LAND


def test_an_unknown_or_unusable_charge_returns_and_never_lands_on_it() -> None:
    for bad in (math.nan, -0.1, 1.5):
        st = flying_search()
        assert st.run(0.1, battery=bad) == State.RETURN and st.s.reason == "charge unusable: RTB possible"
        assert st.run(0.5) == State.RETURN  # not a charge known to be low: it flies home
    st = flying_search()
    assert st.run(0.5, battery=None) == State.SEARCH  # none yet, within the grace: no decision
    assert st.run(0.1, battery_unknown=True) == State.RETURN and st.s.reason == "charge unknown: RTB possible"
    assert st.run(0.5) == State.RETURN


def test_the_charge_decided_on_is_the_attested_one_then_the_lower_of_what_is_known() -> None:
    g = SOC_GRACE_S
    # a current attestation is the charge, whatever the gauge says (an F5 gauge stuck high or a low glitch)
    assert decision_charge(10.0, 0.25, (10.0, 0.25), 0.38, 0.0) == (0.25, False)
    assert decision_charge(10.0, 0.25, (10.0, 0.25), 0.05, 0.0) == (0.25, False)
    # stale or unauthenticated (None): the last attested within the grace, then the lower of it and the gauge
    assert decision_charge(10.0 + g, None, (10.0, 0.25), 0.38, 0.0) == (0.25, False)
    assert decision_charge(10.0 + g, None, (10.0, 0.25), 0.20, 0.0) == (0.25, False)
    assert decision_charge(10.1 + g, None, (10.0, 0.25), 0.38, 0.0) == (0.25, False)
    assert decision_charge(10.1 + g, None, (10.0, 0.25), 0.20, 0.0) == (0.20, False)
    assert decision_charge(10.1 + g, None, (10.0, 0.25), None, 0.0) == (0.25, False)
    # never attested: nothing within the grace of the start, then the gauge, then unknown without one
    assert decision_charge(g, None, None, 0.38, 0.0) == (None, False)
    assert decision_charge(g + 0.1, None, None, 0.38, 0.0) == (0.38, False)
    assert decision_charge(g + 0.1, None, None, None, 0.0) == (None, True)
    # what is not a charge (NaN, outside 0..1) is not taken, attested or not
    assert decision_charge(1.0, math.nan, None, 0.4, 0.0) == (None, False)
    assert decision_charge(g + 0.1, 1.01, None, math.nan, 0.0) == (None, True)
    assert decision_charge(g + 0.1, None, (0.0, math.nan), 0.3, 0.0) == (0.3, False)


def test_prop_failed_during_return_lands_immediately() -> None:
    st = flying_search()
    st.run(0.1, health=Health(Sigma.NOMINAL, Sigma.NOMINAL, Sigma.FAILED))
    assert st.run(0.1, health=Health(Sigma.NOMINAL, Sigma.FAILED, Sigma.FAILED)) == State.EMERGENCY_LAND


def test_fmu_imposed_land_is_not_commanded_again() -> None:
    st = flying_search()
    n = len(st.commands)
    assert st.run(0.3, imposed="LAND") == State.EMERGENCY_LAND
    assert "land" not in st.commands[n:]  # the gateway would refuse it: LAND is the FMU's already
