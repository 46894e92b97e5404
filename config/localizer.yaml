# Default parameters of the semcond localizer node (ros2 run semcond_ros localizer --ros-args --params-file ...).
# `map` has no usable default: set it here or with -p map:=DIR.
/**:  # any node this file is given to (namespaced or not)
  ros__parameters:
    map: ""                    # map bundle directory (semcond map build)
    device: auto               # cpu | cuda | auto
    precision: fp32            # fp32 | bf16 | fp16
    max_keypoints: 0           # 0 = the map's setting
    retrieval_k: 10
    matching: segments         # segments | union | points | per_image (2D-3D matching strategy)
    runtime: auto              # CNNs on the CPU: auto (OpenVINO for both CNNs; XFeat always f32) | torch | openvino
    semantic_precision: auto   # semantic backbone on OpenVINO: auto (bf16 on CPUs with AMX/AVX512-BF16, else as precision) | fp32 | bf16
    ransac_max_error: 12.0     # px
    min_inliers: 30
    max_rate_hz: 0.0           # 0 = as fast as possible
    image_topic: image
    camera_info_topic: camera_info
    compressed_topic: ""       # e.g. image/compressed; empty = off
    qos: sensor_data           # sensor_data | reliable
    map_frame: map
    camera_frame: ""           # empty = the image header's frame_id
    queue_size: 1
    overlap: false             # extract frame t+1 while frame t is matched (second thread); see README Performance
    feature_cache_size: 16
    publish_tf: true
    warmup: true
    num_threads: 0             # torch CPU threads; 0 = default
    max_image_side: 0          # longer frames are shrunk to it (K scaled exactly); 0 = the map images' long side
    max_principal_point_offset: 0.25  # camera_info whose principal point is farther from the centre (fraction of the side) is refused
    verify: true               # verify every pose before publishing (refusals are failures with a reason)
    gate: true                 # hold back poses inconsistent with the last published one and the time elapsed
    max_speed_mps: 2.0         # gate: fastest plausible camera motion (hand-held / wheeled robot)
    max_angular_dps: 120.0     # gate: fastest plausible rotation
    confirm_frames: 3          # gate: consistent held poses that confirm a relocation
    disambiguate: true         # gate: publish the one place of an ambiguous frame consistent with the prior
    max_prior_age_s: 3.0       # … only while the last pose accepted on its own evidence is this recent (s)
    prior_hypotheses: true     # ambiguous frame + recent prior: also weigh the place the prior predicts
    prior_retrieval: false     # retrieve near the last pose instead of by appearance (unsafe with repeated structure)
    raw_image: true            # read sensor_msgs/Image from its serialized bytes (no deserialization copy); false = rclpy's
    profile: false             # debug: per-frame timestamps of the frame path in ~/frame_status (prof_* keys)
