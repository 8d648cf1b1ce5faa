"""Play dataset: the synthetic generator (shapes, limits, smoothness, coverage, seeds) and MCAP import."""
import numpy as np
import pytest

from dcubed_ros.config import profile
from dcubed_ros.hand import JOINT_NAMES, LOWER, UPPER, fingertip_positions
from dcubed_ros.skills.mcap_import import McapImportError, import_mcap, write_joint_state_log
from dcubed_ros.skills.play_data import PINCH, PlayData, generate, integrate_joints, is_brisk, pinch_gap
from dcubed_ros.skills.settings import shipped_play_path, skills_profile
from dcubed_ros.skills.train import load_play_data

DELTA = profile("quick")["action"]["joint_delta_rad"]


@pytest.fixture(scope="module")
def full():
    return generate()  # the generator's training dataset: 50K steps, seed 0 (~1 s)


def test_the_shipped_play_data_is_what_the_generator_makes(full):
    """Training reads the shipped file (skills.yaml `data.file`), and the checkpoints record its hash. On
    another CPU the generator's floats can differ in their last bits (numpy picks SIMD kernels at run time:
    an AVX-512 machine made another hash than this one), so the regenerated data is compared with a tolerance:
    1e-5 action units is ~100 times float32 rounding amplified by 1 / joint_delta (38), and any real change
    of the motion (another target, speed or seed) moves actions by more than 1e-2."""
    cfg = skills_profile("quick")
    shipped = load_play_data(cfg)
    assert shipped_play_path(cfg).stat().st_size < 5e6
    assert shipped.info["source"] == "synthetic" and shipped.info["seed"] == cfg["data"]["seed"] == 0
    assert shipped.n_steps == cfg["data"]["steps"] and shipped.n_episodes == 50
    np.testing.assert_array_equal(shipped.starts, full.starts)
    np.testing.assert_allclose(shipped.actions, full.actions, rtol=0, atol=1e-5)
    np.testing.assert_allclose(shipped.q0, full.q0, rtol=0, atol=1e-9)


def test_the_shipped_command_play_is_what_the_generator_makes_and_what_the_command_ldm_learned():
    """D-Cubed's second prior (optim.dcubed.second_ldm) is an LDM trained on the shipped command play (its
    COMMANDS.md command); the file is what the generator makes with those settings, to the same tolerance as
    the play data's, and the checkpoint records the file's data."""
    from dcubed_ros.optim.planning import optimiser_settings
    from dcubed_ros.skills import checkpoint as ckpt
    from dcubed_ros.skills.pretrained import shipped_dir
    from dcubed_ros.skills.settings import DATA_ROOT

    shipped = PlayData.load(DATA_ROOT / "play" / "play_command.npz")
    made = generate(150000, seed=0, brisk_fraction=0.4, brisk_style="command")
    np.testing.assert_array_equal(shipped.starts, made.starts)
    np.testing.assert_allclose(shipped.actions, made.actions, rtol=0, atol=1e-5)
    np.testing.assert_allclose(shipped.q0, made.q0, rtol=0, atol=1e-9)
    name = optimiser_settings("dcubed", "quick")["second_ldm"]
    learned = ckpt.load(shipped_dir("quick") / name, "ldm", profile="quick")
    assert learned["dataset"]["hash"] == shipped.hash() and learned["dataset"]["steps"] == 150000


def test_shapes_and_action_bounds(full):
    assert full.actions.shape == (50000, 22) and full.actions.dtype == np.float32
    assert full.n_episodes == 50 and full.starts[-1] == 50000 and full.q0.shape == (50, 16)
    assert np.all(np.abs(full.actions) <= 1.0)
    # human-like timing: peak speeds stay below the contract's limit, and speed changes are gradual
    assert np.abs(full.actions).max() < 0.9
    jerk = np.abs(np.diff(full.actions, axis=0))
    assert np.percentile(jerk, 99.9) < 0.1


def test_joint_limits_respected_without_clipping(full):
    for e in range(full.n_episodes):
        q = full.joints(e)
        assert np.all(q >= LOWER - 1e-9) and np.all(q <= UPPER + 1e-9)
        # the actions themselves keep the hand inside the limits: integrating without clipping agrees
        free = full.q0[e] + DELTA * np.concatenate([np.zeros((1, 16)), np.cumsum(full.episode(e)[:, :16], 0)])
        assert np.abs(free - q).max() < 1e-4


def test_covers_the_workspace(full):
    q = np.concatenate([full.joints(e) for e in range(full.n_episodes)])
    coverage = (q.max(0) - q.min(0)) / (UPPER - LOWER)
    assert coverage.min() > 0.4, dict(zip(JOINT_NAMES, coverage.round(2)))
    assert coverage.mean() > 0.65
    # every finger and the wrist move, and the hand rests sometimes
    assert np.all(full.actions.std(0) > 0.04)
    assert 0.01 < np.mean(np.abs(full.actions[:, :16]).max(1) < 1e-3) < 0.3
    # pinches happen: thumb tip meets each fingertip somewhere
    tips = fingertip_positions(q[::5])
    for f in range(3):
        assert np.linalg.norm(tips[:, f] - tips[:, 3], axis=-1).min() < 0.015


def test_pinch_poses_touch():
    for f in PINCH:
        assert pinch_gap(f) < 0.01


def test_reproducible_from_seed():
    a, b, c = generate(3000, seed=5), generate(3000, seed=5), generate(3000, seed=6)
    assert a.hash() == b.hash() and a.hash() != c.hash()
    longer = generate(4000, seed=5)
    np.testing.assert_array_equal(longer.actions[:3000], a.actions)  # episode e depends only on (seed, e)


def test_brisk_play_moves_faster_and_further_and_is_spread_through_the_dataset():
    """Brisk episodes move the fingers and the wrist at up to the action limit, often in steady pushes, and the
    wrist further than calm ones; the share is spread evenly, so the held-out last episodes have both kinds;
    the calm episodes of a mixed dataset are those of a calm one."""
    assert [is_brisk(e, 0.4) for e in range(10)] == [False, False, True, False, True] * 2
    assert sum(is_brisk(e, 0.4) for e in range(60)) == 24 and not any(is_brisk(e, 0.0) for e in range(60))
    assert any(is_brisk(e, 0.4) for e in range(55, 60)) and not all(is_brisk(e, 0.4) for e in range(55, 60))
    calm, mixed = generate(6000, seed=7), generate(6000, seed=7, brisk_fraction=0.5)
    assert mixed.info["brisk_fraction"] == 0.5 and "brisk_fraction" not in calm.info
    brisk = [e for e in range(6) if is_brisk(e, 0.5)]
    for e in set(range(6)) - set(brisk):
        np.testing.assert_array_equal(calm.episode(e), mixed.episode(e))
    b = np.concatenate([mixed.episode(e) for e in brisk])
    a = np.concatenate([calm.episode(e) for e in brisk])
    assert np.all(np.abs(b) <= 1.0)
    assert np.abs(b[:, :16]).max() > 0.88 > 0.85 > np.abs(a[:, :16]).max()     # fingers faster than calm (0.8)
    assert np.percentile(np.abs(b[:, :16]), 99) > np.percentile(np.abs(a[:, :16]), 99) + 0.05
    assert np.abs(b[:, 16:]).max() > 0.85 > 0.5 > np.abs(a[:, 16:]).max()      # the wrist too
    for e in brisk:
        travel = lambda x: np.abs(np.cumsum(x[:, 16:19], 0)).max()
        assert travel(mixed.episode(e)) > 1.5 * travel(calm.episode(e))
        speed = np.linalg.norm(mixed.episode(e)[:, 16:19], axis=1)    # steady pushes: constant speed for a while
        assert ((np.abs(np.diff(speed)) < 1e-4) & (speed[1:] > 0.2)).sum() > 50
        q = mixed.joints(e)                                             # and the joints stay inside their limits
        assert np.all(q >= LOWER - 1e-9) and np.all(q <= UPPER + 1e-9)


def test_reaching_play_moves_the_wrist_as_brisk_and_the_fingers_as_calm():
    """`brisk_style: reach` episodes take the brisk wrist (speed up to the limit, the wide box) and keep the
    calm finger speed; an unknown style is refused by name."""
    calm = generate(6000, seed=7)
    reach = generate(6000, seed=7, brisk_fraction=0.5, brisk_style="reach")
    assert reach.info["brisk_style"] == "reach"
    active = [e for e in range(6) if is_brisk(e, 0.5)]
    r = np.concatenate([reach.episode(e) for e in active])
    c = np.concatenate([calm.episode(e) for e in active])
    assert np.abs(r[:, :16]).max() < 0.85                                        # fingers at the calm 0.8
    assert np.abs(r[:, 16:]).max() > 0.85 > 0.5 > np.abs(c[:, 16:]).max()        # the wrist at up to the limit
    with pytest.raises(ValueError, match="brisk_style 'fast'"):
        generate(100, brisk_fraction=0.5, brisk_style="fast")


def test_command_play_holds_controls_at_steady_values_and_stops_at_the_limits():
    """`brisk_style: command` episodes hold each control at one value for a while (often the full action limit),
    close the whole hand with the thumb, keep the joints inside their limits and the wrist inside its box; the
    calm episodes of the dataset are those of a calm one."""
    calm = generate(6000, seed=7)
    cmd = generate(6000, seed=7, brisk_fraction=0.5, brisk_style="command")
    assert cmd.info["brisk_style"] == "command"
    active = [e for e in range(6) if is_brisk(e, 0.5)]
    for e in set(range(6)) - set(active):
        np.testing.assert_array_equal(calm.episode(e), cmd.episode(e))
    for e in active:
        a = cmd.episode(e)
        assert np.all(np.abs(a) <= 1.0)
        held = (np.abs(np.diff(a, axis=0)).max(1) == 0) & (np.abs(a[1:]).max(1) > 0.2)  # a steady command, moving
        assert held.mean() > 0.3
        assert (np.abs(a) == 1.0).any(axis=0)[16:].sum() >= 4     # the wrist at the full limit on most axes
        q = cmd.joints(e)
        assert np.all(q >= LOWER - 1e-9) and np.all(q <= UPPER + 1e-9)
        travel = np.abs(np.cumsum(a[:, 16:19], 0)).max()
        assert travel <= 0.25 / profile("quick")["action"]["base_translation"] + 1e-3   # float32 sums
    hand = np.concatenate([cmd.episode(e) for e in active])[:, [1, 2, 3, 5, 6, 7, 9, 10, 11, 12, 13, 14, 15]]
    assert (hand > 0.2).all(1).sum() > 10 and (hand < -0.2).all(1).sum() > 10   # the whole hand closes and opens


def test_windows_stay_inside_episodes_and_split():
    d = generate(2500, seed=1, episode_steps=1000)
    assert list(d.starts) == [0, 1000, 2000, 2500]
    w = d.window_starts(150)
    assert len(w) == (1000 - 149) * 2 + (500 - 149)
    ends = w + 150
    ep = np.searchsorted(d.starts, w, side="right")
    assert np.all(ends <= d.starts[ep])
    train, held = d.split(0.1)
    assert train.n_episodes == 2 and held.n_episodes == 1 and held.n_steps == 500
    np.testing.assert_array_equal(held.actions, d.actions[2000:])


def test_save_load_roundtrip(tmp_path):
    d = generate(1200, seed=2, episode_steps=600)
    p = d.save(tmp_path / "play.npz")
    e = PlayData.load(p)
    assert e.hash() == d.hash() and e.info["seed"] == 2
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="bad.npz"):
        PlayData.load(tmp_path / "bad.npz")


# ---------------------------------------------------------------------------------------------- MCAP
def test_mcap_round_trip_exact(tmp_path):
    """Joint states logged on the env-step grid import back to the very same actions."""
    d = generate(400, seed=3, episode_steps=400)
    q = d.joints(0)
    path = write_joint_state_log(tmp_path / "hand.mcap", 1700000000.0 + 0.05 * np.arange(len(q)), q)
    imp = import_mcap(path, step_duration_s=0.05)
    assert imp.n_episodes == 1 and imp.n_steps == 400
    np.testing.assert_allclose(imp.actions[:, :16], d.actions[:, :16], atol=1e-5)
    assert np.all(imp.actions[:, 16:] == 0)
    np.testing.assert_allclose(imp.joints(0), q, atol=1e-6)


def test_mcap_round_trip_resampled(tmp_path):
    """A 100 Hz log with jittered stamps, joints in shuffled name order, other topics beside it, and a
    pause: resampled to 20 Hz env steps, split at the pause; the rig then follows the recording."""
    rng = np.random.default_rng(0)
    n = 900
    moving = 0.01 * np.arange(n) + rng.uniform(-0.002, 0.002, n)    # stamps of a 100 Hz driver, jittered
    t = 50.0 + moving + 2.0 * (np.arange(n) >= 600)                 # a 2 s pause -> a second episode
    mid, amp = (LOWER + UPPER) / 2, 0.15 * (UPPER - LOWER)
    # <= 0.46 rad/s: within the contract's 0.0264 rad per 0.05 s step
    q = mid + amp * np.sin(1.05 * moving[:, None] + np.arange(16)[None] * 0.4)
    path = write_joint_state_log(tmp_path / "teleop.mcap", t, q,
                                 extra_topics={"/dcubed/other": (t[::10], q[::10])})
    imp = import_mcap(path, step_duration_s=0.05)
    assert imp.n_episodes == 2
    assert imp.info["saturated_fraction"] == 0.0 and imp.info["messages"] == n
    for e, (lo, hi) in enumerate([(0, 600), (600, n)]):
        qj = imp.joints(e)
        grid = t[lo] + 0.05 * np.arange(len(qj))
        assert grid[-1] <= t[hi - 1] + 1e-9
        ref = np.stack([np.interp(grid, t[lo:hi], q[lo:hi, j]) for j in range(16)], 1)
        np.testing.assert_allclose(qj, ref, atol=1e-4)


def test_mcap_left_hand_and_motor_convention(tmp_path):
    q = np.tile(np.linspace(0, 0.5, 40)[:, None], (1, 16))
    path = write_joint_state_log(tmp_path / "left.mcap", 0.05 * np.arange(40) + 1, q + np.pi, side="left")
    imp = import_mcap(path, side="left", convention="motor", step_duration_s=0.05)
    np.testing.assert_allclose(imp.joints(0)[-1], q[-1], atol=1e-6)
    with pytest.raises(McapImportError, match="lacks joints"):
        import_mcap(path, side="right")


def test_mcap_errors_name_the_file(tmp_path):
    q = np.zeros((50, 16))
    t = 1.0 + 0.05 * np.arange(50)
    other = write_joint_state_log(tmp_path / "other_topic.mcap", t, q, topic="/some/other_topic")
    with pytest.raises(McapImportError, match=r"other_topic\.mcap.*no /leap_hand/joint_states.*/some/other_topic"):
        import_mcap(other)
    good = write_joint_state_log(tmp_path / "good.mcap", t, q)
    data = good.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(McapImportError, match=r"cut\.mcap.*truncated or corrupt"):
        import_mcap(cut)
    with pytest.raises(McapImportError, match="does not exist"):
        import_mcap(tmp_path / "missing.mcap")


def test_integrate_joints_clips_like_the_rig():
    q = integrate_joints(np.ones((200, 16)), np.zeros(16), DELTA)
    np.testing.assert_allclose(q[-1], UPPER)
