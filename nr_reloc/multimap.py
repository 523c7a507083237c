"""Relocalization against a map set: which room a frame was taken in, and where in it.

Per frame:

1. **Retrieval.** Every map of the set is scored by its colour descriptor (nr_reloc.retrieval), a
   histogram and one dot product per map, so ranking costs well under the pipeline's time
   whatever the set's size.
2. **Verification.** The full single-map pipeline (nr_reloc.pipeline.Relocalizer) runs on the
   best-ranked map. The next-ranked map is tried only where that answer leaves doubt: the map
   rejected the frame, or the next map scores within ``retrieval_margin`` of it, or the accepted
   pose's evidence is below ``confident_evidence``; at most ``top_k`` maps are tried, and none that
   scores more than ``max_score_gap`` below the best (its colours rule the room out).
3. **Decision.** A map's accepted pose must show the map's colours: its chroma agreement (the
   fraction of the frame's points near the model whose chromaticity, white balance compensated,
   matches the model point's; ``ColourCheck.chroma_agreement``) must reach ``min_chroma_agreement``,
   else the pose counts as rejected by its map (``low_evidence``): it fits the depth of a room of
   the same shape, and often its grey-level patterns too (rooms furnished alike), not its colours.
   A pose's evidence is its refinement fitness times the colour agreement (grey-level correlation
   with the scene model's point colours, clipped at 0) at that pose; optionally (``min_evidence``,
   off by default) a pose with less also counts as rejected. Where several maps accept the frame,
   the one whose evidence is higher by ``evidence_margin`` wins; otherwise the best one is answered
   with ``uncertain`` set and its covariance widened by an isotropic term of ``uncertain_sigma_m`` /
   ``uncertain_sigma_deg`` (the ``maps`` covariance term): the frame may be in another room, so its
   pose in this one is only a hint. Optionally (``clear_lead``, off by default) a pose whose map's
   retrieval score leads every other map's by that much is not held to ``min_evidence``. A frame no
   tried map accepts fails with the reason ``no_map``, each map's own reason kept in the candidates.

Maps load lazily (``Relocalizer.from_map_dir``) under a budget of maps and optionally of megabytes,
the least recently used evicted first; load time is measured per map.
"""

from __future__ import annotations

import dataclasses
import gc
import logging
import os
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from nr_reloc.camera import Intrinsics
from nr_reloc.confidence import sigmas
from nr_reloc.config import Config, option
from nr_reloc.errors import NrRelocError
from nr_reloc.frame import Frame
from nr_reloc.mapset import MapSet
from nr_reloc.pipeline import Relocalizer, RelocalizerConfig
from nr_reloc.refine.acceptance import ColourCheck
from nr_reloc.result import RelocalizationResult
from nr_reloc.retrieval import frame_histogram, scores

log = logging.getLogger("nr_reloc.multimap")
#: a camera for the one ray that makes a loaded map's ray caster build its BVH
_ONE_RAY_CAMERA = Intrinsics(1.0, 1.0, 0.5, 0.5, 1, 1)

#: the reason of a frame that no tried map accepts
NO_MAP = "no_map"
#: the start of a candidate's reason when its map accepted the frame with too little evidence
LOW_EVIDENCE = "low_evidence"
#: the start of the reason of a request restricted to a map id the set does not hold
UNKNOWN_MAP = "unknown_map"


@dataclass
class MultiMapConfig(Config):
    """Retrieval, verification and memory settings of a MultiMapRelocalizer."""

    config_name = "multi-map config"

    top_k: int = option(2, "maps the full pipeline may run on per frame, best-ranked first", ge=1)
    retrieval_stride: int = option(2, "every n-th pixel (in both directions) of a frame goes into its colour histogram",
                                   ge=1)
    retrieval_margin: float = option(0.5, "the next-ranked map is tried too when its retrieval score is within this "
                                     "of the accepted map's (nats per pixel)", ge=0.0)
    max_score_gap: float | None = option(1.0, "a map scoring more than this below the best-ranked one (nats per pixel) "
                                         "is not tried, even within top_k (null: no limit): its colours say the "
                                         "frame is not of that room", ge=0.0)
    confident_evidence: float = option(0.5, "an accepted pose with less evidence (fitness x colour agreement) than "
                                       "this has the next-ranked map tried too", ge=0.0, le=1.0)
    min_chroma_agreement: float = option(0.25, "an accepted pose whose chroma agreement (fraction of the frame's points "
                                         "near the model whose white-balanced chromaticity matches the model's within "
                                         "chroma_tolerance) is below this, or could not be measured, is taken for a frame "
                                         "of another room of the same shape and counts as rejected by its map (reason "
                                         "low_evidence); bench/bench_multimap_calibration.py chooses it on frames no bench "
                                         "reports, between the rooms of the set and rooms outside it", ge=0.0, le=1.0)
    chroma_tolerance: float = option(0.06, "L1 distance of two chromaticities (r, g, b) / (r + g + b) below which a frame "
                                     "point's colour counts as its model point's", gt=0.0, le=2.0)
    min_evidence: float = option(0.0, "an accepted pose with less evidence (fitness x colour agreement) than this counts "
                                 "as rejected by its map too (reason low_evidence; 0 = off): on the frames "
                                 "bench/bench_multimap_calibration.py measures, the chroma rule leaves no frame of a room "
                                 "outside the set for it to reject, and an evidence floor rejects the least covered right "
                                 "poses of changed rooms", ge=0.0, le=1.0)
    clear_lead: float | None = option(None, "null: min_evidence always applies; a value: a pose whose map's retrieval "
                                      "score leads every other map's by at least this (nats per pixel) is not held to "
                                      "min_evidence (it is held to min_chroma_agreement). Off: a frame of an unmapped "
                                      "room whose colours resemble one map's can lead by as much as a room's own frame",
                                      ge=0.0)
    evidence_margin: float = option(0.1, "where several maps accept a frame, the winner's evidence must exceed the "
                                    "runner-up's by this much, else the answer is uncertain", ge=0.0, le=1.0)
    uncertain_sigma_m: float = option(1.0, "1-sigma position (m) of the isotropic term added to the covariance of an "
                                      "answer two maps dispute", ge=0.0)
    uncertain_sigma_deg: float = option(30.0, "likewise its rotation, degrees", ge=0.0)
    max_loaded_maps: int = option(3, "maps kept loaded at once; the least recently used is evicted first", ge=1)
    max_loaded_mb: float | None = option(None, "null, or a budget of loaded maps in MB (a map counts as the larger of "
                                         "its size on disk and the memory its load took); a single map over the "
                                         "budget still loads", gt=0.0)
    mmap_threshold_kb: int | None = option(1024, "where maps can be evicted (the set holds more than max_loaded_maps), "
                                           "blocks of at least this many KiB get a memory mapping of their own (glibc's "
                                           "M_MMAP_THRESHOLD, for the whole process): glibc otherwise raises that threshold "
                                           "whenever a large block is freed, so after an eviction the next map's arrays come "
                                           "from the heap and the evicted map's pages stay behind as fragments (null: leave "
                                           "malloc as it is)", ge=64, le=32768)
    device: str = option("cpu", "torch device the routing networks run on")


@dataclass
class Candidate:
    """One map's part in a frame's answer.

    Attributes:
        map_id: the map.
        rank: its retrieval rank (0: best), among the maps searched.
        score: its retrieval score, mean log-likelihood of the frame's colours (nats per pixel).
        lead: its score minus the best score of every other map of the set (inf in a one-map set).
        tried: whether the full pipeline ran on it.
        success / reason: the pipeline's verdict on it (``"not tried"`` when it did not run).
        evidence: fitness x clipped colour agreement of its accepted pose (0 when not accepted).
        fitness / colour_agreement: the two factors (colour agreement nan where it could not be measured).
        chroma_agreement: fraction of the pose's colour pairs whose chromaticity matches (nan where
            not measured).
        ms: its pipeline's wall time (0 when not tried), load excluded.
    """

    map_id: str
    rank: int
    score: float
    lead: float = float("inf")
    tried: bool = False
    success: bool = False
    reason: str = "not tried"
    evidence: float = 0.0
    fitness: float = 0.0
    colour_agreement: float = float("nan")
    chroma_agreement: float = float("nan")
    ms: float = 0.0


@dataclass
class MultiMapResult:
    """Outcome of relocalizing one frame against a map set.

    Attributes:
        map_id: the map the pose is in (None when the frame failed).
        map_frame: that map's TF frame (None when it failed).
        result: the chosen map's RelocalizationResult (its covariance widened and ``uncertain`` set
            where two maps dispute the frame); on failure a failed result whose reason is ``no_map``,
            ``unknown_map: ...``, or a restricted request's map's own reason.
        candidates: every searched map, in retrieval order.
        timings_ms: ``retrieval``, ``load``, ``relocalize`` (summed over the maps tried),
            ``evidence`` and ``total``.
        disputed_by: the other maps that accepted the frame without clearly losing (empty unless uncertain).
    """

    map_id: str | None
    map_frame: str | None
    result: RelocalizationResult
    candidates: list[Candidate] = field(default_factory=list)
    timings_ms: dict[str, float] = field(default_factory=dict)
    disputed_by: list[str] = field(default_factory=list)

    @property
    def success(self) -> bool:
        return bool(self.result.success)

    @property
    def reason(self) -> str:
        return self.result.reason

    @property
    def uncertain(self) -> bool:
        return bool(self.result.uncertain)

    @property
    def tried(self) -> list[str]:
        """Ids of the maps the full pipeline ran on, in the order tried."""
        return [c.map_id for c in self.candidates if c.tried]


@dataclass
class LoadedMap:
    """A map held in memory: its relocalizer, and what loading it cost.

    ``colour`` is the colour check the evidence is measured with: None where the relocalizer refines
    (its refiner's own check is used, so the scene's colour grid is held once), a check of the
    scene's colours where it does not.
    """

    map_id: str
    relocalizer: Relocalizer
    colour: ColourCheck | None
    load_seconds: float
    mb: float


def rss_mb() -> float:
    """Resident memory of this process, MB (0 where /proc is not available)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return 0.0


def release_memory() -> None:
    """Collect and hand freed heap pages back to the system, so an eviction shows in the RSS."""
    gc.collect()
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def pin_mmap_threshold(kb: int) -> bool:
    """Fix glibc's mmap threshold at ``kb`` KiB (M_MMAP_THRESHOLD; it then no longer grows): every block at
    least that large is mapped on its own and unmapped when freed. False where it cannot be set (not glibc)."""
    try:
        import ctypes

        return bool(ctypes.CDLL("libc.so.6").mallopt(-3, int(kb) * 1024))  # -3: M_MMAP_THRESHOLD
    except (OSError, AttributeError):
        return False


def disk_mb(path: Path) -> float:
    """Size of the files under ``path``, MB."""
    return sum(f.stat().st_size for f in Path(path).rglob("*") if f.is_file()) / 2**20


class MultiMapRelocalizer:
    """Frame -> MultiMapResult, against every map of a MapSet."""

    def __init__(self, map_set: MapSet | str | os.PathLike, config: MultiMapConfig | None = None,
                 relocalizer_config: RelocalizerConfig | None = None):
        """
        Args:
            map_set: a loaded MapSet, or the path of one (read with MapSet.load).
            config: retrieval and memory settings (defaults if None).
            relocalizer_config: the single-map pipeline's settings, the same for every map.
        Raises:
            MapSetError: the set cannot be read.
        """
        self.map_set = map_set if isinstance(map_set, MapSet) else MapSet.load(map_set)
        self.config = config or MultiMapConfig()
        self.relocalizer_config = relocalizer_config or RelocalizerConfig()
        self._entries = {e.id: e for e in self.map_set.entries()}
        self._ids = list(self._entries)
        self._log_p = np.stack([self._entries[i].descriptor.log_p for i in self._ids]) if self._ids else np.zeros((0, 1))
        self._loaded: OrderedDict[str, LoadedMap] = OrderedDict()
        if self.config.mmap_threshold_kb is not None and len(self._ids) > self.config.max_loaded_maps:
            pin_mmap_threshold(self.config.mmap_threshold_kb)
        self._disk_mb: dict[str, float] = {}
        #: seconds each load of each map took (a map evicted and loaded again appears twice)
        self.load_log: list[tuple[str, float]] = []

    # ------------------------------------------------------------------ memory
    @property
    def load_seconds(self) -> float:
        """Total seconds spent loading maps so far."""
        return float(sum(s for _, s in self.load_log))

    def loaded_maps(self) -> list[dict[str, Any]]:
        """The maps in memory, least recently used first: ``map_id``, ``map_frame``, ``load_seconds``, ``mb``."""
        return [{"map_id": m.map_id, "map_frame": self._entries[m.map_id].map_frame,
                 "load_seconds": round(m.load_seconds, 3), "mb": round(m.mb, 1)} for m in self._loaded.values()]

    def loaded(self, map_id: str) -> LoadedMap | None:
        """Map ``map_id`` if it is in memory (loads nothing, leaves the eviction order as it is)."""
        return self._loaded.get(map_id)

    def _estimate_mb(self, map_id: str) -> float:
        if map_id not in self._disk_mb:
            self._disk_mb[map_id] = disk_mb(self._entries[map_id].path)
        return self._disk_mb[map_id]

    def _make_room(self, map_id: str) -> None:
        """Evict least recently used maps until ``map_id`` fits the budget beside the others."""
        cfg = self.config
        need = self._estimate_mb(map_id)
        evicted = False
        while self._loaded and (len(self._loaded) >= cfg.max_loaded_maps
                                or (cfg.max_loaded_mb is not None
                                    and sum(m.mb for m in self._loaded.values()) + need > cfg.max_loaded_mb)):
            old, m = self._loaded.popitem(last=False)
            log.info("evicted map '%s' (%.0f MB) to load '%s'", old, m.mb, map_id)
            del m
            evicted = True
        if evicted:
            release_memory()
        if cfg.max_loaded_mb is not None and need > cfg.max_loaded_mb:
            log.warning("map '%s' (about %.0f MB) is larger than max_loaded_mb = %.0f: loaded alone", map_id, need,
                        cfg.max_loaded_mb)

    def get(self, map_id: str) -> LoadedMap:
        """The loaded map ``map_id`` (loaded now, under the budget, if it is not); marks it most recently used.

        Raises:
            MapError: the map cannot be loaded.
        """
        m = self._loaded.get(map_id)
        if m is not None:
            self._loaded.move_to_end(map_id)
            return m
        self._make_room(map_id)
        e = self._entries[map_id]
        before = rss_mb()
        t = time.perf_counter()
        reloc = Relocalizer.from_map_dir(e.path, self.relocalizer_config, device=self.config.device)
        scene = reloc.scene
        colour = None if reloc.refiner is not None else ColourCheck(np.asarray(scene.points, np.float64), scene.colors)
        m = LoadedMap(map_id, reloc, colour, 0.0, 0.0)
        # The grid of the colour check, the ray caster and the ICP targets are built on first use: build
        # them now, so that their time and memory count as the map's load and not as the first frame's.
        check = self._colour_check(m)
        if check is not None:
            check.agreement((np.zeros((0, 3)), np.zeros(0)), np.eye(4), self.relocalizer_config.refine)
        # Open3D builds the ray caster's BVH on its first cast, not when the mesh is added: one ray.
        scene.render_depth(np.eye(4), _ONE_RAY_CAMERA, pixels=np.zeros((1, 2), np.int64))
        if reloc.refiner is not None:  # likewise the ICP targets (the map per stage, with normals)
            reloc.refiner.align(np.asarray(scene.points[:64], np.float64), np.eye(4))
        m.load_seconds = secs = time.perf_counter() - t
        m.mb = mb = max(self._estimate_mb(map_id), rss_mb() - before)
        self._loaded[map_id] = m
        self.load_log.append((map_id, secs))
        log.info("loaded map '%s' in %.2f s (%.0f MB)", map_id, secs, mb)
        return m

    # ---------------------------------------------------------------- frames
    def rank(self, frame: Frame, map_ids: list[str] | None = None) -> list[tuple[str, float]]:
        """(map id, retrieval score) of the maps ``map_ids`` (default all), best first."""
        ids = self._ids if map_ids is None else map_ids
        rows = [self._ids.index(i) for i in ids]
        s = scores(self._log_p[rows], frame_histogram(frame, self.config.retrieval_stride))
        order = np.argsort(-s, kind="stable")
        return [(ids[i], float(s[i])) for i in order]

    @staticmethod
    def _colour_check(m: LoadedMap) -> ColourCheck | None:
        """The colour check of map ``m``'s scene: its refiner's where it refines, else its own."""
        return m.relocalizer.refiner.colour_check if m.colour is None else m.colour

    def _evidence(self, m: LoadedMap, frame: Frame, res: RelocalizationResult) -> tuple[float, float, float]:
        """(evidence, colour agreement, chroma agreement) of an accepted pose in map ``m``; the
        colour agreement is the refiner's own where it measured one, else measured here at the pose."""
        check = self._colour_check(m)
        if check is None:
            return 0.0, float("nan"), float("nan")
        rcfg = self.relocalizer_config.refine
        samples = check.samples(frame.depth, frame.color, frame.intrinsics, rcfg, rgb=True)
        ncc = float(res.colour_agreement)
        if not np.isfinite(ncc) and samples is not None:
            ncc = check.agreement((samples[0], samples[1].mean(axis=1)), res.T_world_cam, rcfg)
        chroma = check.chroma_agreement(samples, res.T_world_cam, rcfg, self.config.chroma_tolerance)
        c = float(np.clip(ncc, 0.0, 1.0)) if np.isfinite(ncc) else 0.0
        return float(res.fitness) * c, float(ncc), float(chroma)

    def _low_evidence(self, c: Candidate) -> str | None:
        """Why candidate ``c``'s accepted pose is taken for a frame of another room, or None."""
        cfg = self.config
        if not c.chroma_agreement >= cfg.min_chroma_agreement:  # nan: the colours could not be compared
            return (f"{LOW_EVIDENCE}: chroma agreement {c.chroma_agreement:.3f} < min_chroma_agreement "
                    f"{cfg.min_chroma_agreement:.3f}")
        clear = cfg.clear_lead is not None and c.lead >= cfg.clear_lead
        if c.evidence < cfg.min_evidence and not clear:
            return f"{LOW_EVIDENCE}: evidence {c.evidence:.3f} < min_evidence {cfg.min_evidence:.3f}"
        return None

    def relocalize(self, frame: Frame, map_id: str | None = None, prior_T_world_cam: np.ndarray | None = None,
                   prior_map_id: str | None = None) -> MultiMapResult:
        """Relocalize one frame against the set (or only against ``map_id``).

        Args:
            frame: RGB-D frame (its T_world_cam, if any, is ignored).
            map_id: restrict the search to this map; an id the set does not hold fails with a
                reason starting ``unknown_map``.
            prior_T_world_cam: optional (4,4) pose guess, in the map ``prior_map_id`` (default:
                ``map_id``, or the only map of a one-map set); not used in other maps.
            prior_map_id: the map the prior is in.
        Returns:
            MultiMapResult.
        Raises:
            NrRelocError: ``prior_T_world_cam`` is not a rigid 4x4 transform.
            MapError: a map of the set cannot be loaded.
        """
        t0 = time.perf_counter()
        cfg = self.config
        timings = {"retrieval": 0.0, "load": 0.0, "relocalize": 0.0, "evidence": 0.0}

        def done(map_id_: str | None, result: RelocalizationResult, cands: list[Candidate],
                 disputed: list[str] | None = None) -> MultiMapResult:
            timings["total"] = (time.perf_counter() - t0) * 1e3
            frame_name = self._entries[map_id_].map_frame if map_id_ is not None else None
            return MultiMapResult(map_id_, frame_name, result, cands, dict(timings), disputed or [])

        if map_id is not None and map_id not in self._entries:
            why = f"{UNKNOWN_MAP}: the map set holds no map '{map_id}' (its maps: {', '.join(self._ids) or 'none'})"
            return done(None, RelocalizationResult(False, why), [])
        if not self._ids:
            return done(None, RelocalizationResult(False, f"{NO_MAP}: the map set holds no maps"), [])
        if prior_map_id is None:
            prior_map_id = map_id if map_id is not None else (self._ids[0] if len(self._ids) == 1 else None)
        if prior_T_world_cam is not None and prior_map_id is not None and prior_map_id not in self._entries:
            raise NrRelocError(f"prior_map_id '{prior_map_id}' is not a map of the set")

        t = time.perf_counter()
        everywhere = self.rank(frame)  # every map, also for a restricted request: the leads need them all
        ranked = everywhere if map_id is None else [(i, s) for i, s in everywhere if i == map_id]
        timings["retrieval"] = (time.perf_counter() - t) * 1e3
        cands = [Candidate(i, r, s, self._lead(i, everywhere)) for r, (i, s) in enumerate(ranked)]
        limit = 1 if map_id is not None else min(cfg.top_k, len(cands))
        results: dict[str, RelocalizationResult] = {}
        for k in range(limit):
            c = cands[k]
            if k > 0 and not self._doubt(cands, k, results):
                break
            t = time.perf_counter()
            m = self.get(c.map_id)
            timings["load"] += (time.perf_counter() - t) * 1e3
            t = time.perf_counter()
            prior = prior_T_world_cam if prior_map_id == c.map_id else None
            res = m.relocalizer.relocalize(frame, prior_T_world_cam=prior)
            c.ms = (time.perf_counter() - t) * 1e3
            timings["relocalize"] += c.ms
            c.tried, c.success, c.reason, c.fitness = True, bool(res.success), res.reason, float(res.fitness)
            if res.success:
                t = time.perf_counter()
                c.evidence, c.colour_agreement, c.chroma_agreement = self._evidence(m, frame, res)
                timings["evidence"] += (time.perf_counter() - t) * 1e3
                why = self._low_evidence(c)
                if why is not None:
                    c.success, c.reason = False, why
            results[c.map_id] = res

        accepted = sorted((c for c in cands if c.success), key=lambda c: -c.evidence)
        if not accepted:
            if map_id is not None:
                res = results[map_id]
                if res.success:  # its map accepted the frame, with too little evidence for this room
                    res = dataclasses.replace(res, success=False, reason=cands[0].reason)
                return done(None, res, cands)
            failed = RelocalizationResult(False, NO_MAP, timings_ms={"total": timings["relocalize"]})
            return done(None, failed, cands)
        best = accepted[0]
        res = results[best.map_id]
        disputed = [c.map_id for c in accepted[1:] if best.evidence - c.evidence < cfg.evidence_margin]
        if disputed:
            res = self._widened(res)
            log.info("maps %s accept the frame with evidence %s: answered in '%s', uncertain", [best.map_id, *disputed],
                     [round(c.evidence, 3) for c in accepted], best.map_id)
        return done(best.map_id, res, cands, disputed)

    @staticmethod
    def _lead(map_id: str, ranked: list[tuple[str, float]]) -> float:
        """Retrieval score of ``map_id`` minus the best of the other maps in ``ranked`` (inf if none)."""
        own = next(s for i, s in ranked if i == map_id)
        others = [s for i, s in ranked if i != map_id]
        return own - max(others) if others else float("inf")

    def _doubt(self, cands: list[Candidate], k: int, results: dict[str, RelocalizationResult]) -> bool:
        """Whether map ``k`` in retrieval order is to be tried, given the maps tried before it."""
        cfg = self.config
        if cfg.max_score_gap is not None and cands[0].score - cands[k].score > cfg.max_score_gap:
            return False
        accepted = [c for c in cands[:k] if c.success]
        if not accepted:
            return True
        best = max(accepted, key=lambda c: c.evidence)
        return best.evidence < cfg.confident_evidence or best.score - cands[k].score < cfg.retrieval_margin

    def _widened(self, res: RelocalizationResult) -> RelocalizationResult:
        """``res`` marked uncertain, the isotropic ``maps`` term added to its covariance."""
        cfg = self.config
        term = np.diag([cfg.uncertain_sigma_m**2] * 3 + [np.radians(cfg.uncertain_sigma_deg) ** 2] * 3)
        cov = np.asarray(res.covariance, np.float64) + term
        ps, rs = sigmas(cov)
        return dataclasses.replace(res, covariance=cov, covariance_terms={**res.covariance_terms, "maps": term},
                                   position_sigma_m=ps, rotation_sigma_deg=rs, uncertain=True)


__all__ = ["Candidate", "LoadedMap", "MultiMapConfig", "MultiMapRelocalizer", "MultiMapResult", "NO_MAP", "UNKNOWN_MAP", "pin_mmap_threshold", "release_memory",
           "disk_mb", "rss_mb"]
