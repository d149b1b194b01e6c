"""Auction: Eq. 9-10 cost, deterministic winner rule, conflict-free clearing, convergence under loss."""

import math

import numpy as np
import pytest

from companion.auction import (
    INF,
    POS_AGE_MAX_S,
    POS_NAV_ERR_M,
    POS_SPEED_MS,
    POS_TOL_MAX_M,
    SOC_NONE,
    AuctionParams,
    Bid,
    BidChunk,
    Market,
    PeerView,
    Snapshot,
    bids_for,
    charge_allows,
    clear_market,
    cost,
    over_charge,
    penalty,
    position_off,
    position_tolerance_m,
    soc_needed,
)
from companion.fsm import FsmParams
from companion.health import Health, Sigma
from companion.mission import RELAY, SEARCH, MissionSpec, Task, build_mission

P = AuctionParams(w_d=1.0, lambda_deg=50.0)
R = 100.0 * FsmParams().bat_crit_thr  # the bid reserve: the charge the FSM turns home at (25 %)
NOM = Health()
DEG = Health(Sigma.NOMINAL, Sigma.DEGRADED, Sigma.NOMINAL)
FAIL = Health(Sigma.FAILED, Sigma.NOMINAL, Sigma.NOMINAL)
SEARCH_T = Task(0, SEARCH, (30.0, 40.0), 100.0)
RELAY_T = Task(1000, RELAY, (0.0, 0.0), 0.0)


def test_cost_function_eq_9_10() -> None:
    assert cost(P, (0.0, 0.0), NOM, SEARCH_T) == pytest.approx(50.0)
    assert cost(P, (0.0, 0.0), DEG, SEARCH_T) == INF  # priced out of agility tasks
    assert cost(P, (3.0, 4.0), DEG, RELAY_T) == pytest.approx(5.0 + 50.0)  # finite relay penalty
    assert penalty(NOM, RELAY, 50.0) == 0.0
    assert bids_for(3, 1, {0: SEARCH_T, 1000: RELAY_T}, (0, 0), FAIL, 0, P)[0].costs == ()  # FAILED abstains


def _bid_tasks(chunks: list[BidChunk]) -> list[int]:
    return [t for ch in chunks for t, _ in ch.costs]


def test_bids_go_only_as_far_as_the_attested_charge() -> None:
    near, far = Task(0, SEARCH, (50.0, 0.0), 100.0), Task(1, SEARCH, (600.0, 0.0), 100.0)
    tasks = {0: near, 1: far, 1000: RELAY_T}
    assert soc_needed(P, (0.0, 0.0), far) == pytest.approx(P.soc_per_m * 700.0)  # 21 %
    # 40 % attested: 15 % above the reserve carries 500 m, the near sector (150 m) and the relay, not the far one
    assert _bid_tasks(bids_for(0, 1, tasks, (0.0, 0.0), NOM, 0, P, soc_pct=40.0, soc_required=True, soc_reserve_pct=R)) == [0, 1000]
    assert _bid_tasks(bids_for(0, 1, tasks, (0.0, 0.0), NOM, 0, P, soc_pct=96.0, soc_required=True, soc_reserve_pct=R)) == [0, 1, 1000]
    assert _bid_tasks(bids_for(0, 1, tasks, (0.0, 0.0), NOM, 0, P, soc_pct=24.0, soc_required=True, soc_reserve_pct=R)) == []
    # the costs themselves stay Eq. 9-10: the charge decides what is bid, not what it costs
    with_soc = bids_for(0, 1, tasks, (0.0, 0.0), NOM, 0, P, soc_pct=96.0, soc_required=True, soc_reserve_pct=R)
    assert with_soc[0].costs == bids_for(0, 1, tasks, (0.0, 0.0), NOM, 0, P)[0].costs
    # the sweep left counts, not the whole sector: 40 % carries the far sector's last 50 m from nearby
    assert _bid_tasks(bids_for(0, 1, {1: far}, (560.0, 0.0), NOM, 0, P, soc_pct=40.0, soc_required=True, soc_reserve_pct=R,
                               work_left={1: 50.0})) == [1]
    assert _bid_tasks(bids_for(0, 1, {1: far}, (560.0, 0.0), NOM, 0, P, soc_pct=26.0, soc_required=True, soc_reserve_pct=R,
                               work_left={1: 50.0})) == []


def test_without_an_attested_charge_no_new_work_only_what_it_holds() -> None:
    tasks = {0: Task(0, SEARCH, (50.0, 0.0), 100.0), 1: Task(1, SEARCH, (60.0, 0.0), 100.0), 1000: RELAY_T}
    assert _bid_tasks(bids_for(0, 1, tasks, (0.0, 0.0), NOM, 0, P, soc_required=True, soc_reserve_pct=R)) == []
    held = {0: 0, 1: 2, 1000: 3}
    assert _bid_tasks(bids_for(0, 2, tasks, (0.0, 0.0), NOM, 0, P, held=held, soc_required=True, soc_reserve_pct=R)) == [0]
    for bad in (math.nan, math.inf, -1.0, 101.0):  # an impossible charge allows nothing, held or not
        assert not charge_allows(P, (0.0, 0.0), bad, tasks[0], R)
        assert _bid_tasks(bids_for(0, 2, tasks, (0.0, 0.0), NOM, 0, P, held=held, soc_pct=bad, soc_required=True, soc_reserve_pct=R)) == []
    # coordination-only rigs (no FMU, no attestation) bid as before
    assert _bid_tasks(bids_for(0, 1, tasks, (0.0, 0.0), NOM, 0, P)) == [0, 1, 1000]


def test_the_bid_reserve_is_the_charge_the_fsm_turns_home_at_and_fails_closed_without_one() -> None:
    task = Task(0, SEARCH, (50.0, 0.0), 100.0)  # 4.5 % of the pack
    assert charge_allows(P, (0.0, 0.0), 30.0, task, 25.0) and not charge_allows(P, (0.0, 0.0), 30.0, task, 26.0)
    for bad in (math.nan, -1.0, 101.0, math.inf):  # no usable reserve: nothing is allowed
        assert not charge_allows(P, (0.0, 0.0), 90.0, task, bad)
    # bids_for's default reserve (none given) allows no task to an agent that must keep one
    assert _bid_tasks(bids_for(0, 1, {0: task}, (0.0, 0.0), NOM, 0, P, soc_pct=90.0, soc_required=True)) == []


def _bid(agent: int, tasks: dict[int, Task], pos: tuple[float, float], health: Health = NOM) -> Bid:
    chunks = bids_for(agent, 1, tasks, pos, health, 0, P)
    return Bid(agent, {t: c for ch in chunks for t, c in ch.costs}, chunks[0].pos, health, 0)


def test_winner_rule_lowest_cost_ties_by_agent_id() -> None:
    tasks = {0: Task(0, SEARCH, (10.0, 0.0), 10.0)}
    bids = {2: _bid(2, tasks, (0.0, 0.0)), 1: _bid(1, tasks, (20.0, 0.0)), 3: _bid(3, tasks, (25.0, 0.0))}
    a = clear_market(tasks, bids, P, 1)
    assert a.winners() == {0: 1}  # 1 and 2 both at 10 m: the lower id wins; 3 is farther
    bids[3] = _bid(3, tasks, (11.0, 0.0))
    assert clear_market(tasks, bids, P, 1).winners() == {0: 3}


def test_conops_degraded_agent_becomes_relay_and_others_take_its_sectors() -> None:
    m = build_mission(MissionSpec(((20.0, -40.0), (20.0, 40.0), (100.0, 40.0), (100.0, -40.0)), sectors=4,
                                  footprint_m=10.0))
    starts = {0: (25.0, -35.0), 1: (25.0, -15.0), 2: (25.0, 5.0), 3: (25.0, 25.0)}
    bids = {a: _bid(a, m.tasks, p) for a, p in starts.items()}
    nominal = clear_market(m.tasks, bids, P, 1)
    assert sorted(len(b) for b in nominal.bundles.values()) == [1, 1, 1, 1]
    assert set(nominal.winners()) == {0, 1, 2, 3}  # every sector, no relay while all are needed
    bids[3] = _bid(3, m.tasks, starts[3], DEG)
    after = clear_market(m.tasks, bids, P, 2)
    assert after.bundle(3) == (1000,)  # D: relay
    won = [t for a in (0, 1, 2) for t in after.bundle(a)]
    assert sorted(won) == [0, 1, 2, 3]  # healthy agents hold all four sectors, each exactly once
    assert after.digest != nominal.digest


def test_clearing_is_conflict_free_and_close_to_optimum() -> None:
    from scipy.optimize import linear_sum_assignment

    rng = np.random.default_rng(7)
    worst = 1.0
    for _ in range(30):
        n = 8
        tasks = {j: Task(j, SEARCH, tuple(rng.uniform(0, 500, 2)), 100.0) for j in range(n)}
        bids = {a: _bid(a, tasks, tuple(rng.uniform(0, 500, 2))) for a in range(n)}
        a = clear_market(tasks, bids, P, 1)
        w = a.winners()
        assert len(w) == n and len(set(w.values())) == n  # each task one winner, each agent one task
        C = np.array([[bids[i].costs[j] for j in range(n)] for i in range(n)])
        r, c = linear_sum_assignment(C)
        total = sum(bids[ag].costs[t] for t, ag in w.items())
        worst = max(worst, total / C[r, c].sum())
    assert worst < 1.15


def _run_markets(n: int, loss: float, seed: int, health_change_at: float = 1.0,
                 max_t: float = 5.0) -> tuple[list[Market], float]:
    """Logic test: n markets over an in-test broadcast medium dropping messages with `loss`."""
    m = build_mission(MissionSpec(((0.0, 0.0), (0.0, 200.0), (200.0, 200.0), (200.0, 0.0)), sectors=n,
                                  footprint_m=10.0))
    rng = np.random.default_rng(seed)
    markets = [Market(i, m.tasks, P) for i in range(n)]
    pos = {i: (float(i * 10), 0.0) for i in range(n)}
    inbox: dict[int, list] = {i: [] for i in range(n)}
    for mk in markets:
        mk.trigger("start")
    dt, t, agreed_at = 0.02, 0.0, math.inf
    changed = False
    while t < max_t:
        t += dt
        if t >= health_change_at and not changed:
            changed = True
            markets[n - 1].trigger("health")
        for mk in markets:
            h = DEG if changed and mk.agent == n - 1 else NOM
            views = [PeerView(o.agent, o.epoch, o.cleared_epoch, o.digest) for o in markets if o is not mk]
            # peer views arrive like AGENT_STATE: lossy too
            views = [v for v in views if rng.random() >= loss]
            out = mk.step(t, range(n), Snapshot(pos[mk.agent], h, 0), inbox[mk.agent] + views)
            inbox[mk.agent] = []
            for msg in out:
                for o in range(n):
                    if o != mk.agent and rng.random() >= loss:
                        inbox[o].append(msg)
        if changed and math.isinf(agreed_at):
            digests = {(mk.cleared_epoch, mk.digest) for mk in markets}
            last = markets[n - 1].assignment
            if len(digests) == 1 and markets[0].cleared and last is not None and last.epoch >= 2:
                agreed_at = t - health_change_at
    return markets, agreed_at


@pytest.mark.parametrize("loss", [0.0, 0.1, 0.3])
def test_markets_converge_to_one_assignment_under_loss(loss: float) -> None:
    for seed in range(3):
        markets, agreed = _run_markets(8, loss, seed)
        assert agreed < 2.0, f"no agreement (loss {loss}, seed {seed})"
        a = markets[0].assignment
        assert a is not None and all(mk.assignment == a for mk in markets)
        w = a.winners()
        assert len(w) == len(set(w))  # conflict-free
        assert 7 not in [ag for t, ag in w.items() if t < 1000]  # degraded agent holds no search sector
        assert sorted(t for t in w if t < 1000) == list(range(8))  # all sectors still covered


# ------------------------------------------------------------------ the charge rule at the receivers
def test_receivers_refuse_exactly_the_bids_the_bidders_own_charge_rule_forbids() -> None:
    """over_charge on a received chunk: a function of the chunk (position, attested charge it names), the
    mission and the reserve; an honest bid (bids_for with soc_required) is never over, whatever the
    bidder knew of the coverage; one made past the charge is over on exactly the tasks the rule forbade."""
    m = build_mission(MissionSpec(((20.0, -40.0), (20.0, 40.0), (140.0, 40.0), (140.0, -40.0)), 4, footprint_m=10.0))
    centres = m.grid.centres
    seen = set()
    rng = np.random.default_rng(3)
    caught = 0
    for _ in range(200):
        pos = (float(rng.uniform(-50, 200)), float(rng.uniform(-80, 80)))
        soc = float(rng.integers(24, 40))  # near the reserve (25 %), where the rule bites
        # what this bidder knows of the coverage: a random prefix of each sector searched
        entries, work = {}, {}
        for t, task in m.tasks.items():
            if task.kind == SEARCH:
                done = int(rng.integers(0, len(task.cells)))
                entries[t] = centres[task.cells[done]]
                work[t] = task.work_m * (len(task.cells) - done) / len(task.cells)
        honest = bids_for(0, 1, m.tasks, pos, NOM, 0, P, entries, soc_pct=soc, soc_required=True, work_left=work,
                          soc_reserve_pct=R, charge_ref=(7, int(soc)))
        assert all(ch.att_seq == 7 and ch.att_soc == int(soc) for ch in honest)
        assert all(over_charge(P, m.tasks, ch, soc, R, None) == () for ch in honest)
        # the same agent ignoring its charge: every task the rule refused at least task is over, none else
        liar = bids_for(0, 1, m.tasks, pos, NOM, 0, P, entries, work_left=work, charge_ref=(7, int(soc)))
        over = {t for ch in liar for t in over_charge(P, m.tasks, ch, soc, R, None)}
        assert over == {t for t, task in m.tasks.items() if not charge_allows(P, liar[0].pos, soc, task, R)}
        caught += bool(over)
        seen |= {t for ch in honest for t, _ in ch.costs}
    assert 50 < caught < 200 and seen == set(m.tasks)  # the draws hold liars within and past their charge


def test_a_bid_past_the_charge_is_over_and_without_a_charge_only_held_tasks_pass() -> None:
    near, far = Task(0, SEARCH, (50.0, 0.0), 100.0), Task(1, SEARCH, (600.0, 0.0), 100.0)
    tasks = {0: near, 1: far, 1000: RELAY_T}
    liar = bids_for(2, 1, tasks, (0.0, 0.0), NOM, 0, P, charge_ref=(9, 40))  # bids on all three on 40 %
    assert over_charge(P, tasks, liar[0], 40.0, R, None) == (1,)  # 600 m at 0.03 %/m: over the 15 % to spare
    assert over_charge(P, tasks, liar[0], 96.0, R, None) == ()
    for bad in (math.nan, math.inf, -1.0, 101.0):  # an impossible charge or reserve: everything over
        assert over_charge(P, tasks, liar[0], bad, R, None) == (0, 1, 1000)
        assert over_charge(P, tasks, liar[0], 96.0, bad, None) == (0, 1, 1000)
    # no attested charge: only the tasks the bidder held in the last assignment, as its own rule says
    assert over_charge(P, tasks, liar[0], None, R, {0: 2, 1: 3}) == (1, 1000)
    assert over_charge(P, tasks, liar[0], None, R, None) == (0, 1, 1000)
    # a task outside the mission, a position the wire cannot carry: over
    odd = BidChunk(1, 2, 0, 1, ((0, 5.0), (77, 5.0)), (0.0, 0.0), NOM, 0, 9, 96)
    assert over_charge(P, tasks, odd, 96.0, R, None) == (77,)
    lost = BidChunk(1, 2, 0, 1, ((0, 5.0),), (math.nan, 0.0), NOM, 0, 9, 96)
    assert over_charge(P, tasks, lost, 96.0, R, None) == (0,)
    # bids made without an attested charge name none
    assert bids_for(2, 1, tasks, (0.0, 0.0), NOM, 0, P)[0].att_soc == SOC_NONE


def test_a_bids_position_is_judged_against_the_attested_one_within_motion_and_error_and_fails_closed() -> None:
    """position_off: within POS_SPEED_MS x age + POS_NAV_ERR_M of the FMU's position passes, past it is off;
    no attested position, anything non-finite, an age past POS_AGE_MAX_S (or NaN) is off."""
    at = (100.0, -20.0)
    for age in (0.0, 0.25, 1.0, POS_AGE_MAX_S):
        tol = position_tolerance_m(age)
        assert tol == POS_SPEED_MS * age + POS_NAV_ERR_M
        assert not position_off((at[0] + 0.99 * tol, at[1]), at, age)
        assert position_off((at[0], at[1] - 1.01 * tol), at, age)
    assert position_tolerance_m(-0.2) == POS_NAV_ERR_M  # the receiver's clock behind the FMU's: no motion yet
    assert math.isnan(position_tolerance_m(math.nan))
    assert position_off(at, None, 0.1)
    assert position_off(at, at, POS_AGE_MAX_S + 0.01) and position_off(at, at, math.nan)
    for bad in ((math.nan, 0.0), (0.0, math.inf)):
        assert position_off(bad, at, 0.1) and position_off(at, bad, 0.1)


def test_the_charge_is_charged_from_the_attested_position_and_an_honest_bid_is_never_over() -> None:
    """over_charge with the FMU's position: the distance from it, less POS_TOL_MAX_M, whatever the bid says;
    an honest bid (its own rule from where it is, within the tolerance of the attested position) never over."""
    near, far = Task(0, SEARCH, (50.0, 0.0), 100.0), Task(1, SEARCH, (600.0, 0.0), 100.0)
    tasks = {0: near, 1: far}
    # a bid claiming to be at the far task's entry, on 40 %: from there it would fit
    lie = bids_for(2, 1, tasks, (600.0, 0.0), NOM, 0, P, soc_pct=40.0, soc_required=True, soc_reserve_pct=R,
                   charge_ref=(9, 40))
    assert {t for t, _ in lie[0].costs} == {1} and over_charge(P, tasks, lie[0], 40.0, R, None) == ()
    assert over_charge(P, tasks, lie[0], 40.0, R, None, attested=(0.0, 0.0)) == (1,)  # its FMU: 600 m away
    rng = np.random.default_rng(5)
    for _ in range(300):
        at = (float(rng.uniform(-100, 700)), float(rng.uniform(-100, 100)))
        a = float(rng.uniform(0, 2 * math.pi))
        r = POS_TOL_MAX_M * float(rng.uniform(0, 1))
        pos = (at[0] + r * math.cos(a), at[1] + r * math.sin(a))
        soc = float(rng.integers(26, 60))
        honest = bids_for(2, 1, tasks, pos, NOM, 0, P, soc_pct=soc, soc_required=True, soc_reserve_pct=R,
                          charge_ref=(9, int(soc)))
        assert over_charge(P, tasks, honest[0], soc, R, None, attested=at) == ()
