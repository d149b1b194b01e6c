"""Market messages <-> mesh dialect frames. Decoding checks what a signature cannot: that the frame's
agent id is its sender's, that counts and indices are in range. A frame that fails is refused (counted
by the coordinator as `inconsistent`), never half-used."""

from __future__ import annotations

import math
from typing import Any

from companion.auction import SOC_NONE, AwardChunk, BidChunk, PeerView
from companion.health import Health, Sigma
from swarm_proto.errors import SwarmError

NO_TASK = 65535


class WireError(SwarmError, ValueError):
    """A mesh frame whose content contradicts itself or its sender."""


def _sigma(v: int) -> Sigma:
    if v not in (0, 1, 2):
        raise WireError(f"sigma {v} out of range")
    return Sigma(v)


def _check_sender(msg: Any, sysid_of: Any) -> None:
    if sysid_of(int(msg.agent_id)) != msg.get_srcSystem():
        raise WireError(f"agent {msg.agent_id} sent from sysid {msg.get_srcSystem()}")


def encode_bid(mav: Any, b: BidChunk) -> Any:
    ids = [t for t, _ in b.costs] + [NO_TASK] * (16 - len(b.costs))
    costs = [c for _, c in b.costs] + [math.inf] * (16 - len(b.costs))
    h = b.health
    return mav.swarm_bid_encode(
        b.completed, b.epoch, b.pos[0], b.pos[1], costs, ids, b.agent, int(h.nav), int(h.prop), int(h.comm),
        b.chunk, b.n_chunks, len(b.costs), b.att_seq, b.att_soc,
    )


def decode_bid(msg: Any, sysid_of: Any) -> BidChunk:
    _check_sender(msg, sysid_of)
    n = int(msg.count)
    if n > 16 or msg.n_chunks < 1 or msg.chunk >= msg.n_chunks:
        raise WireError("bid chunk counts out of range")
    costs = tuple((int(msg.task_ids[i]), float(msg.cost[i])) for i in range(n))
    if any(math.isnan(c) or c < 0 for _, c in costs):
        raise WireError("bid cost is NaN or negative")
    health = Health(_sigma(msg.sigma_nav), _sigma(msg.sigma_prop), _sigma(msg.sigma_comm))
    soc = int(msg.att_soc)
    if soc > 100 and soc != SOC_NONE:
        raise WireError(f"bid charge {soc} % out of range")
    return BidChunk(int(msg.epoch), int(msg.agent_id), int(msg.chunk), int(msg.n_chunks), costs,
                    (float(msg.x), float(msg.y)), health, int(msg.completed), int(msg.att_seq), soc)


def encode_award(mav: Any, a: AwardChunk) -> Any:
    ids = [t for t, _ in a.winners] + [NO_TASK] * (20 - len(a.winners))
    win = [w for _, w in a.winners] + [255] * (20 - len(a.winners))
    return mav.swarm_award_encode(a.participants, a.epoch, a.digest, ids, win, a.agent, a.chunk, a.n_chunks,
                                  len(a.winners))


def decode_award(msg: Any, sysid_of: Any) -> AwardChunk:
    _check_sender(msg, sysid_of)
    n = int(msg.count)
    if n > 20 or msg.n_chunks < 1 or msg.chunk >= msg.n_chunks:
        raise WireError("award chunk counts out of range")
    winners = tuple((int(msg.task_ids[i]), int(msg.winners[i])) for i in range(n))
    return AwardChunk(int(msg.epoch), int(msg.agent_id), int(msg.digest), int(msg.participants), int(msg.chunk),
                      int(msg.n_chunks), winners)


def peer_view(msg: Any) -> PeerView:
    return PeerView(int(msg.agent_id), int(msg.epoch), int(msg.cleared_epoch), int(msg.digest))


def state_health(msg: Any) -> Health:
    return Health(_sigma(msg.sigma_nav), _sigma(msg.sigma_prop), _sigma(msg.sigma_comm))
