"""The maps a configured node answers in: one map directory, or a map set of several rooms.

``map_dir`` names either a map built by ``nr-reloc map`` or a map set (``nr-reloc mapset
create``). :class:`NodeMaps` gives the rest of the node one view of both:

- a single map has one id (its directory name) and its frame is the ``map_frame`` parameter;
- a map set has the ids and map frames its ``mapset.json`` names; each answer's pose is in the
  frame of the map that accepted the frame (:class:`~nr_reloc.multimap.MultiMapRelocalizer`),
  which the node uses as the pose's ``header.frame_id`` and the TF parent.

:meth:`NodeMaps.solve` is the one call the solver thread makes per frame. A request may restrict
the search to one map id; a prior pose is given in a map's frame, which names its map.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from nr_reloc.frame import Frame
from nr_reloc.mapset import default_map_id
from nr_reloc.result import RelocalizationResult


@dataclass
class Answer:
    """One frame's answer: the result and the map its pose is in.

    Attributes:
        result: the solver's RelocalizationResult (``T_world_cam`` is ``T_<map frame>_cam``).
        map_id: the map of an accepted pose; "" when the frame failed.
        map_frame: that map's TF frame; "" when the frame failed.
        candidates: with a map set, per searched map: ``map_id``, ``score``, ``tried``,
            ``success``, ``reason``, ``evidence`` (empty for a single map).
    """

    result: RelocalizationResult
    map_id: str = ""
    map_frame: str = ""
    candidates: list[dict[str, Any]] = field(default_factory=list)


class NodeMaps:
    """The node's solver with the ids and frames of its maps.

    Args:
        solver: a single-map relocalizer (``relocalize(frame, prior_T_world_cam=None)``, e.g.
            nr_reloc.pipeline.Relocalizer or a test double) or a MultiMapRelocalizer.
        map_dir: the configured ``map_dir``.
        map_frame: the ``map_frame`` parameter, the frame of a single map's poses.
    """

    def __init__(self, solver: Any, map_dir: str, map_frame: str):
        self.solver = solver
        self.is_set = hasattr(solver, "map_set")
        if self.is_set:
            entries = solver.map_set.entries()
            self.frames = {e.id: e.map_frame for e in entries}
        else:
            self.frames = {default_map_id(map_dir) if map_dir else "map": map_frame}
        self.ids = list(self.frames)
        self.map_of_frame = {f: i for i, f in self.frames.items()}

    @property
    def config(self):
        """The pipeline config the relocalizer.* parameters change live (None for a solver without one).

        A map set shares one RelocalizerConfig among all its loaded maps, so a change reaches each.
        """
        if self.is_set:
            return self.solver.relocalizer_config
        return getattr(self.solver, "config", None)

    def loaded_maps(self) -> list[str]:
        """Ids of the maps in memory, least recently used first (a single map: its id)."""
        if self.is_set:
            return [m["map_id"] for m in self.solver.loaded_maps()]
        return list(self.ids)

    def load_summary(self) -> dict[str, str]:
        """Diagnostics values of the map memory: loaded maps, their MB, loads so far and seconds spent."""
        if not self.is_set:
            return {"loaded_maps": ", ".join(self.ids)}
        loaded = self.solver.loaded_maps()
        return {"map_set_maps": str(len(self.ids)),
                "loaded_maps": ", ".join(m["map_id"] for m in loaded) or "none",
                "loaded_maps_mb": f"{sum(m['mb'] for m in loaded):.0f}",
                "map_loads": str(len(self.solver.load_log)),
                "map_load_seconds": f"{self.solver.load_seconds:.2f}"}

    def scene(self, map_id: str):
        """The scene model of loaded map ``map_id`` (for ``~/map_cloud``), or None."""
        if not self.is_set:
            return getattr(self.solver, "scene", None)
        m = self.solver.loaded(map_id)
        return None if m is None else m.relocalizer.scene

    def solve(self, frame: Frame, prior: np.ndarray | None = None, prior_map_id: str = "",
              map_id: str = "") -> Answer:
        """Relocalize ``frame``.

        Args:
            frame: the RGB-D frame.
            prior: optional (4, 4) T_<map frame>_cam guess in map ``prior_map_id``.
            prior_map_id: the map of the prior ("" = the only map, or ``map_id``).
            map_id: search only this map ("" = every map).
        Raises:
            NrRelocError: the solver refused the frame or the prior.
        """
        if not self.is_set:
            res = self.solver.relocalize(frame, prior_T_world_cam=prior)
            ok = bool(res.success)
            return Answer(res, self.ids[0] if ok else "", self.frames[self.ids[0]] if ok else "")
        r = self.solver.relocalize(frame, map_id=map_id or None, prior_T_world_cam=prior,
                                   prior_map_id=prior_map_id or map_id or None)
        cands = [{"map_id": c.map_id, "score": round(c.score, 3), "tried": c.tried, "success": c.success,
                  "reason": c.reason, "evidence": round(c.evidence, 3),
                  "chroma_agreement": round(c.chroma_agreement, 3) if c.chroma_agreement == c.chroma_agreement else None} for c in r.candidates]
        if not r.success:
            return Answer(r.result, "", "", cands)
        return Answer(r.result, r.map_id, r.map_frame, cands)
