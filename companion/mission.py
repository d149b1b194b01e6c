"""The search mission, pure geometry: area -> cells -> sectors -> lawnmower paths, relay points, targets.

Everything here is a deterministic function of the mission spec, so every agent derives the very same
cells, sectors and tasks without exchanging them (the mesh carries only who does what and which cells
are done). Coordinates are the swarm frame: local metres (north, east) from the scenario's geodetic
origin; altitudes are metres above the origin, positive up.

Cells are squares of the camera footprint's width (so one pass over a cell centre images the cell),
laid on a grid aligned with the frame; a cell belongs to the area when its centre is inside the polygon.
Sectors are contiguous runs of cells in sweep order, split to near-equal cell counts, so that sweeping
one sector is one connected lawnmower.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from sitl_core.geometry import point_in_polygon

Point = tuple[float, float]

SEARCH = 0  # task types, as in the dialect's SWARM_TASK_TYPE
RELAY = 1
RELAY_TASK_BASE = 1000  # relay task ids start here so they never collide with sector ids


@dataclass(frozen=True)
class MissionSpec:
    polygon: tuple[Point, ...]
    sectors: int
    altitude_m: float = 20.0  # search altitude above the origin
    footprint_m: float | None = None  # swath width; None = from altitude and fov_deg
    fov_deg: float = 60.0
    cell_m: float | None = None  # None = footprint
    base: Point = (0.0, 0.0)  # ground station / launch area
    relay_hop_m: float = 400.0  # longest hop the mesh should bridge without a relay
    relay_points: tuple[Point, ...] | None = None  # explicit; None = derived (at least one)
    speed_ms: float = 5.0

    @property
    def footprint(self) -> float:
        if self.footprint_m is not None:
            return self.footprint_m
        return 2.0 * self.altitude_m * math.tan(math.radians(self.fov_deg) / 2.0)

    @property
    def cell(self) -> float:
        return self.cell_m if self.cell_m is not None else self.footprint


@dataclass(frozen=True)
class Task:
    task_id: int
    kind: int  # SEARCH or RELAY
    entry: Point  # where the work starts
    work_m: float  # path length of the work (0 for a relay: it holds a point)
    cells: tuple[int, ...] = ()  # sweep order (search)
    exit: Point | None = None  # where the work ends (None = entry)

    @property
    def end(self) -> Point:
        return self.exit if self.exit is not None else self.entry




@dataclass
class Grid:
    """The cell grid: cell i has centre `centres[i]`; `index_at` maps a point to its cell."""

    origin: Point  # south-west corner of cell (0, 0)
    size: float
    rows: int  # along north
    cols: int  # along east
    centres: list[Point] = field(default_factory=list)
    rc: list[tuple[int, int]] = field(default_factory=list)
    _by_rc: dict[tuple[int, int], int] = field(default_factory=dict)

    def index_at(self, north: float, east: float) -> int | None:
        r = math.floor((north - self.origin[0]) / self.size)
        c = math.floor((east - self.origin[1]) / self.size)
        return self._by_rc.get((r, c))


def make_grid(polygon: Sequence[Point], size: float) -> Grid:
    if len(polygon) < 3 or size <= 0:
        raise ValueError("search area needs a polygon of >= 3 points and a positive cell size")
    n0, n1 = min(p[0] for p in polygon), max(p[0] for p in polygon)
    e0, e1 = min(p[1] for p in polygon), max(p[1] for p in polygon)
    rows, cols = max(1, math.ceil((n1 - n0) / size - 1e-9)), max(1, math.ceil((e1 - e0) / size - 1e-9))
    g = Grid(origin=(n0, e0), size=size, rows=rows, cols=cols)
    # Sweep order: columns west to east; legs run north-south (boustrophedon inside each sector).
    for c in range(cols):
        for r in range(rows):
            centre = (n0 + (r + 0.5) * size, e0 + (c + 0.5) * size)
            if point_in_polygon(centre, polygon):
                g._by_rc[(r, c)] = len(g.centres)
                g.centres.append(centre)
                g.rc.append((r, c))
    if not g.centres:
        raise ValueError("search area is smaller than one cell")
    return g


def _lawnmower(cells: list[int], grid: Grid) -> tuple[int, ...]:
    """Order a sector's cells as a lawnmower: column by column, alternating north/south legs."""
    by_col: dict[int, list[int]] = {}
    for i in cells:
        by_col.setdefault(grid.rc[i][1], []).append(i)
    path: list[int] = []
    for col in sorted(by_col):
        leg = sorted(by_col[col], key=lambda i: grid.rc[i][0])
        # Start each leg at the end nearer to where the previous one stopped (boustrophedon, also
        # when a sector boundary or a concave corner makes columns of different lengths).
        if path and math.dist(grid.centres[path[-1]], grid.centres[leg[-1]]) < math.dist(
            grid.centres[path[-1]], grid.centres[leg[0]]
        ):
            leg.reverse()
        path.extend(leg)
    return tuple(path)


def path_length(path: Sequence[int], grid: Grid) -> float:
    return sum(math.dist(grid.centres[a], grid.centres[b]) for a, b in zip(path, path[1:], strict=False))


@dataclass
class Mission:
    spec: MissionSpec
    grid: Grid
    sector_cells: list[tuple[int, ...]]  # sweep order per sector
    cell_sector: list[int]
    tasks: dict[int, Task]

    @property
    def cells_total(self) -> int:
        return len(self.grid.centres)

    def search_task_ids(self) -> list[int]:
        return [t.task_id for t in self.tasks.values() if t.kind == SEARCH]

    def relay_task_ids(self) -> list[int]:
        return [t.task_id for t in self.tasks.values() if t.kind == RELAY]


def relay_points(spec: MissionSpec) -> list[Point]:
    """Points on the line base -> area centroid so that no hop exceeds relay_hop_m (at least one)."""
    if spec.relay_points is not None:
        return list(spec.relay_points)
    cn = sum(p[0] for p in spec.polygon) / len(spec.polygon)
    ce = sum(p[1] for p in spec.polygon) / len(spec.polygon)
    far = max(math.dist(spec.base, p) for p in spec.polygon)
    k = max(1, math.ceil(far / spec.relay_hop_m) - 1)
    # The base-side edge of the area matters most for the link, so the single relay sits halfway
    # between the base and the centroid; more relays split the line evenly.
    return [
        (spec.base[0] + (cn - spec.base[0]) * (i + 1) / (k + 1), spec.base[1] + (ce - spec.base[1]) * (i + 1) / (k + 1))
        for i in range(k)
    ]


def build_mission(spec: MissionSpec) -> Mission:
    grid = make_grid(spec.polygon, spec.cell)
    n = len(grid.centres)
    s = max(1, min(spec.sectors, n))
    bounds = [round(k * n / s) for k in range(s + 1)]
    sector_cells: list[tuple[int, ...]] = []
    cell_sector = [0] * n
    tasks: dict[int, Task] = {}
    for k in range(s):
        cells = list(range(bounds[k], bounds[k + 1]))  # grid order is already column-major sweep order
        path = _lawnmower(cells, grid)
        sector_cells.append(path)
        for i in cells:
            cell_sector[i] = k
        tasks[k] = Task(k, SEARCH, grid.centres[path[0]], path_length(path, grid) + spec.cell, path, grid.centres[path[-1]])
    for j, p in enumerate(relay_points(spec)):
        tid = RELAY_TASK_BASE + j
        tasks[tid] = Task(tid, RELAY, p, 0.0)
    return Mission(spec, grid, sector_cells, cell_sector, tasks)


class CoverageMap:
    """Which cells are searched, as this agent knows it; merged with peers' views (bitwise OR)."""

    CHUNK_CELLS = 256

    def __init__(self, cells_total: int) -> None:
        # Change `bits` only through mark()/merge(): the per-sector view below is cached on _version
        # (the coordinator asks for it every step; cells change a few times a second).
        self.bits = np.zeros(cells_total, dtype=bool)
        self._version = 0
        self._mask_of: tuple[int, Mission, int] | None = None  # (version, mission, completed mask)
        self._complete_at, self._complete = -1, False  # complete() as of version _complete_at

    @property
    def count(self) -> int:
        return int(self.bits.sum())

    @property
    def version(self) -> int:
        """Bumped whenever a cell becomes searched: derived views may be cached on it."""
        return self._version

    def mark(self, cell: int) -> bool:
        """Mark a cell; True when it was new."""
        if self.bits[cell]:
            return False
        self.bits[cell] = True
        self._version += 1
        return True

    def n_chunks(self) -> int:
        return max(1, math.ceil(len(self.bits) / self.CHUNK_CELLS))

    def chunk(self, k: int) -> tuple[int, bytes]:
        off = k * self.CHUNK_CELLS
        part = np.zeros(self.CHUNK_CELLS, dtype=bool)
        seg = self.bits[off : off + self.CHUNK_CELLS]
        part[: len(seg)] = seg
        return off, np.packbits(part, bitorder="little").tobytes()

    def merge(self, offset: int, bitmap: bytes | Iterable[int]) -> list[int]:
        """OR a peer's chunk in; return the cells that were new to us."""
        if offset < 0 or offset >= len(self.bits):
            return []
        raw = np.frombuffer(bytes(bytearray(bitmap)), dtype=np.uint8)
        part = np.unpackbits(raw, bitorder="little").astype(bool)
        seg = part[: len(self.bits) - offset]
        new = np.flatnonzero(seg & ~self.bits[offset : offset + len(seg)]) + offset
        self.bits[offset : offset + len(seg)] |= seg
        if len(new):
            self._version += 1
        return [int(i) for i in new]

    def sector_done(self, mission: Mission, sector: int) -> bool:
        if 0 <= sector < len(mission.sector_cells):
            return bool(self.completed_mask(mission) >> sector & 1)
        return self._sector_done(mission, sector)  # out of range: whatever indexing says (IndexError)

    def _sector_done(self, mission: Mission, sector: int) -> bool:
        return bool(self.bits[list(mission.sector_cells[sector])].all())

    def completed_mask(self, mission: Mission) -> int:
        cached = self._mask_of
        if cached is not None and cached[0] == self._version and cached[1] is mission:
            return cached[2]
        mask = 0
        for k in range(len(mission.sector_cells)):
            if self._sector_done(mission, k):
                mask |= 1 << k
        self._mask_of = (self._version, mission, mask)
        return mask

    def complete(self) -> bool:
        if self._complete_at != self._version:  # asked every step; cells change a few times a second
            self._complete_at, self._complete = self._version, bool(self.bits.all())
        return self._complete


# --------------------------------------------------------------------------------- targets
@dataclass(frozen=True)
class Target:
    target_id: int
    north: float
    east: float


def detection_probability(range_m: float, max_range_m: float, p_max: float = 0.9) -> float:
    """Per-frame probability of detecting a target at horizontal `range_m`: p_max at nadir, falling
    quadratically to 0 at the footprint's corner (`max_range_m`)."""
    if range_m >= max_range_m:
        return 0.0
    return p_max * (1.0 - (range_m / max_range_m) ** 2)


def detect(
    pos: Point, targets: Iterable[Target], found: set[int], max_range_m: float, rng: np.random.Generator
) -> list[tuple[Target, float]]:
    """Targets seen in this camera frame. One rng draw per target in range, in id order (deterministic)."""
    hits = []
    for t in sorted(targets, key=lambda t: t.target_id):
        if t.target_id in found:
            continue
        p = detection_probability(math.dist(pos, (t.north, t.east)), max_range_m)
        if p > 0.0 and rng.random() < p:
            hits.append((t, p))
    return hits
