"""PeriodMesh: the lockstep world's medium at mesh-period boundaries (docs/lockstep.md)."""

from __future__ import annotations

import numpy as np
import pytest

from companion.mesh import PeriodMesh, radio_link_model


def test_a_frame_is_delivered_at_the_first_boundary_at_or_after_its_delivery_time() -> None:
    mesh = PeriodMesh(np.random.default_rng(1), 3, link_model=lambda d: (0.0, 0.010))
    mesh.broadcast(0.004, 0, b"a")
    mesh.broadcast(0.004, 1, b"b")
    assert mesh.deliver(0.012) == []  # due at 0.014
    got = mesh.deliver(0.024)
    assert got == [(1, 0.014, b"a"), (2, 0.014, b"a"), (0, 0.014, b"b"), (2, 0.014, b"b")]  # push order
    assert mesh.stats.sent == 2 and mesh.stats.delivered == 4 and mesh.stats.dropped == 0


def test_a_silent_node_neither_sends_nor_hears_and_each_loss_is_counted() -> None:
    mesh = PeriodMesh(np.random.default_rng(1), 3)
    mesh.set_node_loss(2, 1.0)
    mesh.broadcast(0.0, 0, b"x")
    mesh.broadcast(0.0, 2, b"y")
    assert mesh.deliver(1.0) == [(1, 0.0, b"x")]
    assert mesh.stats.dropped == 3


def test_the_same_sequence_gives_the_same_deliveries_and_injected_frames_are_lossless() -> None:
    def fly() -> list[tuple[int, float, bytes]]:
        mesh = PeriodMesh(np.random.default_rng(7), 4, link_model=radio_link_model(range_m=None), extra_loss=0.5)
        for i in range(4):
            mesh.set_position(i, (i * 900.0, 0.0, -20.0))
        for k in range(50):
            mesh.broadcast(k * 0.02, k % 4, bytes([k]))
        mesh.inject(0.5, b"forged", to=[3, 1])
        return mesh.deliver(10.0)

    a = fly()
    assert a == fly() and 0 < len(a) < 50 * 3 + 2
    assert [(dst, data) for dst, _, data in a if data == b"forged"] == [(1, b"forged"), (3, b"forged")]


def test_an_extra_loss_outside_0_1_is_refused() -> None:
    with pytest.raises(ValueError, match="extra_loss"):
        PeriodMesh(np.random.default_rng(0), 2, extra_loss=1.5)
