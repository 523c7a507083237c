"""Query-time routing: pixels of an RGB-D frame down the space partition to their most likely leaves.

Multi-leaf routing (Dong et al., CVPR 2021, sec. 3.4): each pixel keeps the ``top_k`` routes of highest
accumulated probability (the product of the routing probabilities along the route). A route whose node
says "outlier" (the outlier class has the highest probability, or with ``outlier_threshold`` set, an
outlier probability of at least that) is dropped; a pixel with no route left, or with too few usable
context points, is an outlier (``inlier_mask`` False).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from nr_reloc.features import PreparedImage, prepare_image, sample_context
from nr_reloc.frame import Frame
from nr_reloc.mapdir import MapDirectory, MapError
from nr_reloc.partition import SpacePartitionTree
from nr_reloc.routing import SECTION, LevelSpec, RoutingNetwork, load_checkpoint, network_from_checkpoint


@dataclass
class RoutingOutput:
    """Routing of Q query pixels of one frame.

    Attributes:
        pixels: (Q, 2) int64 (u, v) full-resolution pixel coordinates.
        points_cam: (Q, 3) float32 camera-frame points (metres) of the pixels.
        colors: (Q, 3) uint8 RGB.
        leaf_ids: (Q, k) int64 leaf node indices of the tree, best first; -1 = no route.
        leaf_probs: (Q, k) float32 accumulated route probabilities (0 where no route).
        inlier_mask: (Q,) bool, False where the outlier class won on every route (or the pixel lacked context).
        timings_ms: wall time per stage: "prepare", "level_1" .. "level_L", "total".
    """

    pixels: np.ndarray
    points_cam: np.ndarray
    colors: np.ndarray
    leaf_ids: np.ndarray
    leaf_probs: np.ndarray
    inlier_mask: np.ndarray
    timings_ms: dict = field(default_factory=dict)


def sample_queries(im: PreparedImage, n_queries: int, rng: np.random.Generator) -> np.ndarray:
    """(Q, 2) int64 (row, col) of ``min(n_queries, valid)`` valid sub-image pixels of ``im``, drawn
    uniformly without replacement, sorted."""
    valid = np.flatnonzero(im.valid.reshape(-1))
    n = min(int(n_queries), len(valid))
    flat = np.sort(rng.choice(valid, n, replace=False)) if n else np.zeros(0, np.int64)
    return np.stack(np.divmod(flat, im.valid.shape[1]), axis=1).astype(np.int64)


def check_outlier_threshold(value) -> float | None:
    """``value`` as a routing outlier threshold: None (the argmax rule) or a number in (0, 1]."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 < float(value) <= 1.0:
        raise ValueError(f"outlier_threshold must be null or a number in (0, 1], got {value!r}")
    return float(value)


class NeuralRouter:
    """The trained tree: space partition + one routing network per level.

    ``outlier_threshold``: None (the default, the paper's rule) drops a route whose node gives the outlier
    class the highest probability; a number t in (0, 1] drops it when the outlier probability is >= t
    (a lower t rejects more pixels, changed and static alike: an operating point of the outlier class).
    """

    def __init__(self, tree: SpacePartitionTree, networks: list[RoutingNetwork], specs: list[LevelSpec],
                 stride: int = 4, normal_window: int = 5, device: str | torch.device = "cpu",
                 min_context_points: int = 8, batch_queries: int = 4096, outlier_threshold: float | None = None):
        if len(networks) != tree.levels - 1:
            raise MapError(f"{len(networks)} routing networks for a tree of {tree.levels - 1} routing levels")
        self.tree = tree
        self.device = torch.device(device)
        self.networks = [n.to(self.device).eval() for n in networks]
        self.specs = specs
        self.stride = int(stride)
        self.normal_window = int(normal_window)
        self.min_context_points = int(min_context_points)
        self.batch_queries = int(batch_queries)
        self.outlier_threshold = check_outlier_threshold(outlier_threshold)
        self._routes = torch.from_numpy(tree.routes(np.arange(tree.n_nodes))).to(self.device)
        self._child_mask = torch.from_numpy(tree.child_mask()).to(self.device)
        self._children = torch.from_numpy(tree.children).to(self.device)

    @classmethod
    def load(cls, map_dir: str | os.PathLike | MapDirectory, device: str = "cpu",
             outlier_threshold: float | None = None) -> "NeuralRouter":
        """Load the tree (section "tree") and the routing checkpoints (section "routing") of a map."""
        md = map_dir if isinstance(map_dir, MapDirectory) else MapDirectory(map_dir)
        tree = SpacePartitionTree.load(md)
        sec = md.section(SECTION)
        if len(sec.get("levels", [])) != tree.levels - 1:
            raise MapError(f"{md.path}/manifest.json: the routing section lists {len(sec.get('levels', []))} networks "
                           f"for a tree of {tree.levels - 1} routing levels")
        nets, specs = [], []
        for d, name in enumerate(sec.get("levels", [])):
            path = md.section_dir(SECTION) / name
            ck = load_checkpoint(path)
            if not ck.get("complete"):
                raise MapError(f"{path}: level {d + 1} training did not finish (nr-reloc train --resume)")
            if ck.get("n_nodes") != tree.n_nodes or int(ck.get("depth", -1)) != d:
                raise MapError(f"{path}: checkpoint does not belong to this map's tree")
            if ck.get("branching") != tree.branching:
                raise MapError(f"{path}: the network routes to {ck.get('branching')} children but the tree has "
                               f"{tree.branching} per node")
            net = network_from_checkpoint(ck, path)
            bad = [k for k, v in net.state_dict().items() if v.is_floating_point() and not torch.isfinite(v).all()]
            if bad:
                raise MapError(f"{path}: the network weights hold non-finite values ({bad[0]})")
            try:
                pattern, radius, extent = ck["pattern"].numpy(), float(ck["radius"]), float(ck["extent"])
            except (KeyError, AttributeError, TypeError, ValueError) as e:
                raise MapError(f"{path}: checkpoint lacks its context pattern or radii ({e})") from None
            if (pattern.ndim != 2 or pattern.shape != (net.config.n_context, 2) or not np.all(np.isfinite(pattern))
                    or not (np.isfinite(radius) and radius > 0 and np.isfinite(extent) and extent > 0)):
                raise MapError(f"{path}: the context pattern or radii are invalid")
            nets.append(net)
            specs.append(LevelSpec(d, pattern, radius, extent))
        return cls(tree, nets, specs, sec.get("stride", 4), sec.get("normal_window", 5), device,
                   nets[0].config.min_context_points if nets else 8, outlier_threshold=outlier_threshold)

    # ------------------------------------------------------------------ helpers
    def prepare(self, frame: Frame) -> PreparedImage:
        return prepare_image(frame, self.stride, self.normal_window)

    def _encode(self, im: PreparedImage, rc: np.ndarray, d: int):
        spec = self.specs[d]
        cs = sample_context(im.color[None], im.points_cam[None], im.normals[None], im.valid[None],
                            im.intrinsics.fx, np.zeros(len(rc), np.int64), rc, spec.pattern, spec.radius,
                            spec.extent, self.min_context_points)
        q, c, m = cs.network_inputs()
        dev = self.device
        emb = self.networks[d].encode(torch.from_numpy(q).to(dev), torch.from_numpy(c).to(dev),
                                      torch.from_numpy(m).to(dev))
        return emb, torch.from_numpy(cs.enough).to(dev)

    def _node_probs(self, d: int, emb: torch.Tensor, pair_query: torch.Tensor, pair_node: torch.Tensor):
        """Softmax over (children, outlier) of P (query, node) pairs -> (P, branching + 1)."""
        net = self.networks[d]
        uniq, inv = torch.unique(pair_node, return_inverse=True)
        params = net.hyper(net.identity(self._routes[uniq]))
        logits = net.classify(emb, params, inv, self._child_mask[pair_node], pair_query)
        return torch.softmax(logits, dim=1)

    @torch.no_grad()
    def node_probabilities(self, im: PreparedImage, rc: np.ndarray, depth: int, nodes: np.ndarray) -> np.ndarray:
        """Probabilities (Q, branching + 1) of the depth-``depth`` network for pixels ``rc`` (Q, 2) (row, col)
        asked about ``nodes`` (Q,) (used to measure per-level accuracy given the true node)."""
        emb, _ = self._encode(im, rc, depth)
        q = torch.arange(len(rc), device=self.device)
        return self._node_probs(depth, emb, q, torch.from_numpy(np.asarray(nodes, np.int64)).to(self.device)).cpu().numpy()

    # ------------------------------------------------------------------ routing
    @torch.no_grad()
    def route_pixels(self, im: PreparedImage, rc: np.ndarray, top_k: int = 4, timings: dict | None = None):
        """Route sub-image pixels ``rc`` (Q, 2) (row, col); returns leaf_ids (Q, k), leaf_probs (Q, k),
        inlier_mask (Q,) as numpy arrays."""
        Q, k, m = len(rc), int(top_k), self.tree.branching
        if k < 1:
            raise ValueError(f"top_k must be >= 1, got {top_k}")
        dev = self.device
        ids_all = torch.full((Q, k), -1, dtype=torch.int64)
        probs_all = torch.zeros((Q, k), dtype=torch.float32)
        for s in range(0, Q, self.batch_queries):
            sl = slice(s, min(Q, s + self.batch_queries))
            n = sl.stop - sl.start
            beam_node = torch.zeros((n, 1), dtype=torch.int64, device=dev)
            beam_prob = torch.ones((n, 1), dtype=torch.float32, device=dev)
            for d in range(self.tree.levels - 1):
                t0 = time.perf_counter()
                # Queries whose every route ended (outlier class, empty child) need no encoding.
                live = torch.nonzero((beam_prob > 0).any(dim=1), as_tuple=True)[0]
                emb_live, enough_live = self._encode(im, rc[sl][live.cpu().numpy()], d)
                emb = emb_live.new_zeros((n, emb_live.shape[1]))
                emb[live] = emb_live
                enough = torch.zeros(n, dtype=torch.bool, device=dev)
                enough[live] = enough_live
                alive = (beam_prob > 0) & enough[:, None]
                qi, bi = torch.nonzero(alive, as_tuple=True)
                B = beam_node.shape[1]
                cand = torch.zeros((n, B, m), dtype=torch.float32, device=dev)
                if len(qi):
                    nodes = beam_node[qi, bi]
                    p = self._node_probs(d, emb, qi, nodes)
                    if self.outlier_threshold is None:
                        keep = p.argmax(dim=1) != m  # a route that picks the outlier class is dropped
                    else:
                        keep = p[:, m] < self.outlier_threshold
                    score = beam_prob[qi, bi, None] * p[:, :m] * keep[:, None]
                    cand[qi, bi] = score * self._child_mask[nodes]
                flat = cand.reshape(n, B * m)
                kk = min(k, B * m)
                top_p, top_i = torch.topk(flat, kk, dim=1)
                parent = torch.gather(beam_node, 1, top_i // m)
                child = self._children[parent.clamp(min=0), top_i % m]
                ok = (top_p > 0) & (child >= 0)
                beam_node = torch.where(ok, child, torch.full_like(child, -1))
                beam_prob = torch.where(ok, top_p, torch.zeros_like(top_p))
                if timings is not None:
                    key = f"level_{d + 1}"
                    timings[key] = timings.get(key, 0.0) + (time.perf_counter() - t0) * 1e3
            ids_all[sl, : beam_node.shape[1]] = beam_node.cpu()
            probs_all[sl, : beam_node.shape[1]] = beam_prob.cpu()
        inlier = (probs_all > 0).any(dim=1)
        return ids_all.numpy(), probs_all.numpy(), inlier.numpy()

    def route(self, frame: Frame, n_queries: int = 1024, top_k: int = 4,
              rng: np.random.Generator | None = None) -> RoutingOutput:
        """Sample ``n_queries`` valid pixels of ``frame`` (uniformly, without replacement, on the strided
        sub-image) and route them; see :class:`RoutingOutput`. ``rng`` defaults to a fixed seed (0)."""
        t_start = time.perf_counter()
        rng = rng if rng is not None else np.random.default_rng(0)
        im = self.prepare(frame)
        rc = sample_queries(im, n_queries, rng)
        timings = {"prepare": (time.perf_counter() - t_start) * 1e3}
        ids, probs, inlier = self.route_pixels(im, rc, top_k, timings)
        timings["total"] = (time.perf_counter() - t_start) * 1e3
        return RoutingOutput(
            pixels=im.full_res_uv(rc),
            points_cam=im.points_cam[rc[:, 0], rc[:, 1]].astype(np.float32),
            colors=im.color[rc[:, 0], rc[:, 1]].astype(np.uint8),
            leaf_ids=ids, leaf_probs=probs, inlier_mask=inlier, timings_ms=timings,
        )
