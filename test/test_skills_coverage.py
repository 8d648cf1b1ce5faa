"""Coverage (dcubed_ros/skills/coverage.py): a task demonstration encoded and decoded by the skill VAE alone,
rolled out, against the demonstration itself -- the measure of whether play data covers a task (issue 18's
bar). The bar itself (0.9 of every demonstration's improvement) is not met by the shipped skills
(docs/skills.md); these tests hold the tool to what its table says."""
import numpy as np
import pytest
import torch

from dcubed_ros.skills.coverage import invert, main, reconstruct
from dcubed_ros.skills.pretrained import load_skills, load_vae
from dcubed_ros.skills.settings import shipped_dir
from dcubed_ros.sim import goals as goal_store


@pytest.fixture(scope="module")
def skills():
    torch.set_num_threads(1)
    return load_skills("quick")


def test_reconstruction_needs_no_ldm(skills):
    """The LDM only normalises latents, which encoding and decoding undo: the VAE alone reconstructs as the
    VAE-and-LDM pair does, so a VAE can be measured before an LDM is trained on it."""
    demo = goal_store.load("folding", "quick")["actions"][:2].astype(np.float64)
    alone = reconstruct(load_vae(shipped_dir("quick") / "vae.pt"), demo, 1, False)
    with torch.no_grad():
        pair = skills.decode(skills.encode(torch.as_tensor(demo, dtype=torch.float32))).numpy()
    assert alone.shape == demo.shape
    np.testing.assert_allclose(alone, pair, atol=1e-4)
    assert np.mean((alone - demo) ** 2) < np.mean(demo ** 2)  # it is a reconstruction, not zeros


def test_each_hand_is_rebuilt_from_its_own_actions(skills):
    """A two-hand demonstration's 44 numbers are two hands' 22: each comes back in its own columns."""
    demo = goal_store.load("bun", "quick")["actions"][:1].astype(np.float64)
    rec = reconstruct(skills.vae, demo, 2, False)
    own = [np.mean((rec[..., h * 22:(h + 1) * 22] - demo[..., h * 22:(h + 1) * 22]) ** 2) for h in (0, 1)]
    swapped = [np.mean((rec[..., h * 22:(h + 1) * 22] - demo[..., (1 - h) * 22:(2 - h) * 22]) ** 2) for h in (0, 1)]
    assert max(own) < min(swapped), (own, swapped)


def test_the_command_measures_a_vae_on_its_own(capsys):
    """`coverage --vae FILE --demos 3 --invert 100` rolls out Flip's fourth demonstration, its reconstruction
    and the decoder's best one: the shipped VAE keeps most of that demonstration's improvement (0.94 of it in
    docs/skills.md's table), and the fitted latents reproduce its actions at least as closely."""
    assert main(["--vae", str(shipped_dir("quick") / "vae.pt"), "--tasks", "flip", "--demos", "3",
                 "--invert", "100"]) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| flip |")]
    assert len(rows) == 1
    cells = rows[0].split("|")
    demo_improvement, share, mse, fitted_share, fitted_mse = (float(cells[k]) for k in (3, 5, 6, 7, 8))
    assert demo_improvement > 0.5 and share > 0.7, rows[0]
    assert 0.0 <= fitted_share and fitted_mse <= mse, rows[0]


def test_the_decoders_best_finds_a_motion_the_decoder_can_make_where_the_encoder_misses_it(skills):
    """Inversion answers "can any latents make this motion?": for actions the decoder itself made from latents
    off the encoder's map, the fit recovers them far more closely than encoding does; with no steps it is the
    encoder's reconstruction, and it never ends worse than where it started."""
    demo = goal_store.load("folding", "quick")["actions"][:1].astype(np.float64)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        z = skills.vae.encode_trajectory(torch.as_tensor(demo, dtype=torch.float32))
        made = skills.vae.decode_trajectory(z + 0.7 * torch.randn(z.shape, generator=g)).numpy().astype(np.float64)
    encoded = np.mean((reconstruct(skills.vae, made, 1, False) - made) ** 2)
    trainable = [q.requires_grad for q in skills.vae.parameters()]
    start, rms, encoder_rms = invert(skills.vae, made, 1, False, steps=0)
    np.testing.assert_allclose(start, reconstruct(skills.vae, made, 1, False), atol=1e-6)
    np.testing.assert_allclose(rms, encoder_rms)
    fitted, _, _ = invert(skills.vae, made, 1, False, steps=300)
    assert np.mean((fitted - made) ** 2) < 0.01 * encoded, (np.mean((fitted - made) ** 2), encoded)
    on_demo, _, _ = invert(skills.vae, demo, 1, False, steps=50)
    assert np.mean((on_demo - demo) ** 2) <= np.mean((reconstruct(skills.vae, demo, 1, False) - demo) ** 2)
    assert [q.requires_grad for q in skills.vae.parameters()] == trainable  # the VAE is left as it was


def test_a_missing_vae_names_the_file(tmp_path, capsys):
    assert main(["--vae", str(tmp_path / "vae.pt"), "--tasks", "flip"]) == 2
    assert f"vae checkpoint {tmp_path / 'vae.pt'} does not exist" in capsys.readouterr().err


@pytest.mark.parametrize("args, message", [(["--tasks", "flip", "--demos", "7"], "flip has demonstrations 0..4"),
                                           (["--tasks", "bunn"], "unknown task 'bunn'")])
def test_a_task_or_demonstration_that_is_not_there_is_named(args, message, capsys):
    assert main(args) == 2
    assert message in capsys.readouterr().err


def test_a_negative_number_of_inversion_steps_is_refused(capsys):
    with pytest.raises(SystemExit):
        main(["--tasks", "flip", "--invert", "-5"])
    assert "--invert takes a number of steps >= 0, got -5" in capsys.readouterr().err


def test_vae_and_checkpoints_together_are_refused(capsys):
    with pytest.raises(SystemExit):
        main(["--vae", "a.pt", "--checkpoints", "dir"])
    assert "give one" in capsys.readouterr().err
