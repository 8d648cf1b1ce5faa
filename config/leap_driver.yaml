# Parameters of the leap_driver node: ros2 run dcubed_ros leap_driver --ros-args --params-file config/leap_driver.yaml
# (--port on the command line overrides 'port'). Motor facts: ../shared/reference/leap.md.
leap_driver:
  ros__parameters:
    port: "sim:"                  # /dev/ttyUSB0 (or /dev/serial/by-id/...) for the real hand, sim: for the simulated bus
    baudrate: 4000000             # the motors' Baud Rate(8) must be 6 (4 Mbps)
    side: right                   # right, or left (joint names get the left_ prefix)
    control_rate_hz: 100.0        # position goals written to the bus and joint states published per second
    kp: 600                       # Position P gain(84); the MCP side joints 0/4/8 get side_gain_scale of it
    ki: 0                         # Position I gain(82)
    kd: 200                       # Position D gain(80); side joints scaled as kp
    side_gain_scale: 0.75
    current_limit_ma: 350         # Goal Current(102): the current cap in current-based position mode (Lite ~300, full hand up to ~550)
    max_joint_speed_rad_s: 3.0    # commands are rate-limited to this joint speed
    clamp_out_of_limits: false    # false: reject a trajectory outside the joint limits; true: clamp it, with a warning
    goal_tolerance_rad: 0.05      # used when a goal's goal_tolerance is 0
    goal_time_tolerance_s: 1.0    # used when a goal's goal_time_tolerance is 0
    stale_stamp_tolerance_s: 1.0  # an action goal whose header stamp is older than this is refused (stamp 0 = now)
    execute_topic_trajectories: true  # execute trajectories from trajectory_topic (the last one is latched)
    move_home_on_start: false     # ramp to the open hand (all joints 0) at start-up
    release_on_shutdown: false    # false: hold position when the node stops; true: torque off (the hand goes limp)
    return_delay_us: 0            # Return Delay Time(9) written at start-up (default of the motors: 500 us)
    latency_timer_ms: 16.0        # dynamixel-sdk read timeouts; set 1 together with the FTDI latency_timer = 1
    bus_watchdog_ms: 0            # Bus Watchdog(98): motors stop when the bus is quiet this long; 0 = off
    error_poll_hz: 5.0            # Hardware Error Status(70) polled this often (the alert bit is checked on every read)
    reconnect_period_s: 0.5       # after a disconnect, a silent motor or a quiet bus, try again this often
    log_summary_period_s: 5.0     # a fault that lasts, or an error that repeats, is summed up in one line this often
    # Heat (thermal.py): Present Temperature(146) is read at a low rate; near a motor's Temperature Limit(31)
    # (70 degC by default: there it shuts itself down, torque off) the driver warns, then lowers its current cap.
    temperature_poll_hz: 1.0      # 0 = never read
    temperature_warn_margin_c: 10.0    # one warning per motor this far below its limit
    temperature_derate_margin_c: 5.0   # this far below it, the motor's Goal Current drops to temperature_derate_current_ma
    temperature_derate_current_ma: 200 # the lowered cap (less heat, as current squared; less grip)
    temperature_hysteresis_c: 3.0      # cool this far below a threshold before warning again / getting the full cap back
    trajectory_topic: /dcubed/trajectory
    joint_states_topic: /leap_hand/joint_states
    cmd_topic: /leap_hand/cmd
    action_name: /leap_hand/execute_trajectory
    service_prefix: /leap_hand    # <prefix>/torque (SetBool), <prefix>/hold, <prefix>/reboot (Trigger)
