"""QoS of recorded topics as rosbag2 stores it: the channel metadata ``offered_qos_profiles``, a YAML list
of profiles in rosbag2 Jazzy's (metadata version 9) spelling. Plain dicts here; ``to_rclpy`` makes an
``rclpy.qos.QoSProfile`` (rclpy imported only there)."""
from __future__ import annotations

import yaml

# rosbag2's spelling of an infinite duration (RMW_DURATION_INFINITE = 2^63 - 1 ns)
INFINITE = {"sec": 9223372036, "nsec": 854775807}


def profile(reliability="reliable", durability="volatile", depth=10, history="keep_last") -> dict:
    return {"history": history, "depth": int(depth), "reliability": reliability, "durability": durability,
            "deadline": dict(INFINITE), "lifespan": dict(INFINITE), "liveliness": "automatic",
            "liveliness_lease_duration": dict(INFINITE), "avoid_ros_namespace_conventions": False}


def dump(profiles: list[dict]) -> str:
    return yaml.safe_dump(list(profiles), sort_keys=False, default_flow_style=False).strip() if profiles else ""


_ENUMS = {  # rosbag2 metadata version <= 8 wrote the rmw enum values
    "history": {0: "system_default", 1: "keep_last", 2: "keep_all"},
    "reliability": {0: "system_default", 1: "reliable", 2: "best_effort"},
    "durability": {0: "system_default", 1: "transient_local", 2: "volatile"},
}


def load(text: str | bytes | None) -> list[dict]:
    """Profiles from ``offered_qos_profiles`` (either spelling); [] for none or unreadable YAML."""
    if not text:
        return []
    try:
        items = yaml.safe_load(text.decode() if isinstance(text, bytes) else text) or []
    except yaml.YAMLError:
        return []
    out = []
    for item in items if isinstance(items, list) else []:
        if not isinstance(item, dict):
            continue
        p = profile()
        for key in ("history", "reliability", "durability"):
            v = item.get(key, p[key])
            p[key] = _ENUMS[key].get(v, "system_default") if isinstance(v, int) else str(v).lower()
        p["depth"] = int(item.get("depth", 10) or 0)
        out.append(p)
    return out


def merged(profiles: list[dict], default: dict | None = None) -> dict:
    """One profile that works with all the offered ones, as rosbag2 chooses for recording and playback:
    transient local only if every publisher offers it, best effort if any publisher is best effort."""
    if not profiles:
        return dict(default or profile())
    durable = all(p["durability"] == "transient_local" for p in profiles)
    best_effort = any(p["reliability"] == "best_effort" for p in profiles)
    depth = max([p["depth"] for p in profiles] + [1])
    return profile("best_effort" if best_effort else "reliable", "transient_local" if durable else "volatile",
                   depth if durable else max(depth, 10))


def incompatible(subscription: dict, offered: list[dict]) -> bool:
    """Whether a subscription with this profile misses some of the offering publishers (a reliable one
    does not match a best-effort publisher, a transient-local one does not match a volatile publisher)."""
    return any((subscription["reliability"] == "reliable" and p["reliability"] == "best_effort")
               or (subscription["durability"] == "transient_local" and p["durability"] == "volatile")
               for p in offered)


def to_rclpy(p: dict):
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    history = HistoryPolicy.KEEP_ALL if p.get("history") == "keep_all" else HistoryPolicy.KEEP_LAST
    return QoSProfile(
        history=history, depth=max(1, int(p.get("depth", 10))),
        reliability=ReliabilityPolicy.BEST_EFFORT if p.get("reliability") == "best_effort"
        else ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if p.get("durability") == "transient_local"
        else DurabilityPolicy.VOLATILE)


def from_rclpy(q) -> dict:
    """A profile dict from an rclpy ``QoSProfile`` (e.g. ``TopicEndpointInfo.qos_profile``)."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, ReliabilityPolicy

    return profile("best_effort" if q.reliability == ReliabilityPolicy.BEST_EFFORT else "reliable",
                   "transient_local" if q.durability == DurabilityPolicy.TRANSIENT_LOCAL else "volatile",
                   q.depth, "keep_all" if q.history == HistoryPolicy.KEEP_ALL else "keep_last")
