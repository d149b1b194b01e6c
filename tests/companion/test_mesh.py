"""Mesh transports: LockstepMesh loss/delay/determinism, UDP peer-to-peer on loopback, URL parsing."""

import os
import time

import numpy as np
import pytest

from companion.dialect import load_dialect
from companion.mesh import LockstepMesh, UdpMeshLink, open_mesh_link, radio_link_model
from sitl_core.links import LinkError
from sitl_core.mav import MavEndpoint


def _mesh(seed: int, loss: float, model=None) -> tuple[LockstepMesh, list[float]]:
    t = [0.0]
    return LockstepMesh(np.random.default_rng(seed), lambda: t[0], model, extra_loss=loss), t


def test_lockstep_loss_rate_delay_and_determinism() -> None:
    def run(seed: int) -> list[int]:
        mesh, t = _mesh(seed, 0.3, lambda d: (0.0, 0.05))
        a, b = mesh.attach(0), mesh.attach(1)
        got = []
        for i in range(2000):
            a.send(bytes([i % 256]))
            t[0] += 0.01
            got += [x[0] for x in b.recv()]
        return got

    r1 = run(1)
    assert r1 == run(1) and r1 != run(2)
    assert 0.65 < len(r1) / 2000 < 0.75  # 30 % loss
    mesh, t = _mesh(1, 0.0, lambda d: (0.0, 0.05))
    a, b = mesh.attach(0), mesh.attach(1)
    a.send(b"x")
    t[0] = 0.049
    assert b.recv() == []
    t[0] = 0.05
    assert b.recv() == [b"x"] and a.recv() == []  # a sender does not hear itself


def test_lockstep_range_from_positions_and_node_loss() -> None:
    model = radio_link_model(range_m=500.0)
    mesh, t = _mesh(1, 0.0, model)
    a, b, c = mesh.attach(0), mesh.attach(1), mesh.attach(2)
    mesh.set_position(0, (0, 0, -20))
    mesh.set_position(1, (100, 0, -20))
    mesh.set_position(2, (900, 0, -20))
    for _ in range(100):
        a.send(b"hello")
    t[0] = 1.0
    assert len(b.recv()) > 95 and c.recv() == []  # c is out of range
    mesh.set_node_loss(0, 1.0)
    a.send(b"gone")
    t[0] = 2.0
    assert b.recv() == []


def test_signed_mesh_frames_between_udp_peers_on_loopback() -> None:
    d = load_dialect()
    key = os.urandom(32)
    la = UdpMeshLink(0, [])
    lb = UdpMeshLink(0, [la.local_port])
    la.peers = [("127.0.0.1", lb.local_port)]
    try:
        clock = time.time
        ea = MavEndpoint(la, 1, 191, dialect=d, key=key, clock=clock)
        eb = MavEndpoint(lb, 2, 191, dialect=d, key=key, clock=clock)
        ea.send(ea.mav.swarm_target_report_encode(1, 2.0, 3.0, 0.5, 7, 0))
        got = []
        for _ in range(100):
            got += eb.recv()
            if got:
                break
            time.sleep(0.01)
        assert got and got[0].target_id == 7
    finally:
        la.close()
        lb.close()


def test_mesh_urls() -> None:
    with pytest.raises(LinkError):
        open_mesh_link("udp://10.0.0.1:5000?peers=5001")  # not loopback
    with pytest.raises(LinkError):
        open_mesh_link("tcp://127.0.0.1:5000")
    link = open_mesh_link("udp://127.0.0.1:0?peers=5001,5002")
    assert isinstance(link, UdpMeshLink) and [p for _, p in link.peers] == [5001, 5002]
    link.close()
