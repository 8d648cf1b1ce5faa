# Parameters of the replay node: ros2 run dcubed_ros replay --ros-args --params-file config/replay.yaml
replay:
  ros__parameters:
    file: ""                      # the .mcap log to replay
    rate: 1.0                     # playback speed factor
    loop: false                   # start again at the end of the log
    topics: []                    # topics to republish; empty = all topics of the log
