"""Skill checkpoints: one torch file per model (vae.pt, ldm.pt, raw_ldm.pt) holding everything needed to
rebuild it, check it, and resume its training.

Contents (plain types and tensors only, so they load with `torch.load(weights_only=True)`):
format/version, kind ("vae", "ldm", or "raw_ldm": the diffusion model over raw actions), profile, model
config, training config, dataset hash and size, model state, optimiser state, step, RNG state, loss
history, and per-kind extras (the LDM records the hash of the VAE whose latents it was trained on, the
raw-action model its token layout). Writes are atomic (temporary file, then rename), so an interrupted
save never leaves a half-written checkpoint behind.
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path

import torch

FORMAT = "dcubed_ros.skills"
VERSION = 1
KINDS = ("vae", "ldm", "raw_ldm")
TRAIN_TARGET = {"vae": "vae", "ldm": "ldm", "raw_ldm": "raw-ldm"}  # kind -> `dcubed train <target>`


class CheckpointError(RuntimeError):
    """A checkpoint is missing, unreadable, or not the one asked for; the message names the file."""


def state_hash(state_dict: dict) -> str:
    """sha256 over a state dict's names and tensor bytes (order-independent of dict insertion)."""
    h = hashlib.sha256()
    for k in sorted(state_dict):
        v = state_dict[k]
        h.update(k.encode())
        if torch.is_tensor(v):
            h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def save(path, payload: dict) -> Path:
    path = Path(path)
    if payload.get("kind") not in KINDS:
        raise ValueError(f"checkpoint kind must be one of {KINDS}")
    path.parent.mkdir(parents=True, exist_ok=True)
    data = {"format": FORMAT, "version": VERSION, **payload}
    tmp = path.with_name(path.name + ".tmp")
    torch.save(data, tmp)
    os.replace(tmp, path)
    return path


def load(path, kind: str, profile: str | None = None, map_location="cpu") -> dict:
    """Read and check a checkpoint. Raises CheckpointError (naming the file) when it is missing, corrupt,
    of another kind, or of another profile than `profile` (when given)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{kind} checkpoint {path} does not exist"
                              + (f" (train one with: dcubed train {TRAIN_TARGET[kind]} --profile {profile or 'quick'}"
                                 f" --out {path.parent})" if kind in KINDS else ""))
    try:
        data = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # torch raises several kinds for damaged zip/pickle data
        raise CheckpointError(f"{kind} checkpoint {path} is corrupt or truncated and cannot be read "
                              f"({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from e
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a dcubed_ros skills checkpoint")
    if data.get("version") != VERSION:
        raise CheckpointError(f"{path}: checkpoint format version {data.get('version')}, this code reads {VERSION}")
    if data.get("kind") != kind:
        raise CheckpointError(f"{path} holds a {data.get('kind')!r} model, expected {kind!r}")
    for key in ("profile", "model_config", "model"):
        if key not in data:
            raise CheckpointError(f"{path}: checkpoint lacks {key!r}")
    if profile is not None and data["profile"] != profile:
        raise CheckpointError(f"{path} was trained with profile {data['profile']!r}, but profile {profile!r} "
                              f"was asked for (its network sizes differ); use --profile {data['profile']} "
                              f"or a checkpoint trained with {profile!r}")
    return data
