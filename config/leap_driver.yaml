# Parameters of the leap_driver node: ros2 run dcubed_ros leap_driver --ros-args --params-file config/leap_driver.yaml
leap_driver:
  ros__parameters:
    port: "sim:"                  # /dev/ttyUSB0 for the real hand, sim: for the simulated bus
    baudrate: 4000000
    control_rate_hz: 100.0        # position goals written to the bus and joint states published per second
    kp: 600                       # Dynamixel position P gain
    ki: 0                         # position I gain
    kd: 200                       # position D gain
    current_limit_ma: 350         # per-motor current limit
    max_joint_speed_rad_s: 3.0    # commands are rate-limited to this joint speed
    clamp_out_of_limits: false    # false: reject a trajectory outside the joint limits; true: clamp it
    trajectory_topic: /dcubed/trajectory
    joint_states_topic: /leap_hand/joint_states
    cmd_topic: /leap_hand/cmd
