# Parameters of dept3r_node at their defaults (ros2 param describe /dept3r <name> for each;
# docs/ros.md lists them). A unit test keeps every value equal to the declared default. Used by
# dept3r.launch.xml / dept3r.launch.py; pass to a plain run with
#   ros2 run dept3r dept3r_node --ros-args --params-file dept3r.yaml
/**:
  ros__parameters:
    model:
      weights: ""          # safetensors file; "" = the bundled default model
      config: ""           # tiny, vggt-1b, ... or a config JSON; "" = inferred from the weights
      input_width: 0       # model input width (multiple of 14); 0 = the model's own (518)
      precision: ""        # f32, bf16, f16; "" = bf16 on CUDA, f32 on the CPU (bf16: ~1.8x faster on AMX CPUs)
    device: cpu            # cpu, cuda, cuda:N (cuda needs a build with --features cuda)
    window_size: 8         # frames per window; changes apply from the next window
    stride: 1              # run the model every `stride` frames
    track_mode: query      # query | over_window
    track_source: auto     # tracker (track head) | motion (motion head) | auto
    track_chunk: 0         # queries per track-head run; 0 = as many as fit 4 GiB
    track_step: 16         # track grid spacing in model-input pixels
    motion_source: oldest  # oldest | previous
    confidence_threshold: q0.5
    world_frame: dept3r_world   # frame of ~/window_state's per-run world (the window's oldest camera)
    odom_frame: dept3r_odom     # persistent frame of ~/odom, ~/path, ~/map; TF <image frame> -> dept3r_odom
    base_frame: ""              # e.g. base_link: read base_link -> image frame off /tf_static, publish odom -> base_link
    path:
      max_poses: 10000
    map:
      voxel_size: 0.02          # odom_frame units
      max_points: 200000
      rate: 1.0                 # Hz, at most
    depth_topic: ""        # depth image for the metric scale; empty: none
    sync_slop: 0.02        # s, image/camera_info nearest-stamp match
    info_max_age: 1.0      # s, furthest latest camera_info an image falls back to; else dropped as stale
    queue_size: 2          # paired frames waiting for inference; oldest dropped when full
    image_transport: raw   # raw (<image>) | compressed (<image>/compressed); one subscription
    subscribe_compressed: false  # deprecated alias of image_transport: compressed
    lifecycle: false       # managed node: start unconfigured, `ros2 lifecycle set` drives it
    use_sim_time: false    # report times on /clock (rosgraph_msgs/Clock)
    rectify: auto          # auto (undistort when camera_info D is non-zero) | on | off (images already rectified)
    output_qos:
      reliability: best_effort   # best_effort | reliable: points, motion, depth (the rest is always reliable)
      depth: 2
    publish_tf: true
    publish_points: true
    publish_motion: true
    publish_tracks: true         # ~/tracks (dept3r_msgs/TrackArray)
    publish_track_markers: true  # ~/track_markers (visualization_msgs/MarkerArray)
    publish_depth: true
    publish_window_state: true   # ~/window_state (dept3r_msgs/WindowState)
    publish_odom: true           # ~/odom (nav_msgs/Odometry)
    publish_path: true           # ~/path (nav_msgs/Path)
    publish_map: true            # ~/map (sensor_msgs/PointCloud2)
    ipc:
      enable: false        # also publish the dense outputs over iceoryx2 (dept3r/<node>/...)
