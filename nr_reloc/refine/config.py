"""Settings of the refinement and acceptance test (:class:`PoseRefinerConfig`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from nr_reloc.configtools import config_from_dict

BACKENDS = ("open3d", "kiss")


@dataclass
class PoseRefinerConfig:
    """ICP refinement and acceptance settings (indoor RGB-D scale).

    Attributes:
        backend: ``"open3d"`` (point-to-plane, the algorithm of Open3D's ``registration_icp``
            on targets cached per map, :mod:`nr_reloc.refine.grid`; default: as accurate as kiss-icp
            from RANSAC candidates and several times faster, see bench/bench_refine_backends.py) or
            ``"kiss"``.
        n_candidates: RANSAC candidates refined (best first; Grove v2 refines 16).
        fallback_candidates: when none of those passes the acceptance test, up to this many
            further distinct candidates are refined, one at a time, until one passes (costs
            time only on hard frames; 0 = off).
        fine_only_candidates: the first this-many candidates are refined a second time with the
            finest ICP stage alone. The coarse stages reach 15 cm: where the static geometry
            leaves a direction free (a wall and the floor, a corridor), they pull the pose along
            it towards objects moved since mapping; from a close RANSAC pose the finest stage does
            not reach them. In the demo room a vase moved 10 cm on a table dragged four poses
            5.5 cm along the wall (found within 2 mm by RANSAC). Such a result is chosen only
            through the colour tie-break (``colour_tie_depth_tolerance``) or when no other refined
            pose passes the acceptance test.
        basin_probes: after the candidates, ICP starts again from this many poses around the chosen
            one (``basin_probe_distance`` along +-x, +-y, +-z of its camera, in that order; 0 = off),
            and the choice is made again among every refined pose: the RANSAC candidates may all
            lie in one wrong basin of the ICP cost next to the right one
            (:meth:`nr_reloc.refine.PoseRefiner.basin_probes`). Probes that pass the acceptance
            test also widen the covariance (``covariance_alternatives_within``). Four: sideways and
            up / down, where views of walls and floors leave the pose free to slide; along the
            optical axis the depth comparison constrains it.
        basin_probe_distance: how far from the chosen pose the probes start, metres: beyond the
            reach of the fine ICP stages (6 and 2.5 cm), within the coarse stage's (15 cm).
        basin_probe_stages: a probe runs this many ICP stages (coarse first) to find which basin it
            falls into; only a probe that ends farther than ``dedupe_distance`` from the chosen pose
            goes on through the remaining stages and the acceptance measures. One stage costs about
            a fifth of a full refinement and its judging (7-Scenes queries).
        dedupe_distance / dedupe_angle_deg: a candidate within both limits of a better one is
            skipped (ICP would reach the same pose); metres / degrees, 0 and 0 disable it.
        depth_stride: the frame's depth image is subsampled by this step before back-projection.
        frame_voxel_size: voxel size of the frame cloud's downsampling, metres (0 = none).
        map_voxel_size: voxel size of the scene points used as the Open3D target and for the
            fitness/covariance neighbour search, metres (0 = none).
        max_depth: frame depths beyond this are ignored, metres.
        min_frame_points: fewer valid frame points than this fails refinement.
        o3d_max_distances: Open3D correspondence distances, coarse to fine, metres.
        o3d_iterations: Open3D ICP iterations per stage (same length as o3d_max_distances).
        o3d_target_voxels: voxel size of the map used as the target of each Open3D stage, metres
            (coarse stages need no fine map; each stage's target is built once per map).
        o3d_source_voxels: voxel size of the frame cloud each Open3D stage aligns, metres (empty, or
            a value at most ``frame_voxel_size``: the frame cloud as it is). A coarse stage moves
            the pose by centimetres and needs no more source points than it has target points:
            with 6 / 5 cm for the two coarse stages refinement took 7 ms less a frame on the
            7-Scenes queries at the same Pose(5cm,5deg), clean and occluded, and on the demo room.
        o3d_foreground_factor: before each Open3D stage, frame points nearer to the camera than
            the model rendered at the current pose by more than this factor times the stage's
            correspondence distance are left out of that stage (0 = off). Objects that were not
            there at mapping time (people, moved furniture) otherwise pull point-to-plane ICP
            towards themselves; on 7-Scenes queries with pasted occluders ICP started at the
            recorded pose drifted 9.5 cm without it. Needs the intrinsics (``align(..., intr=)``).
        o3d_crop_margin: the first stage's target is cropped to the frame's box under the
            initial pose grown by this margin, metres (0 = whole map; must exceed the initial
            pose error); later stages crop to twice the previous stage's distance.
        kiss_voxel_sizes: kiss-icp voxel map sizes per stage, metres.
        kiss_max_distances: kiss-icp correspondence distances per stage, metres.
        kiss_kernels: kiss-icp robust kernel scales per stage, metres.
        kiss_iterations: kiss-icp iterations per stage at most.
        kiss_points_per_voxel: kiss-icp voxel map capacity.
        render_scale: the depth comparison renders at this fraction of the frame's resolution.
        min_overlap: a candidate's rendered depth must cover at least this fraction of the
            observed valid pixels (the comparison is invalid otherwise).
        depth_error_cap: absolute depth differences are clipped here before averaging, metres, so
            a few moved objects do not outweigh the rest of the frame (0 = no clipping).
        depth_error_front_cap: where the frame is observed in front of the rendered model, the
            difference is clipped at the smaller of this and ``depth_error_cap``, metres (0 = at
            ``depth_error_cap`` alone). Something in front of the model (a person, an object
            added since mapping) hides the model at the right pose as much as at a wrong one,
            and the mean depth error chooses between candidates: with the full difference
            counted, a wrong pose that puts mapped surfaces near the occluder's depth can agree
            better on average than the right pose behind it (7-Scenes queries 40-60 % covered:
            a pose 88 cm / 60 deg off chosen over one 6.7 cm off). Observed behind the model is
            seeing through it, which only a wrong pose (or a removed object) explains, and keeps
            the full difference. 0.1 m: the ``see_through_margin``, the same tolerance the other
            way.
        see_through_margin: an observed depth more than this behind the rendered one counts as
            seeing through the model, metres.
        max_see_through: a pose with a larger fraction of see-through pixels is rejected.
        fitness_distance: a frame point is explained by the model if it lies this close, metres.
        min_fitness: fraction of explained frame points a pose needs to be accepted.
        min_colour_agreement: when the frame's colour and the model's colours are given, a pose is
            accepted only if the grey levels of the frame's pixels and of the model points they
            land on (within ``colour_distance``) correlate at least this much (normalized cross-
            correlation, -1..1; robust to a global gain and offset; -1 = off). Geometry alone
            cannot tell a nearly symmetric room from its mirror: on the synthetic changed room
            a pose turned by 180 degrees fitted the geometry (fitness 0.77) at a correlation of
            -0.09, against 0.94-0.98 for correct poses there and 0.69-0.91 on 7-Scenes queries.
        colour_tie_depth_tolerance: candidates whose mean depth error is within this many metres of
            the best one's count as equally good geometrically; among them, one whose colour
            agreement exceeds the best one's by ``colour_tie_margin`` or more wins (0 = no colour
            tie-break).
            Sliding along free directions changes the rendered depth little but the colours a lot
            (demo room: depth error 0.085 vs 0.089 m, colour agreement 0.97 vs 0.76).
        colour_tie_margin: see ``colour_tie_depth_tolerance``.
        colour_distance: a frame point takes the colour of the nearest model point this close, metres.
        colour_stride: every this-many-th pixel (in both directions) enters the colour check.
        n_threads: threads of the kiss-icp registration (the Open3D backend and the checks run on one).
        covariance_cell: the frame term of the pose covariance treats the point-to-plane residuals
            within a world cell of this size as correlated (cluster-robust sandwich estimate,
            :func:`nr_reloc.confidence.point_to_plane_covariance`), metres; 0 = independent
            residuals (claims millimetres on 7-Scenes where poses are off by centimetres).
        covariance_alternatives_within: add the second moment of the other refined poses that pass
            the acceptance test and lie within this distance of the chosen one (metres; 0 = off)
            to the frame term: when the frame accepts poses centimetres apart, the data do not pin
            the pose down better than that (on 7-Scenes queries with occluders, the poses more
            than 5 cm off the reference had acceptable alternatives a median 2-3 cm away, the
            poses within 2 cm under 1 cm). 0.15 m, the reach of the coarsest ICP stage: an
            acceptable pose farther off is another solution, which the candidate choice settles,
            not spread about this one (counting one 1.4 m away rejected a pose 1.7 cm off).
        covariance_geometry_conflicts: also add, at any distance, the refined poses that pass
            every geometric check (fitness, see-through, overlap) with a mean depth error no worse
            than the chosen pose's plus ``colour_tie_depth_tolerance`` but fail the colour check:
            the geometry prefers another place or cannot tell it from the chosen one, and only
            colour settled it. Colour does settle which pose is reported (the tie-break), but it
            is not proof: in the changed rooms wrong poses 6 cm to 1.9 m off pass it at 0.57-0.81.
            So the covariance says how far the other place is (such a pose gets a sigma of the
            order of that distance and is flagged or failed by
            ``confidence.max_position_sigma_m``). Over the 7-Scenes queries (clean, three occluder
            sets, two heavily occluded sets) no accepted pose has such a candidate. On the changed
            rooms (the demo room's 80 queries on its map and 20 on four more training seeds, seeds
            1 and 2 of the generator with 40) it widens 5 of the 7 accepted poses more than 5 cm
            off: three that claimed 0.2-0.8 cm (6 cm, 11 cm and 0.84 m off) get 0.18-0.5 m and are
            flagged, two were flagged already. It widens 5 right ones too: one 2.6 cm off to a
            22 cm sigma (flagged), three 1 mm off to 6-7 cm; one was flagged already.
    """

    backend: str = "open3d"
    n_candidates: int = 4
    fallback_candidates: int = 8
    fine_only_candidates: int = 1
    basin_probes: int = 4
    basin_probe_distance: float = 0.1
    basin_probe_stages: int = 1
    dedupe_distance: float = 0.05
    dedupe_angle_deg: float = 3.0
    depth_stride: int = 4
    frame_voxel_size: float = 0.04
    map_voxel_size: float = 0.015
    max_depth: float = 8.0
    min_frame_points: int = 100
    o3d_max_distances: tuple[float, ...] = (0.15, 0.06, 0.025)
    o3d_iterations: tuple[int, ...] = (15, 15, 20)
    o3d_target_voxels: tuple[float, ...] = (0.05, 0.03, 0.015)
    o3d_source_voxels: tuple[float, ...] = (0.06, 0.05, 0.0)
    o3d_foreground_factor: float = 1.0
    o3d_crop_margin: float = 0.3
    kiss_voxel_sizes: tuple[float, ...] = (0.3, 0.1, 0.04)
    kiss_max_distances: tuple[float, ...] = (0.3, 0.1, 0.04)
    kiss_kernels: tuple[float, ...] = (0.1, 0.03, 0.01)
    kiss_iterations: int = 50
    kiss_points_per_voxel: int = 20
    render_scale: float = 0.25
    min_overlap: float = 0.1
    depth_error_cap: float = 1.0
    depth_error_front_cap: float = 0.1
    see_through_margin: float = 0.1
    max_see_through: float = 0.2
    fitness_distance: float = 0.05
    min_fitness: float = 0.5
    min_colour_agreement: float = 0.5
    colour_tie_depth_tolerance: float = 0.01
    colour_tie_margin: float = 0.1
    colour_distance: float = 0.02
    colour_stride: int = 8
    n_threads: int = 2
    covariance_cell: float = 0.2
    covariance_alternatives_within: float = 0.15
    covariance_geometry_conflicts: bool = True

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {self.backend!r}")
        if not (len(self.o3d_max_distances) == len(self.o3d_iterations) == len(self.o3d_target_voxels)):
            raise ValueError("o3d_max_distances, o3d_iterations and o3d_target_voxels must have the same length")
        if self.o3d_source_voxels and len(self.o3d_source_voxels) != len(self.o3d_max_distances):
            raise ValueError("o3d_source_voxels must be empty or as long as o3d_max_distances")
        if not (len(self.kiss_voxel_sizes) == len(self.kiss_max_distances) == len(self.kiss_kernels)):
            raise ValueError("kiss_voxel_sizes, kiss_max_distances and kiss_kernels must have the same length")
        if self.n_candidates < 1 or self.depth_stride < 1 or self.colour_stride < 1:
            raise ValueError("n_candidates, depth_stride and colour_stride must be >= 1")
        if self.fine_only_candidates < 0 or self.fallback_candidates < 0:
            raise ValueError("fine_only_candidates and fallback_candidates must be >= 0")
        if self.basin_probe_stages < 1:
            raise ValueError(f"basin_probe_stages must be >= 1, got {self.basin_probe_stages}")
        if not 0 <= self.basin_probes <= 6 or self.basin_probe_distance < 0:
            raise ValueError(f"basin_probes must lie in 0..6 (0 = off) and basin_probe_distance be >= 0, got {self.basin_probes}, "
                             f"{self.basin_probe_distance}")
        if self.depth_error_cap < 0 or self.depth_error_front_cap < 0:
            raise ValueError(f"depth_error_cap (0 = no clipping) and depth_error_front_cap (0 = at depth_error_cap alone) must be "
                             f">= 0, got {self.depth_error_cap}, {self.depth_error_front_cap}")
        if self.covariance_cell < 0 or self.covariance_alternatives_within < 0:
            raise ValueError(f"covariance_cell and covariance_alternatives_within must be >= 0 (0 = off), got {self.covariance_cell}, "
                             f"{self.covariance_alternatives_within}")
        if self.colour_tie_depth_tolerance < 0 or self.colour_tie_margin < 0:
            raise ValueError("colour_tie_depth_tolerance and colour_tie_margin must be >= 0")
        if not -1.0 <= self.min_colour_agreement <= 1.0 or not self.colour_distance > 0:
            raise ValueError(f"min_colour_agreement must lie in [-1, 1] and colour_distance be positive, got "
                             f"{self.min_colour_agreement}, {self.colour_distance}")

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> "PoseRefinerConfig":
        return config_from_dict(cls, data, "refine")


