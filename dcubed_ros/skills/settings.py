"""Skill-model settings per profile (config/skills.yaml) and where checkpoints live."""
from __future__ import annotations

from pathlib import Path

from ..config import PROFILES, deep_update, load_yaml

DATA_ROOT = Path(__file__).resolve().parent.parent / "data"
CHECKPOINT_ROOT = DATA_ROOT / "checkpoints"


def skills_profile(name: str) -> dict:
    """The merged skills settings of one profile (`common` overlaid with the profile's own section)."""
    data = load_yaml("skills.yaml")
    if name not in PROFILES or name not in data:
        raise ValueError(f"unknown profile {name!r}; choose one of {', '.join(PROFILES)}")
    cfg = deep_update(data.get("common", {}), data[name])
    cfg["profile"] = name
    return cfg


def shipped_dir(profile: str) -> Path:
    """The package's own checkpoints for a profile (dcubed_ros/data/checkpoints/<profile>)."""
    return CHECKPOINT_ROOT / profile


def shipped_play_path(cfg: dict) -> Path:
    """The package's play data file named by a skills profile's `data.file` (relative to dcubed_ros/data)."""
    return DATA_ROOT / cfg["data"]["file"]
