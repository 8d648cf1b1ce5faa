# Parameters of the planner node: ros2 run dcubed_ros planner --ros-args --params-file config/planner.yaml
planner:
  ros__parameters:
    task: folding              # one of the six tasks
    goal_index: 0              # which stored goal shape of the task
    method: dcubed             # dcubed, dcubed_raw, dcubed_grad, mppi, skill_mppi, diffusion_es, ldm_guidance, grad_opt, hold_still
    profile: quick             # quick (CPU, minutes on 2 cores) or paper (GPU, the paper's settings)
    seed: 0
    budget: 0                  # simulator rollouts; 0 = the profile's default (config/profiles.yaml: optim)
    samples: 0                 # D-Cubed candidates per reverse step; 0 = the profile's default
    coupled_hands: -1.0        # two-hand tasks: share in [0, 1] of candidates whose hands move by one mirrored
                               # skill trajectory (docs/eval/README.md); -1 = the profile's (quick: 0.5, skill-MPPI 0)
    base: free                 # free: the task's action space (the benchmark's; the wrist's path goes to
                               # wrist_path_topic); fixed: the wrist held, fingers only (single-hand tasks):
                               # what a LEAP hand without an arm executes is exactly what was planned
    arch: ""                   # Taichi backend: cpu, cuda, or "" for cuda when available
    plan_on_start: true        # plan once at start-up (otherwise wait for a Plan action goal)
    output_dir: runs           # where trajectories, progress and renders of each run are written
    step_duration_s: 0.05      # real time per env step: time_from_start = step * step_duration_s
    trajectory_topic: /dcubed/trajectory   # trajectory_msgs/JointTrajectory, transient local
    progress_topic: /dcubed/progress       # dcubed_msgs/OptimisationProgress
    wrist_path_topic: /dcubed/wrist_path   # trajectory_msgs/MultiDOFJointTrajectory, transient local: the wrist's
                                           # timed path (base: free) for an arm's driver to follow
    action_name: /dcubed/plan              # dcubed_msgs/action/Plan
    render_video: true         # write rollout.mp4 of the plan beside its goal
    linger_s: 2.0              # with --exit-after-plan: keep the latched trajectory up this long after publishing
    # `dcubed demo` waits this long for the trajectory, from its start: deadline_base_s (start-up, on a loaded
    # 2-core machine) + deadline_per_rollout_s x the rollouts the plan may spend (quick dcubed: 300 + 15 x 89 s)
    deadline_base_s: 300.0
    deadline_per_rollout_s: 15.0
