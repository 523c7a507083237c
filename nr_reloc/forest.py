"""The neural forest (Dong et al., CVPR 2021, appendix A): several trees over differently oriented root boxes.

Every tree (space partition + routing networks + leaf modes) routes the same query pixels on its own;
the routes are pooled: a query's candidate leaves are the top-k leaves of each tree, and the modes of all
of them go into one RANSAC. The leaves of tree ``t`` are numbered after the nodes of trees ``0 .. t-1``
(``node_offsets``), so one pooled :class:`~nr_reloc.leaves.LeafModes` serves the whole forest and the
relocalizer does not know whether it talks to a tree or a forest.

Map layout: tree 0 is the map's own ``tree``, ``routing`` and ``leaves`` sections (a one-tree map is a
plain map, and maps written before forests existed load as one); tree ``t >= 1`` lives in the sub-map
``forest/tree_<t>/`` with the same three sections, listed in the manifest's ``forest`` section. Tree
``t`` of ``n`` has its root box turned by ``90 * t / n`` degrees about the box's shortest axis
(``TreeConfig.root_yaw_deg``): a box turned by 90 degrees partitions like the unturned one.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from nr_reloc.frame import Frame
from nr_reloc.leaves import LeafModes
from nr_reloc.mapdir import MapDirectory, MapError
from nr_reloc.router import NeuralRouter, RoutingOutput, sample_queries

SECTION = "forest"


def forest_yaws_deg(n_trees: int) -> list[float]:
    """Root-box turn (degrees) of each of ``n_trees`` trees: evenly spread over [0, 90)."""
    return [90.0 * t / n_trees for t in range(n_trees)]


def tree_subdir(t: int) -> str:
    """Sub-map directory (relative to the map) of forest tree ``t >= 1``."""
    return f"forest/tree_{t}"


class NeuralForest:
    """Several NeuralRouters over one scene, routed independently, routes pooled (see the module doc)."""

    def __init__(self, routers: list[NeuralRouter]):
        if not routers:
            raise MapError("a neural forest needs at least one tree")
        first = routers[0]
        for r in routers[1:]:
            if (r.stride, r.normal_window) != (first.stride, first.normal_window):
                raise MapError("the trees of a forest must be trained on the same sub-image (stride, normal_window)")
        self.routers = routers
        #: (T,) int64 first pooled node id of each tree's nodes
        self.node_offsets = np.concatenate([[0], np.cumsum([r.tree.n_nodes for r in routers])[:-1]]).astype(np.int64)

    @property
    def n_trees(self) -> int:
        return len(self.routers)

    def route(self, frame: Frame, n_queries: int = 1024, top_k: int = 4,
              rng: np.random.Generator | None = None) -> RoutingOutput:
        """Route the same ``n_queries`` sampled pixels through every tree (the sampling of
        :meth:`NeuralRouter.route`, so a forest of one tree routes exactly as that tree).

        Returns RoutingOutput with ``leaf_ids`` / ``leaf_probs`` of shape (Q, T * top_k): tree t's top-k
        routes in columns ``t * top_k ..``, leaf ids in pooled numbering (node id + ``node_offsets[t]``,
        -1 = none); ``inlier_mask`` True where at least one tree kept a route. ``timings_ms``: "prepare",
        "level_<d>" summed over the trees, "tree_<t>" per tree, "total".
        """
        t_start = time.perf_counter()
        rng = rng if rng is not None else np.random.default_rng(0)
        first = self.routers[0]
        im = first.prepare(frame)
        rc = sample_queries(im, n_queries, rng)
        timings = {"prepare": (time.perf_counter() - t_start) * 1e3}
        ids_all, probs_all, inlier = [], [], np.zeros(len(rc), bool)
        for t, router in enumerate(self.routers):
            t0 = time.perf_counter()
            ids, probs, ok = router.route_pixels(im, rc, top_k, timings)
            ids_all.append(np.where(ids >= 0, ids + self.node_offsets[t], -1))
            probs_all.append(probs)
            inlier |= ok
            timings[f"tree_{t}"] = (time.perf_counter() - t0) * 1e3
        timings["total"] = (time.perf_counter() - t_start) * 1e3
        return RoutingOutput(
            pixels=im.full_res_uv(rc),
            points_cam=im.points_cam[rc[:, 0], rc[:, 1]].astype(np.float32),
            colors=im.color[rc[:, 0], rc[:, 1]].astype(np.uint8),
            leaf_ids=np.concatenate(ids_all, axis=1), leaf_probs=np.concatenate(probs_all, axis=1),
            inlier_mask=inlier, timings_ms=timings,
        )


def pool_leaves(leaves: list[LeafModes]) -> LeafModes:
    """One LeafModes indexed by pooled node id: the trees' leaf modes one after the other (each indexed
    by its tree's node ids, as :meth:`LeafModes.fit_tree` writes them); the first tree's config."""
    if len(leaves) == 1:
        return leaves[0]
    mode_base = np.concatenate([[0], np.cumsum([lv.n_modes for lv in leaves])]).astype(np.int64)
    offsets = np.concatenate([lv.leaf_offsets[:-1] + mode_base[t] for t, lv in enumerate(leaves)] + [[mode_base[-1]]])
    cat = lambda name: np.concatenate([getattr(lv, name) for lv in leaves])
    return LeafModes(offsets, cat("means"), cat("covariances"), cat("weights"), cat("support"),
                     cat("leaf_point_counts"), cat("uninformative"), leaves[0].config)


def tree_dirs(md: MapDirectory) -> list[MapDirectory]:
    """The map directories holding the trees of ``md``: itself, then its forest sub-maps."""
    subs = md.section(SECTION).get("trees", []) if md.has_section(SECTION) else []
    return [md] + [MapDirectory(md.path / p) for p in subs]


def load_routing(map_dir: str | os.PathLike | MapDirectory, device: str = "cpu", outlier_threshold: float | None = None):
    """The router and leaf modes of a map: (NeuralRouter, LeafModes) for a one-tree map (including maps
    written before forests), (NeuralForest, pooled LeafModes) for a forest. ``outlier_threshold``: see
    :class:`nr_reloc.router.NeuralRouter`.

    Raises:
        MapError: a tree's section is missing or its leaf modes do not belong to its tree.
    """
    md = map_dir if isinstance(map_dir, MapDirectory) else MapDirectory(map_dir)
    dirs = tree_dirs(md)
    routers = [NeuralRouter.load(d, device=device, outlier_threshold=outlier_threshold) for d in dirs]
    leaves = [LeafModes.load(d) for d in dirs]
    for d, r, lv in zip(dirs, routers, leaves):
        if lv.n_leaves != r.tree.n_nodes:
            raise MapError(f"{Path(d.path)}: leaf modes for {lv.n_leaves} nodes, tree has {r.tree.n_nodes}")
    if len(routers) == 1:
        return routers[0], leaves[0]
    return NeuralForest(routers), pool_leaves(leaves)
