"""recorder node: logs ROS 2 topics to an MCAP file."""
import argparse
import sys

DESCRIPTION = (
    "Record ROS 2 topics (by default the planner's /dcubed/trajectory and /dcubed/progress and the "
    "hand's /leap_hand/joint_states and /leap_hand/cmd) to an MCAP file in the ROS 2 profile "
    "(ros2msg schemas, CDR messages as received), readable by rosbag2, mcap and rosbags. "
    "Parameters: config/recorder.yaml (pass with --ros-args --params-file)."
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="recorder", description=DESCRIPTION)
    parser.add_argument("--output-dir", help="folder for the .mcap files (parameter 'output_dir')")
    parser.add_argument("topics", nargs="*", help="topics to record (parameter 'topics')")
    return parser


def main(argv=None) -> int:
    # parse_known_args: ROS arguments (--ros-args ...) are not ours to reject.
    build_parser().parse_known_args(argv)
    print("recorder: this node is not implemented yet in this version", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
