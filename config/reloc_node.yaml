# Parameters of the nr_reloc relocalization node.
#   ros2 run nr_reloc reloc_node --ros-args --params-file config/reloc_node.yaml -p map_dir:=/path/to/map
# Inputs (remap with -r): color/image, depth/image (registered to colour), color/camera_info.
# Outputs: ~/pose, ~/inliers, ~/outliers, ~/status; services ~/relocalize, ~/trigger.
# An unknown name or a value out of range stops the node with one error line and exit code 1.
# Marked [live]: changes while the node runs (ros2 param set /reloc_node mode continuous), checked
# first (a bad value is refused with the reason); every other parameter is read-only after start-up.
# `/**:` applies this file to the node under any name or namespace (launch remaps, namespaces).
/**:
  ros__parameters:
    # Configure and activate at start-up (lifecycle node). false: stay unconfigured until a
    # lifecycle manager (nav2 lifecycle_manager) or `ros2 lifecycle set` drives the transitions.
    autostart: true
    # Map directory built by nr-reloc (sections scene, tree, routing, leaves), or a map set of
    # several rooms (nr-reloc mapset create): each pose is then in the frame of the map that
    # accepted the frame. Required: the node exits at start-up with one error line when it is
    # missing, of another format version, or a set naming a missing map or one id twice.
    # Changes while unconfigured: deactivate, cleanup, set map_dir, configure, activate switches maps.
    map_dir: ""
    # With a map set (all three change while unconfigured): maps kept in memory at once (1-1000),
    # loaded when first needed and evicted least recently used first;
    max_loaded_maps: 3
    # their memory budget in MB (0 = only max_loaded_maps counts; one map over it still loads);
    max_loaded_mb: 0.0
    # maps the full pipeline may run on per frame, best colour-retrieval score first (1-1000).
    map_set_top_k: 2
    # Torch device for the routing networks: cpu, cuda or cuda:N.
    device: cpu
    # CPU threads of torch in the solver (1-256). The routing networks are small: one thread is as
    # fast as two on an idle 2-core machine and many times faster when other work shares the cores.
    torch_threads: 1
    # Relocalizer settings file in the layout of config/relocalizer.yaml; "" = library defaults.
    relocalizer_config: ""
    # on_demand: idle until ~/relocalize or ~/trigger is called, then relocalize the next frames.
    # continuous: relocalize the newest frame whenever the previous one is done (stale frames are
    # dropped and counted, so latency stays bounded when frames arrive faster than they are solved).
    mode: on_demand  # [live]
    # frame_id of the published poses and parent frame of the TF (a map set names one frame per
    # map instead: map_<id> unless its mapset.json says otherwise).
    map_frame: map
    # Camera (optical) frame of the point clouds and TF child; "" = the colour image's frame_id.
    camera_frame: ""
    # Input QoS: best_effort (the sensor-data profile; also receives from reliable publishers) or reliable.
    qos: best_effort
    # History depth of each input subscription (1-100).
    input_queue_depth: 5
    # Approximate-time pairing of colour and depth by header stamp (message_filters semantics):
    # largest stamp spread of one frame in seconds (0-1; the comparison is strict, so 0 never pairs),
    sync_slop_s: 0.02
    # and messages kept per input while waiting for a partner (1-1000).
    sync_queue_size: 10
    # true: pair camera_info by stamp too (three-way); false: use the newest camera_info received.
    sync_camera_info: false
    # Frames with fewer valid depth pixels than this fraction are rejected (0-1).
    min_valid_depth_fraction: 0.05  # [live]
    # Service defaults used when a request gives 0: timeout in seconds (0.01-3600) and frames tried (1-10000).
    default_timeout_s: 5.0  # [live]
    default_attempts: 5  # [live]
    # A request's timeout above this is clamped to it (the answer says so), seconds (0.01-86400).
    # A negative, NaN or infinite timeout, or a prior that is not a finite rigid pose in map_frame,
    # is answered success=false with the reason.
    max_request_timeout_s: 600.0
    # Service requests waiting at once (1-256); every waiting request is answered from the same
    # frames. One more is answered "busy" at once. Waiting requests run on a thread pool of their
    # own, so they never hold the threads that deliver frames.
    max_pending_requests: 16
    # Largest image accepted, width x height (default 1280x720); larger frames are rejected as
    # too_large before they are decoded. Frames narrower or lower than min_image_side pixels are
    # rejected as too_small (the default refinement samples every 4th depth pixel and needs 100 points:
    # below 40x40 no frame can pass it).
    max_pixels: 921600
    min_image_side: 40
    # The scene model is published once per loaded map on ~/map_cloud (transient local, map_frame,
    # xyz + rgb), one point per cube of this edge in metres (0-10); 0 = no ~/map_cloud.
    map_cloud_voxel_m: 0.05
    # Publish ~/inliers and ~/outliers (PointCloud2, camera frame, xyz + rgb) for every processed frame;
    # a cloud is built only while its topic has a subscriber.
    publish_clouds: true  # [live]
    # Also publish accepted poses on /initialpose (nav2 / AMCL): the pose of base_frame where the
    # camera -> base_frame transform is in TF (needs tf2_ros), else the camera's pose.
    publish_initialpose: false  # [live]
    # TF per REP-105 (needs tf2_ros, a full ROS install; without it: none, with one log line).
    #   map_to_odom: publish map_frame -> odom_frame so that odom -> camera (from odometry / URDF,
    #     looked up at the image stamp) lands on the relocalized pose; what localization nodes do.
    #   map_to_camera: publish map_frame -> tf_child_frame, a frame of its own ("" = <camera>_reloc),
    #     never the driver's optical frame (it already has a parent).
    #   none: no TF.
    # A pose flagged uncertain (sigma over confidence.max_position_sigma_m) is not broadcast: TF has no covariance.
    tf_mode: map_to_odom
    odom_frame: odom
    base_frame: base_link
    tf_child_frame: ""
    # Longest wait for odom -> camera (and camera -> base_frame) at the image stamp, for odometry
    # that lags the image, seconds (0-10; the solver thread waits). A lookup that fails skips the
    # TF of that pose (throttled warning, counted in ~/status and /diagnostics); ~/pose still has it.
    tf_lookup_timeout_s: 0.1  # [live]
    # ~/status rate in Hz (0-100); status is also published after every processed frame; 0 = only then.
    status_rate_hz: 2.0
    # Shortest interval between two warnings for the same frame rejection reason (or missing transform), seconds.
    warn_throttle_s: 5.0  # [live]
    # Single relocalizer settings (names = keys of config/relocalizer.yaml). Left out, they take
    # the value of relocalizer_config, or the library default (so every parameter has a value and
    # `ros2 param dump` round-trips). Live: routing.n_queries, routing.top_k,
    # ransac.inlier_threshold, refine.min_fitness, refine.fitness_distance (applied between frames).
    # Uncomment to override.
    # relocalizer:
    #   routing:
    #     n_queries: 1024          # query pixels sampled and routed per frame
    #     top_k: 4                 # leaves kept per query (1 = single-leaf routing)
    #   ransac:
    #     n_hypotheses: 1024       # preemptive RANSAC hypotheses
    #     n_keep: 64               # hypotheses kept after the first scoring round
    #     inlier_threshold: 0.2    # RANSAC inlier distance, metres
    #   use_refinement: true       # refine against the scene model (ICP + acceptance checks)
    #   refine:
    #     backend: open3d          # open3d (point-to-plane) or kiss (kiss-icp)
    #     min_fitness: 0.5         # fraction of frame points the model must explain
    #     fitness_distance: 0.05   # metres
    #   seed: 0                    # query sampling and RANSAC seed
