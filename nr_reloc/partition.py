"""Hierarchical space partition of a scene: the tree whose nodes the routing networks choose between.

A ``levels``-level, ``branching``-way tree (``branching = 2**z``) over a root box around the scene's
points. Every node is cut ``z`` times; each cut halves the box's currently longest edge, so children
stay close to cubes (Dong et al., CVPR 2021, sec. 3.3.1). Because all nodes of one depth are
congruent, the cut axes are the same for every node of a depth and the children of a node form a
regular ``nx x ny x nz`` grid (``nx * ny * nz = branching``); a child's slot is its grid cell index
``(ix * ny + iy) * nz + iz``.

Depths are 0 (the root) .. ``levels - 1`` (the leaves); the routing network of depth ``d`` chooses
among the children of a depth-``d`` node, so a tree has ``levels - 1`` routing levels. (The paper's
5-level 16-way tree has 1 + 16 + 256 + 4096 = 4369 nodes.)

Nodes that hold fewer than ``min_points`` scene points are pruned (they do not exist); a routing
function only has classes for its parent's existing children.

Frames: the tree lives in a "box frame" ``p_box = R_box_world @ (p_world - origin)``; the axis-aligned
root uses ``R = I``, the compact root the principal axes of the points (paper appendix A).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass

import numpy as np

from nr_reloc.config import Config, option
from nr_reloc.mapdir import MapDirectory, MapError

TREE_FORMAT_VERSION = 1
SECTION = "tree"
_ARRAYS_FILE = "tree.npz"


def _power_of_two(b: int) -> bool:
    return b >= 2 and not b & (b - 1)


@dataclass
class TreeConfig(Config):
    """Shape of the space partition (the paper's tree has 5 levels of 16-way branching)."""

    levels: int = option(4, "number of node depths including the root (paper: 5); levels - 1 routing levels", ge=2)
    branching: int = option(16, "children per node, a power of two (paper: 16)",
                            check=(_power_of_two, "a power of two >= 2"))
    root_box: str = option("aabb", "aabb (axis-aligned bounding box, the paper's default) or pca (compact box along the "
                           "principal axes of the points, appendix A)", choices=("aabb", "pca"))
    padding: float = option(0.05, "metres added on every side of the root box, so that query points slightly outside "
                            "the mapped surface still fall in the tree", ge=0)
    min_points: int = option(1, "a node holding fewer scene points than this is pruned as empty", ge=1)
    root_yaw_deg: float = option(0.0, "turn the root box by this angle (degrees) about its shortest axis (the vertical "
                                 "in a room) before fitting it; the trees of a neural forest differ by it")


def cut_grid(size: np.ndarray, z: int) -> tuple[np.ndarray, list[int]]:
    """Cut a box of edge lengths ``size`` (3,) ``z`` times, each time halving the longest edge.

    Returns:
        divisions: (3,) int, cells per axis (product ``2**z``),
        axes: the axis of each cut in order (ties go to the lowest axis index).
    """
    cur = np.asarray(size, dtype=np.float64).copy()
    div = np.ones(3, dtype=np.int64)
    axes = []
    for _ in range(z):
        # A relative tolerance keeps the tie-break deterministic for cubes with rounding noise.
        a = int(np.flatnonzero(cur >= cur.max() * (1 - 1e-9))[0])
        cur[a] /= 2.0
        div[a] *= 2
        axes.append(a)
    return div, axes


def _turn_about_shortest_axis(extent: np.ndarray, angle_deg: float) -> np.ndarray:
    """(3, 3) rotation of box-frame coordinates by ``angle_deg`` about the axis of the smallest ``extent``."""
    a = int(np.argmin(extent))
    i, j = [k for k in range(3) if k != a]
    c, s = np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))
    Rz = np.eye(3)
    Rz[i, i], Rz[i, j], Rz[j, i], Rz[j, j] = c, -s, s, c
    return Rz


class SpacePartitionTree:
    """The space partition, as flat node arrays.

    Attributes (``n`` nodes, node 0 is the root, nodes sorted by depth):
        config: the TreeConfig.
        origin: (3,) float64 world point of the box frame's origin.
        R_box_world: (3, 3) float64 rotation world -> box frame.
        box_min, box_max: (n, 3) float64 node boxes in the box frame, metres.
        depth: (n,) int64 depth of each node (0 = root).
        parent: (n,) int64 parent node (-1 for the root).
        slot: (n,) int64 the node's child slot in its parent (-1 for the root).
        children: (n, branching) int64 child node per slot, -1 = pruned (empty) or leaf.
        n_points: (n,) int64 scene points in each node at build time.
        divisions: (levels - 1, 3) int64 children grid of the nodes of each depth.
    """

    def __init__(self, config: TreeConfig, origin, R_box_world, box_min, box_max, depth, parent, slot, children,
                 n_points, divisions):
        self.config = config
        self.origin = np.asarray(origin, dtype=np.float64)
        self.R_box_world = np.asarray(R_box_world, dtype=np.float64)
        self.box_min = np.asarray(box_min, dtype=np.float64)
        self.box_max = np.asarray(box_max, dtype=np.float64)
        self.depth = np.asarray(depth, dtype=np.int64)
        self.parent = np.asarray(parent, dtype=np.int64)
        self.slot = np.asarray(slot, dtype=np.int64)
        self.children = np.asarray(children, dtype=np.int64)
        self.n_points = np.asarray(n_points, dtype=np.int64)
        self.divisions = np.asarray(divisions, dtype=np.int64)

    # ------------------------------------------------------------------ build
    @classmethod
    def build(cls, points_world: np.ndarray, config: TreeConfig | None = None) -> "SpacePartitionTree":
        """Build the tree over scene points ``points_world`` (P, 3) world frame, metres."""
        config = config or TreeConfig()
        pts = np.asarray(points_world, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
            raise ValueError(f"points_world must be a non-empty (P, 3) array, got shape {pts.shape}")
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        if config.root_box == "pca":
            mean = pts.mean(axis=0)
            _, vecs = np.linalg.eigh(np.cov((pts - mean).T))
            R = vecs[:, ::-1].T  # rows = principal axes, largest variance first
            if np.linalg.det(R) < 0:
                R[2] *= -1
        else:
            R = np.eye(3)
        origin = np.zeros(3) if config.root_box == "aabb" else pts.mean(axis=0)
        pb = (pts - origin) @ R.T
        if config.root_yaw_deg:
            R = _turn_about_shortest_axis(np.ptp(pb, axis=0), config.root_yaw_deg) @ R
            pb = (pts - origin) @ R.T
        lo = pb.min(axis=0) - config.padding
        hi = pb.max(axis=0) + config.padding
        hi = np.maximum(hi, lo + 1e-6)

        z = int(np.log2(config.branching))
        m = config.branching
        box_min = [lo[None]]
        box_max = [hi[None]]
        depth = [np.zeros(1, np.int64)]
        parent = [np.full(1, -1, np.int64)]
        slot = [np.full(1, -1, np.int64)]
        n_points = [np.array([len(pb)], np.int64)]
        divisions = []
        children_rows = []
        # Per point: its node at the current depth (index into that depth's node list).
        point_node = np.zeros(len(pb), np.int64)
        offset = 0
        size = hi - lo
        for d in range(config.levels - 1):
            div, _ = cut_grid(size, z)
            divisions.append(div)
            cell = size / div
            size = cell
            lo_d, n_d = box_min[-1], len(box_min[-1])
            # Child slot of every point inside its current node: no loop over points.
            ijk = np.floor((pb - lo_d[point_node]) / cell).astype(np.int64)
            ijk = np.clip(ijk, 0, div - 1)
            s = (ijk[:, 0] * div[1] + ijk[:, 1]) * div[2] + ijk[:, 2]
            key = point_node * m + s
            counts = np.bincount(key, minlength=n_d * m).reshape(n_d, m)
            keep = counts >= config.min_points
            par_local, slots = np.nonzero(keep)  # sorted by parent then slot
            n_child = len(par_local)
            child_local = np.full((n_d, m), -1, np.int64)
            child_local[par_local, slots] = np.arange(n_child)
            children_rows.append(np.where(child_local >= 0, child_local + offset + n_d, -1))
            sk = np.stack(np.unravel_index(slots, tuple(div)), axis=1)
            cmin = lo_d[par_local] + sk * cell
            box_min.append(cmin)
            box_max.append(cmin + cell)
            depth.append(np.full(n_child, d + 1, np.int64))
            parent.append(par_local + offset)
            slot.append(slots.astype(np.int64))
            n_points.append(counts[par_local, slots].astype(np.int64))
            new_node = child_local[point_node, s]
            inside = new_node >= 0
            pb, point_node = pb[inside], new_node[inside]
            offset += n_d
        n_leaves = len(box_min[-1])
        children_rows.append(np.full((n_leaves, m), -1, np.int64))
        return cls(config, origin, R, np.concatenate(box_min), np.concatenate(box_max), np.concatenate(depth),
                   np.concatenate(parent), np.concatenate(slot), np.concatenate(children_rows),
                   np.concatenate(n_points), np.array(divisions))

    # ------------------------------------------------------------------ queries
    @property
    def n_nodes(self) -> int:
        return len(self.depth)

    @property
    def levels(self) -> int:
        return self.config.levels

    @property
    def branching(self) -> int:
        return self.config.branching

    def nodes_at_depth(self, d: int) -> np.ndarray:
        """Indices (sorted) of the nodes of depth ``d``."""
        return np.flatnonzero(self.depth == d)

    @property
    def leaves(self) -> np.ndarray:
        return self.nodes_at_depth(self.levels - 1)

    def child_mask(self) -> np.ndarray:
        """(n, branching) bool: which child slots of each node exist."""
        return self.children >= 0

    def node_radius(self, d: int) -> float:
        """Longest edge (metres) of the nodes of depth ``d`` (the paper's context radius)."""
        i = self.nodes_at_depth(d)[0]
        return float(np.max(self.box_max[i] - self.box_min[i]))

    def routes(self, nodes: np.ndarray) -> np.ndarray:
        """(n, levels - 1) int64 child slots from the root down to each node; -1 past its depth.

        This is a node's identity given to the HyperNetwork.
        """
        nodes = np.asarray(nodes, dtype=np.int64)
        out = np.full((len(nodes), self.levels - 1), -1, np.int64)
        cur = nodes.copy()
        for _ in range(self.levels - 1):
            ok = cur > 0
            d = self.depth[np.maximum(cur, 0)]
            rows = np.flatnonzero(ok)
            out[rows, d[rows] - 1] = self.slot[cur[rows]]
            cur = np.where(ok, self.parent[np.maximum(cur, 0)], -1)
        return out

    def to_box_frame(self, points_world: np.ndarray) -> np.ndarray:
        return (np.asarray(points_world, dtype=np.float64) - self.origin) @ self.R_box_world.T

    def labels(self, points_world: np.ndarray) -> np.ndarray:
        """Node of every point at every depth, in one vectorized call.

        Args:
            points_world: (N, 3) world points, metres (non-finite rows allowed).
        Returns:
            (N, levels) int64 node index per depth (column 0 is the root); -1 where the point is outside
            the root box, or from the depth on where it falls into a pruned (empty) node.
        """
        pb = self.to_box_frame(np.asarray(points_world).reshape(-1, 3))
        n = len(pb)
        out = np.full((n, self.levels), -1, np.int64)
        with np.errstate(invalid="ignore"):
            inside = np.all((pb >= self.box_min[0]) & (pb <= self.box_max[0]), axis=1)
        cur = np.where(inside, 0, -1)
        out[:, 0] = cur
        size = self.box_max[0] - self.box_min[0]
        for d in range(self.levels - 1):
            div = self.divisions[d]
            ok = cur >= 0
            c = np.maximum(cur, 0)
            # Same arithmetic as build(), so points on a cell boundary get the slot they were counted in.
            cell = size / div
            size = cell
            with np.errstate(invalid="ignore"):
                ijk = np.floor((pb - self.box_min[c]) / cell)
            ijk = np.clip(np.nan_to_num(ijk, nan=0.0), 0, div - 1).astype(np.int64)
            s = (ijk[:, 0] * div[1] + ijk[:, 1]) * div[2] + ijk[:, 2]
            cur = np.where(ok, self.children[c, s], -1)
            out[:, d + 1] = cur
        return out

    def contains(self, nodes: np.ndarray, points_world: np.ndarray) -> np.ndarray:
        """(N,) bool: whether point i lies in the box of ``nodes[i]``."""
        pb = self.to_box_frame(points_world)
        nodes = np.asarray(nodes)
        return np.all((pb >= self.box_min[nodes]) & (pb <= self.box_max[nodes]), axis=1)

    # ------------------------------------------------------------------ persistence
    def _arrays(self) -> dict[str, np.ndarray]:
        return {k: getattr(self, k) for k in ("origin", "R_box_world", "box_min", "box_max", "depth", "parent",
                                               "slot", "children", "n_points", "divisions")}

    def save(self, map_dir: MapDirectory) -> None:
        """Write ``tree/tree.npz`` and the manifest section ``tree``."""
        d = map_dir.section_dir(SECTION, create=True)
        tmp = d / (_ARRAYS_FILE + ".tmp.npz")
        np.savez(tmp, **self._arrays())
        tmp.replace(d / _ARRAYS_FILE)
        map_dir.set_section(SECTION, {
            "format_version": TREE_FORMAT_VERSION,
            "file": _ARRAYS_FILE,
            "config": asdict(self.config),
            "n_nodes": int(self.n_nodes),
            "nodes_per_depth": [int(np.sum(self.depth == k)) for k in range(self.levels)],
        })

    @classmethod
    def load(cls, map_dir: MapDirectory) -> "SpacePartitionTree":
        s = map_dir.section(SECTION)
        if s.get("format_version") != TREE_FORMAT_VERSION:
            raise MapError(f"{map_dir.path}: tree section has format_version {s.get('format_version')!r}, "
                           f"expected {TREE_FORMAT_VERSION}")
        f = map_dir.section_dir(SECTION) / s.get("file", _ARRAYS_FILE)
        if not f.is_file():
            raise MapError(f"{f} is missing (rebuild the space partition of {map_dir.path})")
        try:
            with np.load(f, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
            tree = cls(TreeConfig.from_dict(s["config"]), **arrays)
        except Exception as e:  # numpy raises many kinds for a damaged archive (BadZipFile, EOFError, ...)
            raise MapError(f"{f}: cannot read the space partition ({type(e).__name__}: {e})") from None
        why = tree.inconsistency()
        if why:
            raise MapError(f"{f}: not a valid space partition: {why}")
        return tree

    def inconsistency(self) -> str | None:
        """Why the arrays do not form a tree of ``config`` (shapes, finiteness, links), or None.

        Checked at load: a damaged ``tree.npz`` must stop a map from loading rather than fail on a
        frame with an IndexError or a tensor size mismatch.
        """
        n, m, L = self.n_nodes, self.branching, self.levels
        shapes = {"origin": (3,), "R_box_world": (3, 3), "box_min": (n, 3), "box_max": (n, 3), "parent": (n,),
                  "slot": (n,), "children": (n, m), "n_points": (n,), "divisions": (L - 1, 3)}
        for name, shape in shapes.items():
            if getattr(self, name).shape != shape:
                return f"{name} has shape {getattr(self, name).shape}, expected {shape}"
        if n == 0 or self.depth[0] != 0 or self.parent[0] != -1:
            return "node 0 is not a root"
        for name in ("origin", "R_box_world", "box_min", "box_max"):
            if not np.all(np.isfinite(getattr(self, name))):
                return f"{name} holds non-finite values"
        if not np.allclose(self.R_box_world @ self.R_box_world.T, np.eye(3), atol=1e-5):
            return "R_box_world is not a rotation"
        if np.any(self.box_min > self.box_max):
            return "a node box has min > max"
        if np.any(np.diff(self.depth) < 0) or self.depth.max() != L - 1:
            return f"node depths are not sorted 0..{L - 1}"
        if np.any(np.prod(self.divisions, axis=1) != m):
            return f"divisions {self.divisions.tolist()} do not give {m} children per node"
        kids = self.children
        if np.any((kids < -1) | (kids >= n)):
            return "a child index lies outside the tree"
        rows, slots = np.nonzero(kids >= 0)
        c = kids[rows, slots]
        if np.any(self.parent[c] != rows) or np.any(self.slot[c] != slots) or np.any(self.depth[c] != self.depth[rows] + 1):
            return "children and parents disagree"
        p = self.parent[1:]
        if np.any((p < 0) | (p >= n)) or np.any(kids[p, np.clip(self.slot[1:], 0, m - 1)] != np.arange(1, n)):
            return "a node is not its parent's child"
        if np.any(kids[self.depth == L - 1] >= 0):
            return "a leaf has children"
        return None

    def summary(self) -> str:
        per = [int(np.sum(self.depth == k)) for k in range(self.levels)]
        return json.dumps({"levels": self.levels, "branching": self.branching, "nodes_per_depth": per})
