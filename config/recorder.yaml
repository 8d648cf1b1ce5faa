# Parameters of the recorder node: ros2 run dcubed_ros recorder --ros-args --params-file config/recorder.yaml
recorder:
  ros__parameters:
    topics:                       # topics to record (their types are found on the graph)
      - /dcubed/trajectory
      - /dcubed/progress
      - /leap_hand/joint_states
      - /leap_hand/cmd
    output_dir: runs              # one <date>_<time>.mcap file per recording
    max_bytes: 1073741824         # stop (and close the file) after 1 GiB; 0 = no limit
    max_duration_s: 0.0           # stop after this many seconds; 0 = no limit
