"""ROS 2 nodes of dcubed_ros: thin shells around the library (parameters, topics, actions).

Each module has ``main(argv=None)``; they are started by ``ros2 run dcubed_ros <name>`` through the
launchers in ``<prefix>/lib/dcubed_ros/`` or by the console scripts of the same names.
"""

NODE_NAMES = ("planner", "leap_driver", "recorder", "replay")
