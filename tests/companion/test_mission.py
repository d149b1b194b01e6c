"""Mission geometry: cells cover the polygon without overlap, sectors partition the cells, lawnmower."""

import math

import numpy as np

from companion.mission import (
    RELAY,
    SEARCH,
    CoverageMap,
    MissionSpec,
    Target,
    build_mission,
    detect,
    detection_probability,
    point_in_polygon,
)

SQUARE = ((20.0, -40.0), (20.0, 40.0), (100.0, 40.0), (100.0, -40.0))
L_SHAPE = ((0.0, 0.0), (0.0, 120.0), (40.0, 120.0), (40.0, 50.0), (110.0, 50.0), (110.0, 0.0))


def test_square_area_is_covered_exactly() -> None:
    m = build_mission(MissionSpec(SQUARE, sectors=4, footprint_m=10.0))
    assert m.cells_total == 64
    assert sorted(len(s) for s in m.sector_cells) == [16, 16, 16, 16]
    # every point inside the square falls into exactly one cell (grid cells are disjoint squares)
    rng = np.random.default_rng(1)
    for n, e in rng.uniform((20, -40), (100, 40), size=(500, 2)):
        assert m.grid.index_at(n, e) is not None


def test_sectors_partition_cells_and_paths_are_lawnmowers() -> None:
    m = build_mission(MissionSpec(L_SHAPE, sectors=5, footprint_m=10.0))
    all_cells = [c for s in m.sector_cells for c in s]
    assert sorted(all_cells) == list(range(m.cells_total))  # no cell lost, none twice
    for c in range(m.cells_total):
        assert point_in_polygon(m.grid.centres[c], L_SHAPE)
    for path in m.sector_cells:  # legs: each column swept in one run of neighbouring cells
        cols = [m.grid.rc[c][1] for c in path]
        assert cols == sorted(cols)
        for a, b in zip(path, path[1:], strict=False):
            if m.grid.rc[a][1] == m.grid.rc[b][1]:
                assert math.isclose(math.dist(m.grid.centres[a], m.grid.centres[b]), 10.0)
    # area of the L is 40*120 + 70*50 = 8300 m^2 -> 83 cells of 100 m^2
    assert m.cells_total == 83


def test_footprint_from_altitude_and_fov_and_relay_tasks() -> None:
    spec = MissionSpec(SQUARE, sectors=2, altitude_m=20.0, fov_deg=60.0)
    assert math.isclose(spec.cell, 2 * 20 * math.tan(math.radians(30)))
    m = build_mission(spec)
    kinds = sorted(t.kind for t in m.tasks.values())
    assert kinds.count(SEARCH) == 2 and kinds.count(RELAY) >= 1
    far = build_mission(MissionSpec(((1000, 0), (1000, 100), (1100, 100), (1100, 0)), sectors=1, footprint_m=20,
                                    relay_hop_m=300))
    assert len(far.relay_task_ids()) == 3  # 1100 m / 300 m hops -> 3 relays


def test_coverage_chunks_merge_and_sector_completion() -> None:
    m = build_mission(MissionSpec(L_SHAPE, sectors=3, footprint_m=5.0))  # > 256 cells: two chunks
    assert m.cells_total > 256
    a, b = CoverageMap(m.cells_total), CoverageMap(m.cells_total)
    for c in m.sector_cells[1]:
        a.mark(c)
    a.mark(300)
    new = []
    for k in range(a.n_chunks()):
        off, bits = a.chunk(k)
        new += b.merge(off, bits)
    assert sorted(new) == sorted(set(m.sector_cells[1]) | {300})
    assert b.sector_done(m, 1) and not b.sector_done(m, 0)
    assert b.completed_mask(m) & 0b010
    assert b.merge(0, a.chunk(0)[1]) == []  # merging twice adds nothing


def test_detection_falls_with_range_and_is_seeded() -> None:
    assert detection_probability(0.0, 10.0) > detection_probability(5.0, 10.0) > detection_probability(9.0, 10.0)
    assert detection_probability(10.0, 10.0) == 0.0
    targets = [Target(i, float(i), 0.0) for i in range(10)]

    def run(seed: int) -> list[int]:
        rng = np.random.default_rng(seed)
        return [t.target_id for t, _ in detect((0.0, 0.0), targets, set(), 10.0, rng)]

    assert run(3) == run(3)
    hits_near = sum(0 in run(s) for s in range(200))
    hits_far = sum(8 in run(s) for s in range(200))
    assert hits_near > 150 and hits_far < hits_near / 2
