"""The 2-D worlds: the seed's hexagonal looping maze and an open field.

Free space is the corridor between an outer polygon and inner island polygons,
minus the cans.  At build time numpy samples the signed distance to the
obstacles (positive in free space, negative inside walls and cans) on a square
grid.  The simulator then only does flat-list look-ups.

Each cell stores ``sdf(cell centre) - h/sqrt(2)``, a lower bound of the true
signed distance anywhere in the cell.  A look-up therefore never reports more
clearance than there is, so "grid value >= 0 at the body outline" means the
outline really does not penetrate.  Look-ups are also at most ``h*sqrt(2)``
below the truth (``lookup_slack``), which the simulator's clearance budgets
allow for.

Maze geometry (seed section 6, Fig. 2: "hexagonal, looping maze of size
160 x 120 cm" with cans mounted to the walls).  The figure gives no more
measurements, so these are ours:

* outer wall: a hexagon 160 cm wide (x) and 120 cm deep (y), vertices at
  (+-80, 0) and (+-40, +-60);
* inner island: the outer hexagon offset inwards by the corridor width,
  35 cm, so the loop has a constant width (the island comes out about
  76 x 50 cm; the corridor centre line is about 3.6 m long, one lap of the
  seed's best robot, 589 counts = 3.5 m);
* eight cans, 6.6 cm diameter, standing against the walls (touching them, so
  they protrude 6.6 cm into the corridor), spread irregularly over outer and
  inner walls so that different places feel alike (perceptual aliasing).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

Point = tuple[float, float]

MAZE_WIDTH_CM = 160.0  # seed section 6
MAZE_DEPTH_CM = 120.0  # seed section 6
CORRIDOR_WIDTH_CM = 35.0
CAN_DIAMETER_CM = 6.6
GRID_CELL_CM = 0.25
# The antenna tips reach about 21 cm from the robot centre, so every sensed point
# stays within this margin of free space and inside the grid.
GRID_MARGIN_CM = 25.0

# (wall, edge index, position along the edge 0..1).  Outer edges run
# counter-clockwise from the (80, 0) vertex: 0 upper right, 1 top, 2 upper left,
# 3 lower left, 4 bottom, 5 lower right; the inner island's edges likewise.
CAN_PLACES: tuple[tuple[str, int, float], ...] = (
    ("outer", 0, 0.70),
    ("outer", 1, 0.30),
    ("outer", 2, 0.60),
    ("outer", 4, 0.55),
    ("outer", 5, 0.35),
    ("inner", 1, 0.75),
    ("inner", 3, 0.40),
    ("inner", 4, 0.20),
)


def hexagon(width: float, depth: float) -> list[Point]:
    """Counter-clockwise hexagon with pointed ends on the x axis."""
    hw, hd = width / 2, depth / 2
    return [(hw, 0.0), (hw / 2, hd), (-hw / 2, hd), (-hw, 0.0), (-hw / 2, -hd), (hw / 2, -hd)]


def _inward_normal(a: Point, b: Point) -> Point:
    # Left normal of a counter-clockwise edge points into the polygon.
    dx, dy = b[0] - a[0], b[1] - a[1]
    n = math.hypot(dx, dy)
    return -dy / n, dx / n


def offset_inwards(poly: list[Point], distance: float) -> list[Point]:
    """Convex counter-clockwise polygon shrunk by moving every edge inwards."""
    lines = []
    for a, b in zip(poly, poly[1:] + poly[:1]):
        nx, ny = _inward_normal(a, b)
        lines.append((nx, ny, nx * a[0] + ny * a[1] + distance))
    out = []
    for (n1x, n1y, c1), (n2x, n2y, c2) in zip(lines[-1:] + lines[:-1], lines):
        det = n1x * n2y - n1y * n2x
        out.append(((c1 * n2y - c2 * n1y) / det, (n1x * c2 - n2x * c1) / det))
    return out


def _segment_distance(px: np.ndarray, py: np.ndarray, a: Point, b: Point) -> np.ndarray:
    ax, ay = a
    dx, dy = b[0] - ax, b[1] - ay
    t = np.clip(((px - ax) * dx + (py - ay) * dy) / (dx * dx + dy * dy), 0.0, 1.0)
    return np.hypot(px - ax - t * dx, py - ay - t * dy)


def polygon_sdf(px: np.ndarray, py: np.ndarray, poly: list[Point]) -> np.ndarray:
    """Signed distance to a convex counter-clockwise polygon, positive inside."""
    edges = list(zip(poly, poly[1:] + poly[:1]))
    dist = np.min([_segment_distance(px, py, a, b) for a, b in edges], axis=0)
    inside = np.ones(np.shape(px), dtype=bool)
    for a, b in edges:
        nx, ny = _inward_normal(a, b)
        inside &= (px - a[0]) * nx + (py - a[1]) * ny >= 0
    return np.where(inside, dist, -dist)


@dataclass(frozen=True)
class Can:
    x: float
    y: float
    radius: float = CAN_DIAMETER_CM / 2


@dataclass
class MazeWorld:
    """Walls, islands and cans, plus the sampled distance field."""

    name: str
    outer: list[Point]
    islands: list[list[Point]] = field(default_factory=list)
    cans: list[Can] = field(default_factory=list)
    cell_cm: float = GRID_CELL_CM
    # (xmin, ymin, xmax, ymax) that trial start positions are drawn from;
    # None: the bounding box of the outer wall.
    start_box: tuple[float, float, float, float] | None = None

    def __post_init__(self) -> None:
        xs = [p[0] for p in self.outer]
        ys = [p[1] for p in self.outer]
        h = self.cell_cm
        self.grid_x0 = min(xs) - GRID_MARGIN_CM
        self.grid_y0 = min(ys) - GRID_MARGIN_CM
        self.grid_w = int(math.ceil((max(xs) - min(xs) + 2 * GRID_MARGIN_CM) / h))
        self.grid_h = int(math.ceil((max(ys) - min(ys) + 2 * GRID_MARGIN_CM) / h))
        cx = self.grid_x0 + (np.arange(self.grid_w) + 0.5) * h
        cy = self.grid_y0 + (np.arange(self.grid_h) + 0.5) * h
        gx, gy = np.meshgrid(cx, cy)
        sdf = self.exact_sdf(gx, gy)
        # Lower bound over the cell (the sdf is 1-Lipschitz).
        self.cells: list[float] = (sdf - h / math.sqrt(2)).ravel().tolist()
        self.lookup_slack = h * math.sqrt(2)

    @classmethod
    def hexagonal_maze(
        cls,
        corridor_cm: float = CORRIDOR_WIDTH_CM,
        can_places: tuple[tuple[str, int, float], ...] = CAN_PLACES,
    ) -> "MazeWorld":
        outer = hexagon(MAZE_WIDTH_CM, MAZE_DEPTH_CM)
        inner = offset_inwards(outer, corridor_cm)
        r = CAN_DIAMETER_CM / 2
        cans = []
        for wall, edge, t in can_places:
            poly = outer if wall == "outer" else inner
            a, b = poly[edge], poly[(edge + 1) % len(poly)]
            nx, ny = _inward_normal(a, b)
            if wall == "inner":  # the corridor lies outside the island
                nx, ny = -nx, -ny
            cans.append(Can(a[0] + t * (b[0] - a[0]) + r * nx, a[1] + t * (b[1] - a[1]) + r * ny))
        return cls("hexagonal-maze", outer, [inner], cans)

    @classmethod
    def open_field(cls, size_cm: float = 1600.0) -> "MazeWorld":
        """A square arena so large that 50 s of driving from its centre never
        reaches a wall (11.8 cm/s * 50 s = 5.9 m < 8 m)."""
        s = size_cm / 2
        return cls(
            "open-field", [(s, -s), (s, s), (-s, s), (-s, -s)], cell_cm=4.0, start_box=(-50.0, -50.0, 50.0, 50.0)
        )

    def exact_sdf(self, px, py):
        """Signed distance to the obstacles computed from the geometry (numpy
        arrays or floats); positive in free space."""
        px, py = np.asarray(px, dtype=float), np.asarray(py, dtype=float)
        d = polygon_sdf(px, py, self.outer)
        for island in self.islands:
            d = np.minimum(d, -polygon_sdf(px, py, island))
        for can in self.cans:
            d = np.minimum(d, np.hypot(px - can.x, py - can.y) - can.radius)
        return d

    def lookup(self, x: float, y: float) -> float:
        """Grid value at a point: a lower bound of :meth:`exact_sdf`."""
        h = self.cell_cm
        return self.cells[int((y - self.grid_y0) / h) * self.grid_w + int((x - self.grid_x0) / h)]

    def start_region(self) -> tuple[float, float, float, float]:
        if self.start_box is not None:
            return self.start_box
        xs = [p[0] for p in self.outer]
        ys = [p[1] for p in self.outer]
        return min(xs), min(ys), max(xs), max(ys)

    def description(self) -> dict:
        return {
            "name": self.name,
            "outer": [list(p) for p in self.outer],
            "islands": [[list(p) for p in isl] for isl in self.islands],
            "cans": [[c.x, c.y, c.radius] for c in self.cans],
            "cell_cm": self.cell_cm,
        }


@lru_cache(maxsize=1)
def default_maze() -> MazeWorld:
    """The seed's maze, built once per process (the world is never mutated)."""
    return MazeWorld.hexagonal_maze()
