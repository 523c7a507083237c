# nr_reloc relocalizer settings (nr_reloc.pipeline.RelocalizerConfig); every value is the default.
# Unknown keys are rejected. Lengths in metres, angles in radians unless a name says otherwise.

routing:
  n_queries: 1024          # query pixels sampled per frame (authors' code: 2048)
  top_k: 4                 # leaves kept per query (multi-leaf routing; 1 disables it)
  use_inlier_mask: true    # drop queries whose every route chose the outlier class
  min_inliers: 20          # fewer usable routed queries fails the frame before RANSAC
  outlier_threshold: null  # null: drop a route where the outlier class wins (paper); t in (0,1]: where P(outlier) >= t

leaves:                    # nr_reloc.leaves.LeafModesConfig
  # fitting (used when the map is built)
  bandwidth: 0.05          # mean shift Gaussian kernel, m (paper: 0.05)
  max_points_per_leaf: 50000
  max_kernel_points: 1000  # points of the kernel density during mean shift
  max_seeds: 128           # mean shift starting points per leaf
  max_iterations: 100
  convergence_tol: 0.01    # fraction of the bandwidth
  min_points: 10           # smaller leaves get no modes
  min_mode_points: 3
  assign_radius: 3.0       # bandwidths; farther points belong to no mode
  max_modes: 20            # leaves with at least this many modes are uninformative
  covariance_regularization: 0.0001  # m^2 added to each covariance diagonal
  seed: 0
  frame_stride: 10         # leaf points from every 10th mapping frame ...
  pixel_stride: 4          # ... and every 4th pixel (collect_leaf_points)
  # query time
  modes_per_leaf: 10       # modes (largest weight first) of each routed leaf used as candidates
  skip_uninformative: true

ransac:                    # nr_reloc.ransac.PreemptiveRansacConfig (Grove v2 defaults)
  n_hypotheses: 1024
  oversampling: 4          # pairs drawn per generation batch, x n_hypotheses
  max_generation_batches: 16
  min_world_distance: 0.3  # modes of a hypothesis pairwise at least this far apart
  min_camera_distance: 0.3 # camera points likewise
  rigidity_tolerance: 0.025  # camera vs world pairwise distances agree within this
  select_mode_by_weight: true  # pick modes by leaf probability x mode weight
  n_keep: 64               # hypotheses kept after the first scoring
  samples_per_round: 500   # fresh queries per preemption round
  inlier_threshold: 0.2    # query-to-mode distance of an inlier
  energy_cap: 16.0         # truncation of the squared Mahalanobis energy
  lm_iterations: 3         # Levenberg-Marquardt iterations per round and survivor
  final_lm_iterations: 10  # LM iterations of the winner's final refinement (on all queries)
  lm_lambda: 0.001
  min_refine_inliers: 6
  final_refinement: true   # refine the winner on all queries (gives the covariance)
  n_candidates: 16         # best poses handed to refinement, winner first
  third_point_tries: 16    # third points drawn per rigid pair; the first rigid one completes the hypothesis
  seed: 0                  # only when solve() gets no rng (the pipeline passes its own)

refine:                    # nr_reloc.refine.PoseRefinerConfig
  backend: open3d          # open3d (point-to-plane) or kiss (kiss-icp); open3d measured faster and as accurate
  n_candidates: 4          # RANSAC candidates refined
  fallback_candidates: 8   # further candidates refined, one at a time, while none passes the acceptance test
  fine_only_candidates: 1  # first candidates also refined with the finest ICP stage alone (moved objects pull the coarse stages)
  slide_distance: 0.15     # a candidate ICP carries farther than this (metres) is refined again by the finest stage alone
  basin_probes: 4          # ICP restarted this many times around the chosen pose (+-x, +-y, +-z of its camera; 0 = off),
                           # then chosen again among all: the candidates may all sit in a wrong basin beside the right one
  second_look: true        # where none passes: every candidate also refined by the finest stage alone, and the probes
                           # start around the pose that fails only the colour check (failing frames only)
  basin_probe_distance: 0.1  # metres from the chosen pose (beyond the fine stages' reach, within the coarse stage's)
  basin_probe_stages: 1    # ICP stages a probe runs before its basin is compared with the chosen one (the rest only if another)
  dedupe_distance: 0.05    # skip a candidate within 5 cm ...
  dedupe_angle_deg: 3.0    # ... and 3 deg of a better one (ICP would reach the same pose)
  depth_stride: 4          # depth subsampling before back-projection
  frame_voxel_size: 0.04   # frame cloud voxel downsampling
  map_voxel_size: 0.015    # scene points used as ICP target / for fitness
  max_depth: 8.0
  min_frame_points: 100
  o3d_max_distances: [0.15, 0.06, 0.025]  # coarse to fine correspondence distances
  o3d_iterations: [15, 15, 20]
  o3d_target_voxels: [0.05, 0.03, 0.015]  # map voxel size used as each stage's target
  o3d_source_voxels: [0.06, 0.05, 0.0]    # frame cloud voxel size per stage (<= frame_voxel_size: the frame cloud as is)
  o3d_foreground_factor: 1.0  # drop points in front of the rendered model by > factor x stage distance (new objects); 0 = off
  o3d_crop_margin: 0.3     # first stage's target cropped to the frame's box under the initial pose + margin
  kiss_voxel_sizes: [0.3, 0.1, 0.04]
  kiss_max_distances: [0.3, 0.1, 0.04]
  kiss_kernels: [0.1, 0.03, 0.01]
  kiss_iterations: 50
  kiss_points_per_voxel: 20
  render_scale: 0.25       # depth comparison resolution (fraction of the frame's)
  min_overlap: 0.1         # rendered depth must cover this fraction of the observed pixels
  depth_error_cap: 1.0     # per-pixel |depth difference| clipped here before averaging
  depth_error_front_cap: 0.1  # ... and at this where the frame is in front of the model (occluders hide it at any pose)
  see_through_margin: 0.1  # observed this far behind the model counts as seeing through it
  max_see_through: 0.2     # reject poses with more see-through pixels than this fraction
  fitness_distance: 0.05   # a frame point within this of the model is explained
  min_fitness: 0.5         # fraction of explained frame points needed to accept
  min_colour_agreement: 0.5  # grey-level correlation of frame and model needed to accept (-1 = off)
  colour_tie_depth_tolerance: 0.01  # mean depth errors within this of the best (m) count as a tie (0 = no colour tie-break)
  colour_tie_margin: 0.1   # a tied candidate with colour agreement higher by this much wins
  colour_distance: 0.02    # a frame point takes the colour of the nearest model point this close
  colour_stride: 8         # pixel step of the colour check
  n_threads: 2
  covariance_cell: 0.2     # frame term of the covariance: residuals in a cell this size (m) count as correlated (0 = independent)
  covariance_alternatives_within: 0.15  # add the spread of the other acceptable refined poses this close (m) to the frame term (0 = off)
  covariance_geometry_conflicts: true   # ... and of poses the geometry prefers or ties (depth error at most colour_tie_depth_tolerance worse) that only the colour check rejected, at any distance
  covariance_unsupported: true   # ... and of the nearest candidate, where every candidate lies over slide_distance from the pose (ICP found it, RANSAC never proposed it)

use_refinement: true       # false: accept the RANSAC pose as is (ablation)
min_ransac_inliers: 10     # routed queries a pose must explain (RANSAC and after refinement)
covariance_floor_m: 0.01   # map term of the covariance (std, m) for maps built without a consistency estimate
covariance_floor_deg: 0.5  # same for orientation (deg); maps built now measure it on held-out mapping frames
confidence:                # nr_reloc.confidence.ConfidenceConfig
  max_position_sigma_m: 0.10   # poses with a larger 1-sigma position (worst direction) are too uncertain (0 = no limit)
  max_rotation_sigma_deg: 0.0  # same for rotation, degrees (0 = no limit)
  on_uncertain: flag           # flag: success with `uncertain` set | fail: report a failure with the reason
calibration:               # nr_reloc.calibration.CovarianceCalibration: C = weights x (frame, alternatives, map terms) + floor^2;
                           # unit weights: fitted leave one room out (bench_confidence.py) they covered the rooms left out
                           # no better than the terms simply added
  position_frame_scale: 1.0
  position_alternatives_scale: 1.0
  position_map_scale: 1.0
  position_floor_m: 0.0
  rotation_frame_scale: 1.0
  rotation_alternatives_scale: 1.0
  rotation_map_scale: 1.0
  rotation_floor_deg: 0.0
seed: 0                    # query sampling and RANSAC seed: same frame, same result
retries: 1                 # a failed frame tried again this many times with fresh draws (seed + k); one: the wrong poses
                           # a first retry accepts come flagged uncertain, a second's not always (bench/results/retries.md)
torch_threads: 1           # torch CPU threads while routing a frame (restored after); 0 = leave the process setting
