# Parameters of the recorder node: ros2 run dcubed_ros recorder --ros-args --params-file config/recorder.yaml
# Files: <output_dir>/<run_name>/<file_stem>_0.mcap, _1.mcap, ... (or <run_dir>/<file_stem>_<n>.mcap).
recorder:
  ros__parameters:
    topics:                       # topics to record
      - /dcubed/trajectory
      - /dcubed/progress
      - /leap_hand/joint_states
      - /leap_hand/cmd
      - /dcubed/wrist_path
    types:                        # one per topic (pkg/msg/Type); "" = take the type found on the graph
      - trajectory_msgs/msg/JointTrajectory
      - dcubed_msgs/msg/OptimisationProgress
      - sensor_msgs/msg/JointState
      - sensor_msgs/msg/JointState
      - trajectory_msgs/msg/MultiDOFJointTrajectory
    latched_topics:               # subscribed transient local until publishers say otherwise (a late
      - /dcubed/trajectory        # recorder still gets the last message); others reliable, volatile
      - /dcubed/wrist_path
    output_dir: runs              # parent of the run folders
    run_name: ""                  # run folder name; "" = <date>_<time>
    run_dir: ""                   # record into this folder exactly (overrides output_dir/run_name)
    file_stem: log                # <file_stem>_<n>.mcap
    max_bytes: 1073741824         # start a new file after 1 GiB; 0 = no limit
    max_duration_s: 0.0           # start a new file after this many seconds of log time; 0 = no limit
    flush_interval_s: 1.0         # finish the chunk in progress this often: a crash loses at most this much
    chunk_size: 524288            # bytes (uncompressed) per MCAP chunk
    compression: zstd             # zstd, lz4 or none
    discovery_period_s: 0.5       # look for the types/publishers of topics not yet subscribed this often
    depth: 1000                   # queue depth of the subscriptions (KEEP_LAST; 10 s of 100 Hz joint states)
    task: ""                      # run metadata (the dcubed_run metadata record of each file)
    goal: ""
    method: ""
