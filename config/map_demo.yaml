# Map-building settings of `nr-reloc demo` (the synthetic room at 320x240): the cpu preset with a
# shorter schedule so that mapping takes a few minutes on two CPU cores.
scene: {voxel_size_m: 0.02, sdf_trunc_m: 0.08, frame_stride: 1, depth_max_m: 6.0}
tree: {levels: 4, branching: 16}
preset: cpu
training: {frame_step: 1, stride: 4, epochs: 8, steps_per_epoch: 400, lr_step_epochs: 3}
leaves: {frame_stride: 2, pixel_stride: 4}
