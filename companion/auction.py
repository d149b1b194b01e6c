"""Decentralised task allocation: sealed-bid sequential single-item auction, cleared by every agent.

Paper §IV-C: agent i bids J_ij = w_d·||p_i - p_task_j|| + P(H_i, TaskType_j) (Eq. 9) with the penalty
P of Eq. 10. How the market runs (argued in docs/swarm.md):

- Time is cut into *epochs*. Any agent opens epoch e+1 when something the assignment depends on
  changes for it (its own health vector, a participant lost, a new agent heard, its bundle finished
  with sectors left). An agent that hears of a higher epoch joins it at once.
- In an epoch every live agent broadcasts its sealed bids once (chunks of `SWARM_BID`, re-broadcast
  until every live peer shows that it cleared the epoch). FAILED agents abstain (one empty chunk, so
  that nobody waits for them).
- Once an agent holds the complete bid set of every agent it considers alive, it *clears the market*
  itself with `clear_market`, a deterministic function of (tasks, bids). All agents that hold the same
  bids compute the same assignment: conflict-free by construction (each task has one winner) and
  agreement is visible as an equal `digest` for the epoch. A digest mismatch (two agents cleared with
  different bid sets, e.g. a bid from an agent that died mid-epoch reached only some) opens a new epoch.
- Clearing: (1) search tasks one per agent, lowest (J, agent id, task id) first, then pairwise swaps
  while they lower the total; (2) relay tasks to agents still without a task; (3) remaining search
  tasks one at a time to the agent whose bundle would then finish earliest (marginal cost), ties by id.

- Charge (FHA F5): an agent with an FMU bids on a task only when the state of charge its FMU attests
  (the lower of the gauge and the FMU's own count of the charge drawn; never the vehicle's gauge alone)
  covers the flight to the task and the work left there at SOC_PER_M and still leaves the reserve: the
  FSM's BAT_CRIT_THR, the charge at which it turns home (one parameter, given with the bidder's
  Snapshot). No attested charge: no new work, only what it already holds.
  The charge decides what is bid, not J_ij (Eq. 9-10 stay as the paper has them).
  The bidder's word is not taken for it: every chunk names the attestation its bids were made on (its
  health_seq and the charge in it, `BidChunk.att_seq` / `att_soc`), and every receiver applies the rule to
  it on the same inputs: `over_charge`, charge_allows from the bid's position on that charge, for the
  mission's task (entry and whole sweep: what every agent knows of it alike, unlike the cells searched),
  the swarm's reserve. The bidder applies the same check to its own bids (besides its own, which counts the
  sweep left), so an honest bid is never over. companion.scm_mesh takes the charge only as far as the
  bidder's FMU attested it (companion.claims.AttestedCharges) and puts a bidder over it out of the market.
- Position (trust boundaries): the position a bid is made from (its J_ij and its charge) is not the bidder's
  word either. The attestation it names carries the FMU's own navigation solution (the one it fences on);
  `position_off` refuses a bid farther from it than `position_tolerance_m` (POS_SPEED_MS x the attestation's
  age + POS_NAV_ERR_M: the motion since and the error between the two solutions), and `over_charge` charges
  the distance from the attested position (less the largest tolerance, POS_TOL_MAX_M, so an honest bid,
  whose own rule charges from where it is, is never over). A bid whose position is off puts the bidder out
  of the market like an over-charge (companion.scm_mesh, counter `rejected_position`).

`Market.step(now, alive, snapshot, inbox) -> outgoing` is pure: no clock, no I/O, no randomness.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field, replace

import numpy as np

from companion.health import Health, Sigma
from companion.mission import RELAY, SEARCH, Point, Task
from swarm_proto.attestation import SOC_NOT_AVAILABLE

INF = math.inf
BID_CHUNK = 16  # costs per SWARM_BID frame (dialect array size)
AWARD_CHUNK = 20  # tasks per SWARM_AWARD frame
UNASSIGNED = 255
SOC_NONE = SOC_NOT_AVAILABLE  # BidChunk.att_soc of bids made without an attested charge


@dataclass(frozen=True)
class AuctionParams:
    w_d: float = 1.0  # distance weight of Eq. 9 (cost per metre)
    # LAMBDA_DEG (Eq. 10): a degraded agent at the relay point (J = 20) keeps it against healthy agents
    # farther than 20 m, so an idle healthy agent does not fly over to take the role it cannot improve.
    lambda_deg: float = 20.0
    w_work: float = 1.0  # weight of a sector's sweep length in the bundle load (stage 3)
    # Planner term beside Eq. 9: taking a task another agent held in the last assignment costs this
    # much more (metres of w_d·distance), so a re-auction does not swap two sweeping agents' sectors
    # for a few metres' gain; the holder, when it can still bid, keeps its task.
    reassign_penalty: float = 30.0
    rebroadcast_s: float = 0.02  # re-send bids/award while some live peer has not agreed
    # Energy (FHA F5, "Charge" in the module doc): an agent bids on a task only when its *attested* state of
    # charge (the FMU's, never the vehicle's gauge) carries it to the task and through the work left with the
    # reserve to spare: the charge at which the FSM turns home (FsmParams.bat_crit_thr, in the Snapshot).
    soc_per_m: float = 0.03  # % of the pack per metre flown: ~72 A at 5 m/s from 16 Ah is 0.025 %/m, +20 %
    mismatch_backoff_s: float = 0.25  # at most one mismatch-triggered epoch per this interval


def f32(x: float) -> float:
    """Round to what a float field on the wire carries, so own and received bids compare equal."""
    return float(np.float32(x))


def penalty(health: Health, kind: int, lambda_deg: float) -> float:
    """P(H_i, TaskType_j), Eq. 10. FAILED agents do not bid at all (see `bids_for`)."""
    if health.nominal:
        return 0.0
    if kind == SEARCH:
        return INF
    return lambda_deg


def cost(params: AuctionParams, pos: Point, health: Health, task: Task) -> float:
    """J_ij of Eq. 9."""
    p = penalty(health, task.kind, params.lambda_deg)
    if p == INF:
        return INF
    return params.w_d * math.dist(pos, task.entry) + p


def can_bid(health: Health) -> bool:
    return health.worst != Sigma.FAILED


def soc_needed(params: AuctionParams, pos: Point, task: Task) -> float:
    """The charge (% of the pack) task j takes from p_i: the flight to its entry and its work."""
    return params.soc_per_m * (math.dist(pos, task.entry) + task.work_m)


def charge_allows(params: AuctionParams, pos: Point, soc_pct: float | None, task: Task, reserve_pct: float) -> bool:
    """True when `soc_pct` (the attested state of charge, %) covers `soc_needed` and leaves `reserve_pct`
    (the FSM's BAT_CRIT_THR, %). An unknown or impossible charge or reserve (None, non-finite, outside
    0..100) allows nothing: fail closed."""
    if soc_pct is None or not 0.0 <= soc_pct <= 100.0 or not 0.0 <= reserve_pct <= 100.0:  # NaN fails too
        return False
    return soc_pct - soc_needed(params, pos, task) >= reserve_pct


# A bid's position against its FMU's (module doc, "Position").
POS_SPEED_MS = 15.0  # fastest horizontal motion: the gateway's GW_V_MAX (12 m/s, fmu_gateway.gateway) + 25 % (gusts, overshoot)
# Between the bid's position (the autopilot's GLOBAL_POSITION_INT from the mission origin) and the FMU's NAV
# placed by the agent's home in the mission (home set from GNSS, the flat-earth frame, cm quantisation).
POS_NAV_ERR_M = 3.0
POS_AGE_MAX_S = 1.5  # the oldest attestation a bid is judged on (companion.claims: 1 s + CHARGE_AGE_SLACK_S)


def position_tolerance_m(age_s: float) -> float:
    """How far from the position its FMU attested `age_s` ago a bidder can be: POS_SPEED_MS x age +
    POS_NAV_ERR_M (a negative age, the receiver's clock behind the FMU's, counts as 0); NaN for NaN."""
    return POS_SPEED_MS * max(0.0, age_s) + POS_NAV_ERR_M if not math.isnan(age_s) else math.nan


POS_TOL_MAX_M = position_tolerance_m(POS_AGE_MAX_S)


def position_off(pos: Point, attested: Point | None, age_s: float) -> bool:
    """True when a bid's position `pos` is farther from the `attested` one (the FMU's, in the mission frame)
    than `position_tolerance_m(age_s)`. Fail closed: no attested position, anything non-finite, an age past
    POS_AGE_MAX_S is off."""
    if attested is None or not (age_s <= POS_AGE_MAX_S) or not all(math.isfinite(v) for v in (*pos, *attested)):
        return True
    return not math.dist(pos, attested) <= position_tolerance_m(age_s)


def _charged_from(attested: Point, task: Task) -> Point:
    """Where the charge of a bid is charged from: the attested position moved POS_TOL_MAX_M towards the
    task's entry (onto it when nearer), so the distance charged is max(0, dist - POS_TOL_MAX_M)."""
    d = math.dist(attested, task.entry)
    if d <= POS_TOL_MAX_M:
        return task.entry
    k = POS_TOL_MAX_M / d
    return (attested[0] + k * (task.entry[0] - attested[0]), attested[1] + k * (task.entry[1] - attested[1]))


def over_charge(params: AuctionParams, tasks: Mapping[int, Task], chunk: BidChunk, soc_pct: float | None,
                reserve_pct: float, held: Mapping[int, int] | None, attested: Point | None = None) -> tuple[int, ...]:
    """The tasks of a peer's bid chunk that the charge rule forbade: those `charge_allows` refuses on `soc_pct`
    (the charge its FMU attested, as the chunk names it) from the position its FMU attested (`attested`, the
    mission frame; less POS_TOL_MAX_M, `_charged_from`; None: the chunk's own position, coordination-only
    rigs), for the mission's task (its entry, its whole sweep), with `reserve_pct` (the swarm's BAT_CRIT_THR)
    to spare; with no attested charge (None) every task it did not hold in `held` (the last assignment). A task
    id outside the mission is over too. A function of the chunk, the attestation it names and what every agent
    shares (the mission, the parameters): every receiver gets the same answer; `bids_for` applies the rule
    from the bidder's own position, within POS_TOL_MAX_M of the attested one, so no honest bid is over."""
    out = []
    for t, _ in chunk.costs:
        task = tasks.get(t)
        if task is None:
            out.append(t)
        elif soc_pct is None:
            if held is None or held.get(t) != chunk.agent:
                out.append(t)
        elif not charge_allows(params, chunk.pos if attested is None else _charged_from(attested, task), soc_pct,
                               task, reserve_pct):
            out.append(t)
    return tuple(out)


# ------------------------------------------------------------------------------------ messages
@dataclass(frozen=True)
class BidChunk:
    epoch: int
    agent: int
    chunk: int
    n_chunks: int
    costs: tuple[tuple[int, float], ...]  # (task id, J)
    pos: Point
    health: Health
    completed: int  # sectors the bidder knows to be fully searched (bitmask)
    att_seq: int = 0  # health_seq of the FMU attestation whose charge the bids were made on
    att_soc: int = SOC_NONE  # the charge (%) in it; SOC_NONE: made without one


@dataclass(frozen=True)
class AwardChunk:
    epoch: int
    agent: int
    digest: int
    participants: int  # bitmask of agents
    chunk: int
    n_chunks: int
    winners: tuple[tuple[int, int], ...]  # (task id, agent)


@dataclass(frozen=True)
class PeerView:
    """What a peer said of its market state (from SWARM_AGENT_STATE or SWARM_AWARD)."""

    agent: int
    epoch: int
    cleared_epoch: int
    digest: int


@dataclass(frozen=True)
class Bid:
    agent: int
    costs: Mapping[int, float]
    pos: Point
    health: Health
    completed: int


@dataclass(frozen=True)
class Assignment:
    epoch: int
    bundles: Mapping[int, tuple[int, ...]]  # agent -> ordered task ids (empty tuple = no task)
    participants: frozenset[int]
    digest: int

    def bundle(self, agent: int) -> tuple[int, ...]:
        return tuple(self.bundles.get(agent, ()))

    def winners(self) -> dict[int, int]:
        return {t: a for a, b in self.bundles.items() for t in b}


def assignment_digest(epoch: int, bundles: Mapping[int, tuple[int, ...]]) -> int:
    text = repr((epoch, sorted((a, tuple(b)) for a, b in bundles.items())))
    return (zlib.crc32(text.encode()) & 0xFFFFFFFF) or 1  # 0 means "none" on the wire


# ------------------------------------------------------------------------------------ clearing
TIE_COST = 0.01  # cost added per agent rank, so equal bids go to the lower agent id (< 1 cm of w_d·distance)


def _stage1(agents: list[int], tasks: list[int], J: dict[int, dict[int, float]]) -> dict[int, int]:
    """One search task per agent, minimum total cost: Bertsekas' auction (forward, Gauss-Seidel, with
    epsilon scaling) over the sealed bids. Agents take turns in id order; each bids for its best task
    (ties: lowest task id) raising the price by its margin over the second best + eps; a task goes to
    the highest bid. With eps_final the result is within K·eps_final of the optimum; TIE_COST per
    agent rank makes equal bids go to the lower id. Infeasible pairs (J = inf) never win."""
    if not agents or not tasks:
        return {}
    k = max(len(agents), len(tasks))
    finite = [J[a][t] for a in agents for t in tasks if J[a].get(t, INF) < INF]
    if not finite:
        return {}
    big_u = 10.0 * (max(finite) + 1.0) + 1.0  # worse than any real task, better than impossible
    big_inf = 1000.0 * big_u
    # benefit[i][j]: rows are agents (padded with dummy agents), columns tasks (padded with "none")
    benefit = [[0.0] * k for _ in range(k)]
    for i in range(k):
        for j in range(k):
            if i < len(agents) and j < len(tasks):
                c = J[agents[i]].get(tasks[j], INF)
                benefit[i][j] = -(c + TIE_COST * i) if c < INF else -big_inf
            elif i < len(agents):
                benefit[i][j] = -big_u  # agent left without a task
    owner = _forward_auction(benefit, k)
    got = {}
    for j, row in enumerate(owner):
        if row is not None and row < len(agents) and j < len(tasks) and J[agents[row]].get(tasks[j], INF) < INF:
            got[agents[row]] = tasks[j]
    return got


def _forward_auction(benefit: list[list[float]], k: int) -> list[int | None]:
    span = max(max(r) for r in benefit) - min(min(r) for r in benefit)
    eps_final = 1e-4 / k
    eps = max(span / 8.0, eps_final)
    prices = [0.0] * k
    owner: list[int | None] = [None] * k
    while True:
        owner = [None] * k
        assigned: list[int | None] = [None] * k
        queue = list(range(k))
        for _ in range(200_000):  # bounded; eps scaling keeps the real count to a few hundred
            if not queue:
                break
            i = queue.pop(0)
            row = benefit[i]
            best_j, best_v, second_v = 0, -math.inf, -math.inf
            for j in range(k):
                v = row[j] - prices[j]
                if v > best_v:
                    best_j, second_v, best_v = j, best_v, v
                elif v > second_v:
                    second_v = v
            if second_v == -math.inf:
                second_v = best_v
            prices[best_j] += best_v - second_v + eps
            prev = owner[best_j]
            owner[best_j] = i
            assigned[i] = best_j
            if prev is not None:
                assigned[prev] = None
                queue.append(prev)
        if eps <= eps_final:
            return owner
        eps = max(eps / 6.0, eps_final)


def clear_market(tasks: Mapping[int, Task], bids: Mapping[int, Bid], params: AuctionParams, epoch: int) -> Assignment:
    """The deterministic result of one epoch's market (same inputs -> same assignment, everywhere)."""
    completed = 0
    for b in bids.values():
        completed |= b.completed
    open_search = sorted(t for t, task in tasks.items() if task.kind == SEARCH and not (completed >> t) & 1)
    relays = sorted(t for t, task in tasks.items() if task.kind == RELAY)
    bidders = sorted(a for a, b in bids.items() if b.costs)
    J = {a: dict(bids[a].costs) for a in bidders}
    first = _stage1(bidders, open_search, J)
    bundles: dict[int, list[int]] = {a: [] for a in sorted(bids)}
    for a, t in first.items():
        bundles[a].append(t)
    # Stage 2: relay tasks to agents that hold nothing yet (degraded ones price in LAMBDA_DEG).
    free = [a for a in bidders if not bundles[a]]
    for c, a, t in sorted((J[a].get(t, INF), a, t) for a in free for t in relays):
        if c < INF and not bundles[a] and all(t not in b for b in bundles.values()):
            bundles[a].append(t)
    # Stage 3: leftover search tasks, each to the agent whose bundle then ends soonest.
    load: dict[int, float] = {}
    end: dict[int, Point] = {}
    for a, t in first.items():
        load[a] = J[a][t] + params.w_work * tasks[t].work_m
        end[a] = tasks[t].end
    left = [t for t in open_search if t not in first.values()]
    while left:
        best: tuple[float, int, int] | None = None
        for a in sorted(load):
            for t in left:
                if J[a].get(t, INF) == INF:
                    continue
                c = load[a] + params.w_d * math.dist(end[a], tasks[t].entry) + params.w_work * tasks[t].work_m
                if best is None or (c, a, t) < best:
                    best = (c, a, t)
        if best is None:
            break  # nobody able: the rest stays unassigned (reported as orphaned by the checks)
        c, a, t = best
        bundles[a].append(t)
        load[a], end[a] = c, tasks[t].end
        left.remove(t)
    frozen = {a: tuple(b) for a, b in bundles.items()}
    return Assignment(epoch, frozen, frozenset(bids), assignment_digest(epoch, frozen))


def bids_for(agent: int, epoch: int, tasks: Mapping[int, Task], pos: Point, health: Health, completed: int,
             params: AuctionParams, entries: Mapping[int, Point] | None = None, able: bool = True,
             held: Mapping[int, int] | None = None, soc_pct: float | None = None, soc_required: bool = False,
             work_left: Mapping[int, float] | None = None, soc_reserve_pct: float = math.nan,
             charge_ref: tuple[int, int] | None = None) -> list[BidChunk]:
    """This agent's sealed bids for an epoch, chunked as they go on the wire (float32 rounded).

    `entries` moves a task's p_task_j to where its work resumes as this agent knows it (the next
    unsearched cell of a half-swept sector), so the agent already sweeping it is the cheapest; `work_left`
    is the sweep left there (m), for the charge it takes.
    `able=False` abstains whatever the health says (the FMU imposes RTB or LAND: no task can be flown).
    `held` (task -> agent of the last assignment) adds `reassign_penalty` to tasks someone else held.
    `soc_required` (the agent has an FMU): only tasks `charge_allows` on the attested `soc_pct` with
    `soc_reserve_pct` (its BAT_CRIT_THR, %; NaN, the default, allows none) to spare, both as this agent
    knows the task (where it resumes, the sweep left) and as its peers judge it (`over_charge`: the
    mission's entry and whole sweep, all they share of it); with no attested
    charge (None) no new work, only the tasks this agent held in the last assignment. `charge_ref`: the
    (health_seq, SoC %) of the attestation `soc_pct` came from, carried in every chunk for the receivers'
    check (None: SOC_NONE)."""
    pos32 = (f32(pos[0]), f32(pos[1]))
    costs: list[tuple[int, float]] = []
    if able and can_bid(health):
        for t in sorted(tasks):
            task = tasks[t]
            if soc_required and soc_pct is not None and not charge_allows(params, pos32, soc_pct, task, soc_reserve_pct):
                continue  # the rule its peers judge the bid by (over_charge): the task's entry and whole sweep
            if entries is not None and t in entries:
                task = replace(task, entry=entries[t])
            if work_left is not None and t in work_left:
                task = replace(task, work_m=work_left[t])
            if soc_required and not (charge_allows(params, pos32, soc_pct, task, soc_reserve_pct) if soc_pct is not None
                                     else held is not None and held.get(t) == agent):
                continue
            c = cost(params, pos32, health, task)
            if held is not None and held.get(t, agent) != agent:
                c += params.reassign_penalty
            if c < INF:
                costs.append((t, f32(c)))
    parts = [costs[i : i + BID_CHUNK] for i in range(0, len(costs), BID_CHUNK)] or [[]]
    seq, soc = charge_ref if charge_ref is not None else (0, SOC_NONE)
    return [BidChunk(epoch, agent, k, len(parts), tuple(p), pos32, health, completed, seq, soc)
            for k, p in enumerate(parts)]


def award_chunks(agent: int, a: Assignment) -> list[AwardChunk]:
    items = sorted(a.winners().items())
    parts = [items[i : i + AWARD_CHUNK] for i in range(0, len(items), AWARD_CHUNK)] or [[]]
    mask = sum(1 << p for p in a.participants if p < 64)
    return [AwardChunk(a.epoch, agent, a.digest, mask, k, len(parts), tuple(p)) for k, p in enumerate(parts)]


# ------------------------------------------------------------------------------------ market
@dataclass(frozen=True)
class Snapshot:
    """What the local agent contributes to a bid: where it is, its health, what it knows is done."""

    pos: Point
    health: Health
    completed: int
    entries: Mapping[int, Point] | None = None  # where each task's work resumes (see bids_for)
    able: bool = True  # False: abstain (the FMU has taken the vehicle home or down)
    soc_pct: float | None = None  # the FMU-attested state of charge, %; None: none attested (see bids_for)
    soc_required: bool = False  # True: bid only within the attested charge (every agent with an FMU)
    work_left: Mapping[int, float] | None = None  # sweep left per task from its entry, m (see bids_for)
    soc_reserve_pct: float = math.nan  # the charge its FSM turns home at (BAT_CRIT_THR, %): kept by every bid
    charge_ref: tuple[int, int] | None = None  # (health_seq, SoC %) of the attestation soc_pct is from (bids_for)


@dataclass
class MarketStats:
    epochs_opened: int = 0  # epochs this agent opened itself
    epochs_joined: int = 0
    clearings: int = 0
    mismatches: int = 0
    bids_ignored: int = 0  # stale, duplicate or inconsistent bid chunks


@dataclass
class Market:
    """One agent's side of the market. Drive it with `step`; read `assignment`, `epoch`, `digest`."""

    agent: int
    tasks: Mapping[int, Task]
    params: AuctionParams = field(default_factory=AuctionParams)
    epoch: int = 0
    assignment: Assignment | None = None
    stats: MarketStats = field(default_factory=MarketStats)
    events: list[dict[str, object]] = field(default_factory=list)  # drained by the caller
    _chunks: dict[int, dict[int, BidChunk]] = field(default_factory=dict)  # agent -> chunk -> bid
    _peers: dict[int, PeerView] = field(default_factory=dict)
    _trigger: str | None = None
    _last_send: float = -math.inf
    _last_mismatch: float = -math.inf
    _mine: list[BidChunk] = field(default_factory=list)
    _pending: dict[int, list[BidChunk]] = field(default_factory=dict)  # bids of epochs not joined yet

    @property
    def digest(self) -> int:
        return self.assignment.digest if self.assignment else 0

    @property
    def cleared_epoch(self) -> int:
        return self.assignment.epoch if self.assignment else 0

    @property
    def cleared(self) -> bool:
        return self.assignment is not None and self.assignment.epoch == self.epoch

    def trigger(self, reason: str) -> None:
        """Ask for a new epoch at the next step (first reason wins for the event log)."""
        self._trigger = self._trigger or reason

    # ---------------------------------------------------------------- one step
    def step(self, now: float, alive: Iterable[int], snap: Snapshot | Callable[[], Snapshot],
             inbox: Iterable[BidChunk | AwardChunk | PeerView]) -> list[BidChunk | AwardChunk]:
        """`snap` may be a callable: it is then evaluated only when this step opens or joins an epoch."""
        live = set(alive) | {self.agent}
        out: list[BidChunk | AwardChunk] = []
        for m in inbox:
            self._receive(m)
        self._roster_triggers(live)
        highest = max([self.epoch] + [p.epoch for p in self._peers.values()])
        if highest > self.epoch:
            # A newer epoch also answers any trigger of ours: our bids in it carry a fresh snapshot.
            self._open(now, highest, snap, self._trigger or "joined", opened=False)
            out.extend(self._mine)
        elif self._trigger is not None:
            self._open(now, highest + 1, snap, self._trigger, opened=True)
            out.extend(self._mine)
        if self.epoch == 0:
            return out
        if not self.cleared and self._complete_bidders() >= live:
            self._clear(now)
            out.extend(award_chunks(self.agent, self.assignment))  # type: ignore[arg-type]
            self._last_send = now
        self._check_mismatch(now, live)
        if not out and now - self._last_send >= self.params.rebroadcast_s and not self._agreed(live):
            out.extend(self._mine)
            if self.cleared:
                out.extend(award_chunks(self.agent, self.assignment))  # type: ignore[arg-type]
            self._last_send = now
        return out

    def _receive(self, m: BidChunk | AwardChunk | PeerView) -> None:
        if m.agent == self.agent:
            return
        if isinstance(m, BidChunk):
            self._note_peer(PeerView(m.agent, m.epoch, self._peer(m.agent).cleared_epoch, self._peer(m.agent).digest))
            if m.epoch < self.epoch or m.chunk >= m.n_chunks:
                self.stats.bids_ignored += 1
                return
            if m.epoch > self.epoch:
                self._pending.setdefault(m.epoch, []).append(m)
                return
            self._store(m)
        elif isinstance(m, AwardChunk):
            self._note_peer(PeerView(m.agent, m.epoch, m.epoch, m.digest))
        else:
            self._note_peer(m)

    def _store(self, m: BidChunk) -> None:
        held = self._chunks.setdefault(m.agent, {})
        prev = held.get(m.chunk)
        if prev is not None:
            self.stats.bids_ignored += prev != m  # a sealed bid is not revised within its epoch
            return
        if held and next(iter(held.values())).n_chunks != m.n_chunks:
            self.stats.bids_ignored += 1
            return
        held[m.chunk] = m

    def _peer(self, agent: int) -> PeerView:
        p = self._peers.get(agent)  # not .get(agent, PeerView(...)): that builds the default on every call
        return p if p is not None else PeerView(agent, 0, 0, 0)

    def _note_peer(self, v: PeerView) -> None:
        old = self._peer(v.agent)
        if (v.epoch, v.cleared_epoch) >= (old.epoch, old.cleared_epoch):
            self._peers[v.agent] = v

    def _roster_triggers(self, live: set[int]) -> None:
        if not self.cleared or self.assignment is None:
            return
        lost = sorted(self.assignment.participants - live)
        joined = sorted(live - self.assignment.participants)
        if lost:
            self.trigger(f"lost {lost}")
        elif joined:
            self.trigger(f"joined {joined}")

    def _open(self, now: float, epoch: int, snap: Snapshot | Callable[[], Snapshot], reason: str,
              opened: bool) -> None:
        if callable(snap):
            snap = snap()
        self.epoch = epoch
        self._trigger = None
        self._chunks = {}
        for e in [e for e in self._pending if e <= epoch]:
            for m in self._pending.pop(e):
                if e == epoch:
                    self._store(m)
        held = self.assignment.winners() if self.assignment is not None else None
        self._mine = bids_for(self.agent, epoch, self.tasks, snap.pos, snap.health, snap.completed, self.params,
                              snap.entries, snap.able, held, snap.soc_pct, snap.soc_required, snap.work_left,
                              snap.soc_reserve_pct, snap.charge_ref)
        for m in self._mine:
            self._store_own(m)
        self._last_send = now
        if opened:
            self.stats.epochs_opened += 1
        else:
            self.stats.epochs_joined += 1
        self.events.append({"event": "auction", "epoch": epoch, "reason": reason, "opened": opened})

    def _store_own(self, m: BidChunk) -> None:
        self._chunks.setdefault(self.agent, {})[m.chunk] = m

    def _complete_bidders(self) -> set[int]:
        return {a for a, ch in self._chunks.items() if ch and len(ch) == next(iter(ch.values())).n_chunks}

    def _bids(self) -> dict[int, Bid]:
        out = {}
        for a in sorted(self._complete_bidders()):
            ch = self._chunks[a]
            head = ch[0]
            costs = {t: c for k in sorted(ch) for t, c in ch[k].costs}
            out[a] = Bid(a, costs, head.pos, head.health, head.completed)
        return out

    def _clear(self, now: float) -> None:
        self.assignment = clear_market(self.tasks, self._bids(), self.params, self.epoch)
        self.stats.clearings += 1
        self.events.append({
            "event": "award", "epoch": self.epoch, "digest": self.assignment.digest,
            "bundle": list(self.assignment.bundle(self.agent)),
            "participants": sorted(self.assignment.participants),
        })

    def _agreed(self, live: set[int]) -> bool:
        if not self.cleared:
            return False
        return all(
            self._peer(a).cleared_epoch == self.epoch and self._peer(a).digest == self.digest
            for a in live if a != self.agent
        )

    def _check_mismatch(self, now: float, live: set[int]) -> None:
        if not self.cleared or now - self._last_mismatch < self.params.mismatch_backoff_s:
            return
        for a in sorted(live - {self.agent}):
            p = self._peer(a)
            if p.cleared_epoch == self.epoch and p.digest not in (0, self.digest):
                self.stats.mismatches += 1
                self._last_mismatch = now
                self.trigger(f"digest mismatch with {a}")
                return

    def agreed_with(self, live: Iterable[int]) -> bool:
        """True when every agent in `live` reported this agent's epoch and digest."""
        return self._agreed(set(live) | {self.agent})
