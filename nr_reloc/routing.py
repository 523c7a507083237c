"""The routing function of one tree level (Dong et al., CVPR 2021, sec. 3.3.2).

One ``RoutingNetwork`` serves every node of its level:

- query branch: MLP on the query pixel's colour (3 -> 64 -> 128 -> 32 in the paper);
- context branch: MLP on each of the N context points (colour + point-pair feature, 7 -> 64 -> 128 -> 512)
  followed by a max-pool over the usable points;
- classifier on the concatenation (544 -> 2048 -> 1024 -> m + 1), each hidden layer normalised by a
  one-group GroupNorm whose per-channel scale and shift come from a HyperNetwork fed with the node's
  identity (its route from the root, one-hot per depth). The last class is "outlier": the pixel does not
  belong to this node. Children that do not exist (empty) are masked out of the softmax.

The context branch depends only on the query pixel, not on the node, so :meth:`RoutingNetwork.encode` runs
once per query and :meth:`RoutingNetwork.classify` once per (query, candidate node) pair.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from nr_reloc.config import Config, ConfigError, option
from nr_reloc.features import COLOR_FEATURES, CONTEXT_FEATURES, context_pattern
from nr_reloc.partition import SpacePartitionTree

MASKED_LOGIT = -1e9


def _nonempty(v: tuple) -> bool:
    return len(v) > 0


@dataclass
class RoutingNetworkConfig(Config):
    """Sizes of a routing network and of its context (defaults: the paper's, preset ``paper``)."""

    n_context: int = option(600, "context points per query (paper: 600)", ge=1)
    query_widths: tuple[int, ...] = option((64, 128, 32), "query-branch MLP widths (the last one is the query embedding "
                                           "size)", ge=1, check=(_nonempty, "non-empty"))
    context_widths: tuple[int, ...] = option((64, 128, 512), "context-branch MLP widths (the last one is the pooled "
                                             "context size)", ge=1, check=(_nonempty, "non-empty"))
    classifier_widths: tuple[int, ...] = option((2048, 1024), "hidden widths of the classifier, each followed by "
                                                "GroupNorm + ReLU", ge=1, check=(_nonempty, "non-empty"))
    hyper_widths: tuple[int, ...] = option((128,), "hidden widths of the HyperNetwork", ge=1, check=(_nonempty, "non-empty"))
    context_extent: float = option(0.342, "metres at 1 m depth spanned by the context pattern's radius (the authors' code: "
                                   "200 px at fx = 585); capped per level by the level radius", gt=0)
    min_context_points: int = option(8, "a query with fewer usable context points is not routed (too little evidence)",
                                     ge=0)


PRESETS: dict[str, RoutingNetworkConfig] = {
    # The paper's sizes; meant for a GPU (one 256-query step with N = 600 takes seconds on two CPU cores).
    "paper": RoutingNetworkConfig(),
    # Sized by measurement on a shared 2-core CPU (bench/bench_neural_tree.py; bench/README.md, *Neural
    # tree*): small enough to route a frame's queries and train a 4-level tree within minutes on a CPU,
    # where a larger context and wider layers routed markedly slower for no better refined pose.
    "cpu": RoutingNetworkConfig(
        n_context=32,
        query_widths=(32, 32),
        context_widths=(32, 64, 64),
        classifier_widths=(128, 128),
        hyper_widths=(64,),
    ),
}


def preset(name: str) -> RoutingNetworkConfig:
    if name not in PRESETS:
        raise ConfigError(f"unknown routing preset {name!r}; choose one of {sorted(PRESETS)}")
    return RoutingNetworkConfig.from_dict(PRESETS[name].to_dict())


@dataclass
class LevelSpec:
    """What a routing level needs besides its weights: its context pattern and radii."""

    depth: int
    pattern: np.ndarray  # (N, 2) float32 unit-disc offsets
    radius: float  # metres, 3-D context radius (the longest edge of the level's node boxes)
    extent: float  # metres at 1 m depth covered by the pattern radius

    @classmethod
    def for_level(cls, tree: SpacePartitionTree, depth: int, config: RoutingNetworkConfig, seed: int = 0):
        radius = tree.node_radius(depth)
        return cls(depth, context_pattern(config.n_context, seed * 1000 + 17 + depth), radius,
                   min(config.context_extent, radius))


def mlp(widths: list[int], last_relu: bool = True) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(widths) - 1):
        layers.append(nn.Linear(widths[i], widths[i + 1]))
        if i < len(widths) - 2 or last_relu:
            layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class HyperNetwork(nn.Module):
    """Node identity -> per-channel (scale, shift) of every classifier GroupNorm.

    Input: (U, depth * branching) float one-hot route of U nodes (a constant for the root).
    Output: list over normalisation layers of ((U, c) scale, (U, c) shift); scale starts near 1, shift near 0.
    """

    def __init__(self, in_dim: int, hidden: tuple, norm_widths: tuple):
        super().__init__()
        self.norm_widths = tuple(norm_widths)
        self.body = mlp([in_dim, *hidden], last_relu=True)
        self.head = nn.Linear(hidden[-1], 2 * sum(norm_widths))
        nn.init.normal_(self.head.weight, std=1e-2)
        nn.init.zeros_(self.head.bias)

    def forward(self, identity: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        out = self.head(self.body(identity))
        params, i = [], 0
        for c in self.norm_widths:
            params.append((1.0 + out[:, i:i + c], out[:, i + c:i + 2 * c]))
            i += 2 * c
        return params


class RoutingNetwork(nn.Module):
    """Routing function of the nodes of depth ``depth`` of a ``branching``-way tree.

    Classes ``0 .. branching - 1`` are child slots, class ``branching`` is the outlier class.
    """

    def __init__(self, config: RoutingNetworkConfig, depth: int, branching: int):
        super().__init__()
        self.config = config
        self.depth = int(depth)
        self.branching = int(branching)
        self.identity_dim = max(self.depth, 1) * self.branching
        self.query_mlp = mlp([COLOR_FEATURES, *config.query_widths])
        self.context_mlp = mlp([CONTEXT_FEATURES, *config.context_widths])
        emb = config.query_widths[-1] + config.context_widths[-1]
        widths = [emb, *config.classifier_widths]
        self.hidden = nn.ModuleList(nn.Linear(widths[i], widths[i + 1]) for i in range(len(widths) - 1))
        self.out = nn.Linear(widths[-1], self.branching + 1)
        self.hyper = HyperNetwork(self.identity_dim, config.hyper_widths, tuple(config.classifier_widths))

    @property
    def n_classes(self) -> int:
        return self.branching + 1

    def encode(self, query: torch.Tensor, context: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Node-independent embedding of Q queries.

        Args: query (Q, 3) colour input; context (Q, N, 7); mask (Q, N) bool usable context points.
        Returns: (Q, query_width + context_width) float32.
        """
        q = self.query_mlp(query)
        # Only usable context points go through the MLP (about half of them on real frames); the
        # others stay 0, and as post-ReLU features are >= 0 the max-pool then ignores them.
        rows, cols = torch.nonzero(mask, as_tuple=True)
        feats = self.context_mlp(context[rows, cols])
        pooled = feats.new_zeros((mask.shape[0], feats.shape[-1]))
        pooled = pooled.scatter_reduce(0, rows[:, None].expand_as(feats), feats, "amax", include_self=True)
        return torch.cat([q, pooled], dim=1)

    def identity(self, routes: torch.Tensor) -> torch.Tensor:
        """(U, levels - 1) int64 routes (slots, -1 beyond the node's depth) -> (U, identity_dim) one-hot."""
        U = routes.shape[0]
        out = torch.zeros(U, self.identity_dim, dtype=torch.float32, device=routes.device)
        if self.depth == 0:
            return out
        r = routes[:, : self.depth]
        cols = torch.arange(self.depth, device=routes.device) * self.branching + r.clamp(min=0)
        out.scatter_(1, cols, (r >= 0).to(torch.float32))
        return out

    def classify(self, embedding: torch.Tensor, node_params: list, pair_node: torch.Tensor,
                 child_mask: torch.Tensor, pair_query: torch.Tensor | None = None) -> torch.Tensor:
        """Logits of P (query, node) pairs.

        Args:
            embedding: (Q, D) query embeddings.
            node_params: HyperNetwork output for U unique nodes.
            pair_node: (P,) int64 index into the U nodes.
            child_mask: (P, branching) bool, existing children of each pair's node.
            pair_query: (P,) int64 index into the Q queries; None: pair i is query i (P = Q).
        Returns: (P, branching + 1) logits, empty children set to a large negative value.
        """
        x = embedding
        for i, (layer, (scale, shift)) in enumerate(zip(self.hidden, node_params)):
            x = nn.functional.group_norm(layer(x), 1)
            if i == 0 and pair_query is not None:
                # The first layer and its normalization see the query alone: once per query, not
                # once per candidate node (a quarter of the rows with four routes per query).
                x = x[pair_query]
            x = torch.relu(x * scale[pair_node] + shift[pair_node])
        logits = self.out(x)
        full_mask = torch.cat([child_mask, torch.ones_like(child_mask[:, :1])], dim=1)
        return logits.masked_fill(~full_mask, MASKED_LOGIT)

    def forward(self, query, context, mask, routes, child_mask) -> torch.Tensor:
        """One (query, node) pair per row: query (Q, 3), context (Q, N, 7), mask (Q, N), routes (Q, levels-1)
        int64 node identity, child_mask (Q, branching) bool -> (Q, branching + 1) logits."""
        uniq, inverse = torch.unique(routes, dim=0, return_inverse=True)
        params = self.hyper(self.identity(uniq))
        return self.classify(self.encode(query, context, mask), params, inverse, child_mask)


# ---------------------------------------------------------------------- checkpoints (map section "routing")
CHECKPOINT_FORMAT_VERSION = 1
CHECKPOINT_KIND = "nr_reloc.routing_network"
SECTION = "routing"


def checkpoint_name(depth: int) -> str:
    return f"level_{depth}.pt"


def save_checkpoint(path, payload: dict[str, Any]) -> None:
    """Write a checkpoint atomically; ``payload`` holds only tensors, numbers, strings, lists and dicts
    (so it loads with ``torch.load(weights_only=True)``)."""
    from pathlib import Path

    path = Path(path)
    payload = dict(payload, format_version=CHECKPOINT_FORMAT_VERSION, kind=CHECKPOINT_KIND)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)


def load_checkpoint(path, map_location="cpu") -> dict[str, Any]:
    """Read a routing checkpoint with ``torch.load(weights_only=True)``.

    Raises:
        MapError: the file is missing, corrupt, not a routing checkpoint, or of another format version.
    """
    from pathlib import Path

    from nr_reloc.mapdir import MapError

    path = Path(path)
    if not path.is_file():
        raise MapError(f"routing checkpoint {path} does not exist (train the map first: nr-reloc train)")
    try:
        ck = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # torch.load raises many kinds for a damaged file (UnpicklingError, KeyError, ...)
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise MapError(f"routing checkpoint {path} is corrupt or not a checkpoint ({first})") from None
    if not isinstance(ck, dict) or ck.get("kind") != CHECKPOINT_KIND:
        raise MapError(f"{path} is not an nr_reloc routing checkpoint")
    if ck.get("format_version") != CHECKPOINT_FORMAT_VERSION:
        raise MapError(f"routing checkpoint {path} has format_version {ck.get('format_version')!r}; "
                       f"this nr_reloc reads version {CHECKPOINT_FORMAT_VERSION}")
    return ck


def network_from_checkpoint(ck: dict[str, Any], path="checkpoint") -> RoutingNetwork:
    """Rebuild the RoutingNetwork stored in a loaded checkpoint."""
    from nr_reloc.mapdir import MapError

    try:
        net = RoutingNetwork(RoutingNetworkConfig.from_dict(ck["network_config"]), int(ck["depth"]),
                             int(ck["branching"]))
        net.load_state_dict(ck["model"])
    except (KeyError, RuntimeError, ConfigError) as e:
        raise MapError(f"routing checkpoint {path} does not match its network ({e})") from None
    return net
