# Parameters of the replay node: ros2 run dcubed_ros replay <file.mcap> --ros-args --params-file config/replay.yaml
# (the command line's file, --rate, --loop, --topics and --salvage override these).
replay:
  ros__parameters:
    file: ""                      # the .mcap log to replay
    rate: 1.0                     # playback speed factor (2.0 = twice as fast)
    loop: false                   # start again at the end of the log
    topics: [""]                  # topics to republish; [""] = all topics of the log
    salvage: false                # replay what is readable of a truncated or corrupt log instead of refusing it
    latched_topics:               # published transient local when the log holds no QoS for them
      - /dcubed/trajectory
    wait_for_subscribers_s: 2.0   # before starting, wait this long at most for a subscriber on every topic
    linger_s: 1.0                 # after the last message, keep publishing endpoints up this long
