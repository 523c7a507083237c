# Map-building settings for a room-sized indoor scene on a CPU (nr-reloc map --config config/map_cpu.yaml).
# Every key is optional; missing keys keep the library defaults shown here. Unknown keys are errors.
scene:                  # TSDF fusion (nr_reloc.scene.SceneModelConfig)
  voxel_size_m: 0.01    # 1 cm voxels resolve furniture edges
  sdf_trunc_m: 0.04     # 4 voxels; above Kinect-class depth noise
  depth_max_m: 4.0      # depth beyond this is ignored (noise grows with distance squared)
  frame_stride: 2       # fuse every 2nd frame: same accuracy as every frame, 40 % faster (bench_scene_model)
tree:                   # space partition (nr_reloc.partition.TreeConfig)
  levels: 4             # depths including the root: 3 routing levels (paper: 5)
  branching: 16         # children per node (paper: 16)
  root_box: aabb        # aabb | pca
preset: cpu             # routing network sizes: cpu (two CPU cores) | paper (GPU)
network: {}             # overrides of the preset's RoutingNetworkConfig, e.g. {n_context: 64}
training: {}            # overrides of the preset's TrainingConfig, e.g. {epochs: 12, steps_per_epoch: 500},
                        # {occluder_copies: 1, occluder_sample_fraction: 0.3} for occluder-augmented outlier training,
                        # {moved_copies: 1} to add moved-structure copies (off: more static pixels rejected),
                        # {revealed_copies: 1} for revealed-surface copies (off: revealed walls not learned)
forest_trees: 1         # trees of the neural forest (paper appendix A); 4 trees: 4x training and routing time
leaves:                 # leaf modes (nr_reloc.leaves.LeafModesConfig)
  bandwidth: 0.05       # mean shift kernel, metres (paper: 0.05)
  frame_stride: 10      # leaf points from every 10th mapping frame ...
  pixel_stride: 4       # ... and every 4th pixel (the authors' code)
consistency:            # map consistency estimate (nr_reloc.consistency.ConsistencyConfig)
  frame_step: 10        # one mapping frame in 10 held out of fusion (chosen among the frames fusion skips)
  max_frames: 60        # at most this many held-out frames
  warn_distance_m: 0.05 # held-out frames moved farther than this by refinement are named in a warning
  warn_angle_deg: 5.0   # ... or turned more than this
