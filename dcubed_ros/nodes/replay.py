"""replay node: republishes an MCAP log."""
import argparse
import sys

DESCRIPTION = (
    "Replay an MCAP log written by the recorder (or rosbag2): republish its messages on their original "
    "topics with their original types and timing, scaled by --rate, optionally looping and limited to "
    "some topics. Parameters: config/replay.yaml (pass with --ros-args --params-file)."
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="replay", description=DESCRIPTION)
    parser.add_argument("log", nargs="?", help="the .mcap file to replay (parameter 'file')")
    parser.add_argument("--rate", type=float, help="playback speed factor (parameter 'rate')")
    parser.add_argument("--loop", action="store_true", help="start again at the end (parameter 'loop')")
    return parser


def main(argv=None) -> int:
    # parse_known_args: ROS arguments (--ros-args ...) are not ours to reject.
    build_parser().parse_known_args(argv)
    print("replay: this node is not implemented yet in this version", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
