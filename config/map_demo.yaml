scene: {voxel_size_m: 0.03, sdf_trunc_m: 0.12, frame_stride: 1, depth_max_m: 8.0}
tree: {levels: 3, branching: 8}
network: {n_context: 24, query_widths: [16, 16], context_widths: [16, 32], classifier_widths: [64, 64], hyper_widths: [32], min_context_points: 4}
training: {frame_step: 1, stride: 2, batch_size: 128, epochs: 2, steps_per_epoch: 40, lr: 0.003, device: cpu}
