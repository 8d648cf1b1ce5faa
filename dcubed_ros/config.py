"""Finding and reading the YAML configuration in `config/`.

The files live in the repository's `config/` folder (source checkouts and editable installs) or in
`<prefix>/share/dcubed_ros/config` (pip and colcon installs). `DCUBED_CONFIG_DIR` overrides both.
"""
from __future__ import annotations

import copy
import os
import sys
from functools import lru_cache
from pathlib import Path

import yaml

PROFILES = ("quick", "paper")


def config_dir() -> Path:
    candidates = []
    if os.environ.get("DCUBED_CONFIG_DIR"):
        candidates.append(Path(os.environ["DCUBED_CONFIG_DIR"]))
    candidates.append(Path(__file__).resolve().parent.parent / "config")
    candidates.append(Path(sys.prefix) / "share" / "dcubed_ros" / "config")
    for c in candidates:
        if (c / "profiles.yaml").is_file():
            return c
    raise FileNotFoundError("dcubed_ros config folder not found; looked in " + ", ".join(map(str, candidates))
                            + " (set DCUBED_CONFIG_DIR to the folder holding profiles.yaml)")


@lru_cache(maxsize=None)
def _load(name: str) -> dict:
    path = config_dir() / name
    with open(path) as f:
        return yaml.safe_load(f) or {}


def load_yaml(name: str) -> dict:
    """A config file as a fresh dict (callers may modify it)."""
    return copy.deepcopy(_load(name))


def deep_update(base: dict, override: dict) -> dict:
    for k, v in override.items():
        if isinstance(v, dict) and isinstance(base.get(k), dict):
            deep_update(base[k], v)
        else:
            base[k] = v
    return base


def profile(name: str) -> dict:
    """The merged settings of one profile (`common` overlaid with the profile's own section)."""
    data = load_yaml("profiles.yaml")
    if name not in data or name == "common":
        raise ValueError(f"unknown profile {name!r}; choose one of {', '.join(PROFILES)}")
    return deep_update(data.get("common", {}), data[name])
