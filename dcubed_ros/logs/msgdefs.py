"""ROS 2 message definitions as MCAP stores them, and message classes, without a running ROS graph.

``full_text("sensor_msgs/msg/JointState")`` builds the schema data of the ROS 2 MCAP profile (schema
encoding ``ros2msg``) the way rosbag2 does (``LocalMessageDefinitionSource::get_full_text``): the
type's own ``.msg`` text as installed, comments included, then each dependency, depth first, each
listed once, the dependencies of one type in sorted order, each as::

    "\\n" + "=" * 80 + "\\n" + "MSG: pkg/Type\\n" + <its .msg text>

(exactly 80 ``=``: rosbags accepts nothing else). The ``.msg`` files are found in the ament prefixes
(``AMENT_PREFIX_PATH``), then beside the Python package of the interface (``<prefix>/lib/python3.X/
site-packages/<pkg>`` -> ``<prefix>/share/<pkg>``), then in ``sys.prefix/share`` (the project's venv,
where the PyPI ROS wheels and ``dcubed_msgs`` install them).
"""
from __future__ import annotations

import importlib
import importlib.util
import os
import re
import sys
from functools import lru_cache
from pathlib import Path

SEPARATOR = "=" * 80

PRIMITIVES = frozenset({
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16", "int32", "uint32",
    "int64", "uint64", "string", "wstring",
    # ROS 1 names still accepted by the ROS 2 .msg parser
    "time", "duration",
})

_TYPE_RE = re.compile(r"^([A-Za-z][A-Za-z0-9_]*)/(?:(msg|srv|action)/)?([A-Za-z][A-Za-z0-9_]*)$")


class MessageDefinitionError(LookupError):
    """A message type's definition (or class) cannot be found; the message says where we looked."""


def split_type(type_name: str) -> tuple[str, str, str]:
    """``"sensor_msgs/msg/JointState"`` or ``"sensor_msgs/JointState"`` -> ``("sensor_msgs", "msg", "JointState")``."""
    m = _TYPE_RE.match(type_name.strip())
    if not m:
        raise MessageDefinitionError(f"{type_name!r} is not a ROS 2 message type name (pkg/msg/Type)")
    return m.group(1), m.group(2) or "msg", m.group(3)


def normalize_type(type_name: str) -> str:
    """The canonical ROS 2 name, ``pkg/msg/Type``."""
    return "/".join(split_type(type_name))


def type_of_class(cls) -> str:
    """``sensor_msgs.msg.JointState`` (the class) -> ``"sensor_msgs/msg/JointState"``."""
    module = cls.__module__.split(".")
    return f"{module[0]}/{module[1]}/{cls.__name__}"


def search_prefixes(package: str) -> list[Path]:
    """Install prefixes that may hold ``share/<package>``, in search order."""
    prefixes = [Path(p) for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    try:
        spec = importlib.util.find_spec(package)
    except (ImportError, ValueError):
        spec = None
    if spec is not None and spec.submodule_search_locations:
        # <prefix>/lib/python3.X/site-packages/<package> (pip, colcon) or <prefix>/local/lib/...
        for location in spec.submodule_search_locations:
            parents = Path(location).resolve().parents
            prefixes += [parents[i] for i in (2, 3) if len(parents) > i]
    prefixes.append(Path(sys.prefix))
    seen, out = set(), []
    for p in prefixes:
        if p not in seen:
            seen.add(p)
            out.append(p)
    return out


@lru_cache(maxsize=None)
def definition_file(type_name: str) -> Path:
    """The installed ``.msg`` file of a message type."""
    pkg, ns, name = split_type(type_name)
    tried = []
    for prefix in search_prefixes(pkg):
        path = prefix / "share" / pkg / ns / f"{name}.{ns}"
        if path.is_file():
            return path
        tried.append(str(path))
    raise MessageDefinitionError(f"no definition of {pkg}/{ns}/{name}: none of " + ", ".join(tried)
                                 + " exists (is the interface package installed and its prefix in "
                                   "AMENT_PREFIX_PATH?)")


@lru_cache(maxsize=None)
def definition_text(type_name: str) -> str:
    """The ``.msg`` text of one type exactly as installed."""
    return definition_file(type_name).read_text()


def dependencies(text: str, package: str) -> list[str]:
    """The message types used by the fields of a ``.msg`` text, as ``pkg/Type``, sorted, each once."""
    deps = set()
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        field_type = line.split()[0]
        base = re.sub(r"\[[^\]]*\]$", "", field_type)   # float64[], T[3], T[<=5]
        base = base.split("<=", 1)[0]                     # string<=10
        if base in PRIMITIVES:
            continue
        if "/" in base:
            parts = base.split("/")
            base = f"{parts[0]}/{parts[-1]}"              # pkg/msg/Type -> pkg/Type
        else:
            base = f"{package}/{base}"
        deps.add(base)
    return sorted(deps)


@lru_cache(maxsize=None)
def full_text(type_name: str) -> str:
    """The MCAP ``ros2msg`` schema data of a type: its text and all its dependencies (see module doc)."""
    root = normalize_type(type_name)
    seen: set[str] = set()

    def append(name: str) -> str:
        pkg = split_type(name)[0]
        text = definition_text(name)
        out = text
        for dep in dependencies(text, pkg):
            if dep in seen:
                continue
            seen.add(dep)
            out += "\n" + SEPARATOR + "\n" + "MSG: " + dep + "\n" + append(dep)
        return out

    return append(root)


def message_class(type_name: str):
    """The Python class of a message type (``rosidl_runtime_py.get_message`` without that package)."""
    pkg, ns, name = split_type(type_name)
    try:
        return getattr(importlib.import_module(f"{pkg}.{ns}"), name)
    except (ImportError, AttributeError) as e:
        raise MessageDefinitionError(f"no Python class for {pkg}/{ns}/{name} ({e}); is its interface "
                                     "package installed and on PYTHONPATH?") from None
