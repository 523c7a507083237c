"""Settings of the refinement and acceptance test (:class:`PoseRefinerConfig`)."""

from __future__ import annotations

from dataclasses import dataclass

from nr_reloc.config import Config, ConfigError, option

BACKENDS = ("open3d", "kiss")


@dataclass
class PoseRefinerConfig(Config):
    """ICP refinement of the RANSAC candidates against the scene model, the choice among the refined
    poses, and the acceptance test (indoor RGB-D scale; lengths in metres).

    The candidates are refined coarse to fine; around the chosen pose ICP starts again from a few
    probes, since the candidates may all lie in one wrong basin of the ICP cost next to the right
    one. A refined pose is judged by rendering the model at it and comparing depth (overlap,
    see-through, clipped mean error), the fraction of frame points the model explains, and the
    agreement of the frame's grey levels with the model's colours: geometry alone cannot tell a
    nearly symmetric room from its mirror. The frame term of the pose covariance is widened by the
    acceptable poses the data cannot rule out.
    """

    config_name = "refine"

    backend: str = option("open3d", "open3d (point-to-plane ICP on targets cached per map, nr_reloc.refine.grid; as "
                          "accurate as kiss-icp from RANSAC candidates and faster) or kiss (kiss-icp)", choices=BACKENDS)
    n_candidates: int = option(4, "RANSAC candidates refined, best first (Grove v2 refines 16)", ge=1)
    fallback_candidates: int = option(8, "when none of those passes the acceptance test, up to this many further "
                                      "distinct candidates are refined one at a time until one passes (0 = off)", ge=0)
    fine_only_candidates: int = option(1, "the first this-many candidates are also refined with the finest ICP stage "
                                       "alone: where the static geometry leaves a direction free, the coarse stages pull "
                                       "the pose along it towards objects moved since mapping; such a result is chosen "
                                       "only through the colour tie-break or when no other refined pose passes", ge=0)
    slide_distance: float = option(0.15, "a candidate that ICP carries farther than this from where it started (metres; "
                                   "0 = off) is refined again with the finest stage alone, chosen by the same rule as "
                                   "fine_only_candidates: a start a few centimetres off the truth can slide along a "
                                   "direction the walls leave free into another basin; the coarse stage's reach, "
                                   "o3d_max_distances[0]", ge=0)
    basin_probes: int = option(4, "after the candidates, ICP starts again from this many poses around the chosen one "
                               "(basin_probe_distance along +-x, +-y, +-z of its camera, in that order; 0 = off) and the "
                               "choice is made again among every refined pose (PoseRefiner.basin_probes); four: "
                               "sideways and up / down, where walls and floors leave the pose free to slide", ge=0, le=6)
    second_look: bool = option(True, "where no refined pose passes the acceptance test, every candidate is also refined "
                               "with the finest ICP stage alone, and the basin probes start around the pose that passes "
                               "every check but colour with the least depth error (PoseRefiner._second_look; frames that "
                               "pass are not slowed)")
    basin_probe_distance: float = option(0.1, "how far from the chosen pose the probes start, metres: beyond the reach of "
                                         "the fine ICP stages, within the coarse stage's", ge=0)
    basin_probe_stages: int = option(1, "ICP stages (coarse first) a probe runs to find its basin; only a probe that ends "
                                     "farther than dedupe_distance from the chosen pose runs the remaining stages and the "
                                     "acceptance measures", ge=1)
    dedupe_distance: float = option(0.05, "a candidate within this distance (metres) and dedupe_angle_deg of a better one "
                                    "is skipped: ICP would reach the same pose (0 and 0 disable it)")
    dedupe_angle_deg: float = option(3.0, "angle limit of the deduplication, degrees")
    depth_stride: int = option(4, "the frame's depth image is subsampled by this step before back-projection", ge=1)
    frame_voxel_size: float = option(0.04, "voxel size of the frame cloud's downsampling, metres (0 = none)")
    map_voxel_size: float = option(0.015, "voxel size of the scene points used as the Open3D target and for the "
                                   "fitness / covariance neighbour search, metres (0 = none)")
    max_depth: float = option(8.0, "frame depths beyond this are ignored, metres")
    min_frame_points: int = option(100, "fewer valid frame points than this fails refinement")
    o3d_max_distances: tuple[float, ...] = option((0.15, 0.06, 0.025), "Open3D correspondence distances per stage, "
                                                  "coarse to fine, metres")
    o3d_iterations: tuple[int, ...] = option((15, 15, 20), "Open3D ICP iterations per stage (as many as "
                                             "o3d_max_distances)")
    o3d_target_voxels: tuple[float, ...] = option((0.05, 0.03, 0.015), "voxel size of the map used as each Open3D "
                                                  "stage's target, metres (built once per map and stage)")
    o3d_source_voxels: tuple[float, ...] = option((0.06, 0.05, 0.0), "voxel size of the frame cloud each Open3D stage "
                                                  "aligns, metres (empty, or a value at most frame_voxel_size: the frame "
                                                  "cloud as it is); a coarse stage needs no more source points than it "
                                                  "has target points")
    o3d_foreground_factor: float = option(1.0, "before each Open3D stage, frame points nearer to the camera than the "
                                          "model rendered at the current pose by more than this times the stage's "
                                          "distance are left out (objects absent at mapping time pull ICP towards "
                                          "themselves; needs the intrinsics; 0 = off)")
    o3d_crop_margin: float = option(0.3, "the first stage's target is cropped to the frame's box under the initial pose "
                                    "grown by this margin, metres (must exceed the initial pose error; 0 = whole map); "
                                    "later stages crop to twice the previous stage's distance")
    kiss_voxel_sizes: tuple[float, ...] = option((0.3, 0.1, 0.04), "kiss-icp voxel map sizes per stage, metres")
    kiss_max_distances: tuple[float, ...] = option((0.3, 0.1, 0.04), "kiss-icp correspondence distances per stage, "
                                                   "metres")
    kiss_kernels: tuple[float, ...] = option((0.1, 0.03, 0.01), "kiss-icp robust kernel scales per stage, metres")
    kiss_iterations: int = option(50, "kiss-icp iterations per stage at most")
    kiss_points_per_voxel: int = option(20, "kiss-icp voxel map capacity")
    render_scale: float = option(0.25, "the depth comparison renders at this fraction of the frame's resolution")
    min_overlap: float = option(0.1, "a candidate's rendered depth must cover at least this fraction of the observed "
                                "valid pixels (the comparison is invalid otherwise)")
    depth_error_cap: float = option(1.0, "absolute depth differences are clipped here before averaging, metres, so a few "
                                    "moved objects do not outweigh the rest of the frame (0 = no clipping)", ge=0)
    depth_error_front_cap: float = option(0.1, "where the frame is observed in front of the rendered model the difference "
                                          "is clipped at the smaller of this and depth_error_cap, metres (0 = at "
                                          "depth_error_cap alone): an occluder hides the model at the right pose as much "
                                          "as at a wrong one, while seeing through the model keeps the full difference",
                                          ge=0)
    see_through_margin: float = option(0.1, "an observed depth more than this behind the rendered one counts as seeing "
                                       "through the model, metres")
    max_see_through: float = option(0.2, "a pose with a larger fraction of see-through pixels is rejected")
    fitness_distance: float = option(0.05, "a frame point is explained by the model if it lies this close, metres")
    min_fitness: float = option(0.5, "fraction of explained frame points a pose needs to be accepted")
    min_colour_agreement: float = option(0.5, "with the frame's and the model's colours given, a pose is accepted only "
                                         "if the normalized cross-correlation of the grey levels of the frame's pixels "
                                         "and of the model points they land on (within colour_distance) reaches this "
                                         "(robust to a global gain and offset; -1 = off)", ge=-1.0, le=1.0)
    colour_tie_depth_tolerance: float = option(0.01, "candidates whose mean depth error is within this many metres of "
                                               "the best one's tie geometrically; among them one whose colour agreement "
                                               "exceeds the best one's by colour_tie_margin wins (sliding along free "
                                               "directions changes depth little, colours a lot; 0 = no tie-break)", ge=0)
    colour_tie_margin: float = option(0.1, "colour agreement margin of the tie-break, see colour_tie_depth_tolerance",
                                      ge=0)
    colour_distance: float = option(0.02, "a frame point takes the colour of the nearest model point this close, metres",
                                    gt=0)
    colour_stride: int = option(8, "every this-many-th pixel (in both directions) enters the colour check", ge=1)
    n_threads: int = option(2, "threads of the kiss-icp registration (the Open3D backend and the checks run on one)")
    covariance_cell: float = option(0.2, "the frame term of the covariance treats point-to-plane residuals within a "
                                    "world cell of this size as correlated (cluster-robust sandwich, "
                                    "confidence.point_to_plane_covariance), metres; 0 = independent residuals, which "
                                    "claims far less spread than the poses have", ge=0)
    covariance_alternatives_within: float = option(0.15, "add the second moment of the other refined poses that pass the "
                                                   "acceptance test within this distance of the chosen one (metres; "
                                                   "0 = off) to the frame term: the data pin the pose down no better; "
                                                   "the reach of the coarsest ICP stage, as a pose farther off is "
                                                   "another solution, not spread about this one", ge=0)
    covariance_geometry_conflicts: bool = option(True, "also add, at any distance, the refined poses that pass every "
                                                 "geometric check with a mean depth error at most "
                                                 "colour_tie_depth_tolerance worse but fail the colour check: colour "
                                                 "settles which pose is reported, but it is not proof, so the covariance "
                                                 "says how far the other place is")
    covariance_unsupported: bool = option(True, "where every input candidate lies farther than slide_distance from the "
                                          "chosen pose (ICP found it, RANSAC never proposed it), also add the nearest "
                                          "candidate's offset to the alternatives term: the routing supports the pose "
                                          "no better than that")

    def validate(self) -> None:
        if not (len(self.o3d_max_distances) == len(self.o3d_iterations) == len(self.o3d_target_voxels)):
            raise ConfigError("o3d_max_distances, o3d_iterations and o3d_target_voxels must have the same length")
        if self.o3d_source_voxels and len(self.o3d_source_voxels) != len(self.o3d_max_distances):
            raise ConfigError("o3d_source_voxels must be empty or as long as o3d_max_distances")
        if not (len(self.kiss_voxel_sizes) == len(self.kiss_max_distances) == len(self.kiss_kernels)):
            raise ConfigError("kiss_voxel_sizes, kiss_max_distances and kiss_kernels must have the same length")
