"""leap_driver node: streams joint trajectories to the LEAP hand's Dynamixel bus."""
import argparse
import sys

DESCRIPTION = (
    "Drive a LEAP hand: execute trajectory_msgs/JointTrajectory from /dcubed/trajectory (and the "
    "ExecuteTrajectory action) by streaming position goals to the hand's 16 Dynamixel motors "
    "(Protocol 2.0), take direct commands on /leap_hand/cmd and publish /leap_hand/joint_states. "
    "The bus is a real serial port (--port /dev/ttyUSB0) or the simulated bus (--port sim:). "
    "Parameters: config/leap_driver.yaml (pass with --ros-args --params-file)."
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="leap_driver", description=DESCRIPTION)
    parser.add_argument("--port", help="serial port such as /dev/ttyUSB0, or sim: for the simulated bus "
                                       "(parameter 'port')")
    parser.add_argument("--baudrate", type=int, help="bus baud rate (parameter 'baudrate')")
    return parser


def main(argv=None) -> int:
    # parse_known_args: ROS arguments (--ros-args ...) are not ours to reject.
    build_parser().parse_known_args(argv)
    print("leap_driver: this node is not implemented yet in this version", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
