"""CoverageMap's cached views (completion mask, sector_done, complete) must equal a fresh computation."""

from __future__ import annotations

import random

import numpy as np

from companion.mission import CoverageMap, MissionSpec, build_mission


def test_cached_views_follow_marks_and_merges() -> None:
    m = build_mission(MissionSpec(((0.0, 0.0), (0.0, 200.0), (200.0, 200.0), (200.0, 0.0)), sectors=4, footprint_m=10.0))
    cov = CoverageMap(m.cells_total)
    rng = random.Random(7)
    seen_versions = {cov.version}
    for step in range(3 * m.cells_total):
        if step % 7 == 0:  # a peer's chunk: random bits OR-ed in
            k = rng.randrange(cov.n_chunks())
            cov.merge(k * cov.CHUNK_CELLS, bytes(rng.getrandbits(8) & rng.getrandbits(8) for _ in range(32)))
        else:
            cov.mark(rng.randrange(m.cells_total))
        seen_versions.add(cov.version)
        fresh = [bool(cov.bits[list(cells)].all()) for cells in m.sector_cells]
        mask = sum(1 << k for k, done in enumerate(fresh) if done)
        assert cov.completed_mask(m) == mask
        assert [cov.sector_done(m, k) for k in range(len(fresh))] == fresh
        assert cov.complete() == bool(np.all(cov.bits))
    assert cov.complete() and len(seen_versions) > 10
