"""MCAP logs in the ROS 2 profile, shared by the recorder, replay and the dataset import.

No ROS graph needed: ``msgdefs`` finds message definitions in the installed ``.msg`` files, ``writer``
writes raw CDR bytes with ``ros2msg`` schemas, ``reader`` reads (and salvages) logs, ``replay`` holds
the playback schedule, ``replay_sim`` the recorded trajectory and the joint-tracking plot.
"""
from .msgdefs import MessageDefinitionError, full_text, message_class, normalize_type
from .reader import LogError, LogMessage, LogReader, TopicInfo, log_files, open_log, stamp_ns
from .writer import RUN_METADATA, LogWriter, RunWriter, default_run_name, package_version

__all__ = ["MessageDefinitionError", "full_text", "message_class", "normalize_type", "LogError", "LogMessage",
           "LogReader", "TopicInfo", "log_files", "open_log", "stamp_ns", "RUN_METADATA", "LogWriter",
           "RunWriter", "default_run_name", "package_version"]
