"""planner node: runs a D-Cubed optimisation and publishes the open-loop trajectory."""
import argparse
import sys

DESCRIPTION = (
    "Run a D-Cubed trajectory optimisation (latent diffusion skills + cross-entropy selection against "
    "the batched MPM simulator) for a task and goal, then publish the open-loop "
    "trajectory_msgs/JointTrajectory on /dcubed/trajectory (transient local, so a driver that starts "
    "later still receives it) and optimisation progress on /dcubed/progress. Parameters: "
    "config/planner.yaml (pass with --ros-args --params-file)."
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="planner", description=DESCRIPTION)
    parser.add_argument("--task", help="task name, e.g. folding (parameter 'task')")
    parser.add_argument("--goal-index", type=int, help="index of the goal shape (parameter 'goal_index')")
    parser.add_argument("--method", help="dcubed or a baseline (parameter 'method')")
    parser.add_argument("--profile", help="quick (CPU) or paper (GPU) (parameter 'profile')")
    return parser


def main(argv=None) -> int:
    # parse_known_args: ROS arguments (--ros-args ...) are not ours to reject.
    build_parser().parse_known_args(argv)
    print("planner: this node is not implemented yet in this version", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
