"""The training command (tiny runs: a few steps on a small dataset), resuming, and checkpoint errors."""
import shutil

import pytest
import torch

from dcubed_ros.skills import checkpoint as ckpt
from dcubed_ros.skills.play_data import generate
from dcubed_ros.skills.pretrained import load_skills
from dcubed_ros.skills.settings import shipped_dir
from dcubed_ros.skills.train import build_parser, main


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """vae (4 steps, then resumed to 6) and ldm (3 steps) trained by the command on 3000 steps of play."""
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("skills")
    data = generate(3000, seed=7, episode_steps=500).save(root / "play.npz")
    out = root / "run"
    common = ["--profile", "quick", "--out", str(out), "--data", str(data), "--device", "cpu"]
    assert main(["vae", *common, "--steps", "4"]) == 0
    first = ckpt.load(out / "vae.pt", "vae", profile="quick")
    assert main(["vae", *common, "--steps", "6", "--resume"]) == 0
    assert main(["ldm", *common, "--steps", "3"]) == 0
    return out, data, common, first


def test_command_writes_checkpoints_and_curves(tiny_run):
    out, data, _, first = tiny_run
    assert first["step"] == 4
    vae = ckpt.load(out / "vae.pt", "vae", profile="quick")
    assert vae["step"] == 6 and vae["history"]["step"][:len(first["history"]["step"])] == first["history"]["step"]
    assert vae["dataset"]["steps"] == 3000 and len(vae["dataset"]["hash"]) == 64
    assert vae["model_config"]["hidden"] > 0 and vae["train_config"]["steps"] == 6 and vae["optimizer"]
    ldm = ckpt.load(out / "ldm.pt", "ldm", profile="quick")
    assert ldm["vae_hash"] == ckpt.state_hash(vae["model"])
    assert ldm["model"]["latent_std"].shape == (vae["model_config"]["latent_dim"],)
    for name in ("vae_loss.png", "ldm_loss.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    skills = load_skills("quick", out)
    a = skills.decode(skills.prior(2))
    assert a.shape == (2, 150, 22) and a.abs().max() <= 1


def test_resume_is_a_no_op_when_done(tiny_run, capsys):
    out, data, common, _ = tiny_run
    assert main(["vae", *common, "--steps", "6", "--resume"]) == 0
    assert "already trained" in capsys.readouterr().out


def test_resume_refuses_other_data(tiny_run, tmp_path, capsys):
    out, _, common, _ = tiny_run
    other = generate(3000, seed=8, episode_steps=500).save(tmp_path / "other.npz")
    args = [a if a != str(tiny_run[1]) else str(other) for a in common]
    assert main(["vae", *args, "--steps", "8", "--resume"]) == 2
    assert "other play data" in capsys.readouterr().err


def test_ldm_needs_a_vae(tmp_path, capsys):
    assert main(["ldm", "--profile", "quick", "--out", str(tmp_path / "empty"), "--steps", "1"]) == 2
    err = capsys.readouterr().err
    assert "vae.pt" in err and "does not exist" in err and "dcubed train vae" in err


def test_wrong_profile_names_the_file():
    with pytest.raises(ckpt.CheckpointError, match=r"vae\.pt was trained with profile 'quick'.*'paper'"):
        load_skills("paper", shipped_dir("quick"))


def test_missing_paper_checkpoints_say_how_to_train(tmp_path):
    with pytest.raises(ckpt.CheckpointError, match=r"vae\.pt does not exist.*dcubed train vae --profile paper"):
        load_skills("paper", tmp_path)


@pytest.mark.parametrize("damage", ["truncate", "garbage", "empty"])
def test_corrupt_checkpoint_names_the_file(tmp_path, damage):
    src = shipped_dir("quick")
    shutil.copy(src / "vae.pt", tmp_path / "vae.pt")
    shutil.copy(src / "ldm.pt", tmp_path / "ldm.pt")
    raw = (src / "ldm.pt").read_bytes()
    bad = {"truncate": raw[: len(raw) // 3], "garbage": b"\x00garbage" * 100, "empty": b""}[damage]
    (tmp_path / "ldm.pt").write_bytes(bad)
    with pytest.raises(ckpt.CheckpointError, match=r"ldm\.pt is corrupt or truncated"):
        load_skills("quick", tmp_path)


def test_kind_mismatch_and_foreign_vae(tmp_path, tiny_run):
    src = shipped_dir("quick")
    shutil.copy(src / "vae.pt", tmp_path / "ldm.pt")
    with pytest.raises(ckpt.CheckpointError, match=r"ldm\.pt holds a 'vae' model"):
        ckpt.load(tmp_path / "ldm.pt", "ldm")
    shutil.copy(src / "ldm.pt", tmp_path / "ldm.pt")
    shutil.copy(tiny_run[0] / "vae.pt", tmp_path / "vae.pt")  # a VAE the shipped LDM was not trained on
    with pytest.raises(ckpt.CheckpointError, match="another VAE"):
        load_skills("quick", tmp_path)


def test_parser_is_the_dcubed_train_command():
    p = build_parser()
    assert p.prog == "dcubed train"
    args = p.parse_args(["ldm", "--profile", "paper", "--resume"])
    assert (args.model, args.profile, args.resume, args.out) == ("ldm", "paper", True, None)
    with pytest.raises(SystemExit):
        p.parse_args(["gan"])
