"""The simulated demonstrator and the demo dataset (dexjax.sim.demonstrator, dexjax.sim.demos)."""

import dataclasses
import json

import numpy as np
import pytest

from dexjax.data.containers import Demo, HandMotion, Trajectory, load, save
from dexjax.data.preprocess import mean_start_action, preprocess
from dexjax.retarget import retarget_batch
from dexjax.sim.cenv import CEnv
from dexjax.sim.demonstrator import (
    PHASES,
    DemonstratorConfig,
    demonstrate,
    make_plan,
    record_object_track,
)
from dexjax.sim.demos import (
    DemosConfig,
    check_demo,
    check_motion,
    load_demos,
    write_dataset,
)
from dexjax.spaces import FINGER_KEYPOINTS, FINGERS


@pytest.fixture(scope="module")
def robot_frame():
    """The robot's hand frame at q = 0 (what dexjax.sim.demos.make_demos passes)."""
    from dexjax.hand.kinematics import load_hand
    from dexjax.retarget import robot_reference

    return np.asarray(robot_reference(load_hand()).frame, float)


@pytest.fixture(scope="module")
def motion(robot_frame):
    """One demo as make_demos makes it: the human motion, retargeted, and the object's track
    from replaying that in the physics. Returns (motion without, motion with the track)."""
    from dexjax.retarget import retarget_batch

    cfg = DemonstratorConfig()
    raw = demonstrate(cfg, 4, robot_frame)
    traj = retarget_batch([raw])[0]
    return raw, record_object_track(raw, traj.actions, cfg, CEnv(cfg.env))


def test_demonstration_looks_like_a_recording(motion):
    raw, motion = motion
    assert raw.object_pose is None  # the human motion alone: the track comes from the physics
    np.testing.assert_array_equal(motion.keypoints, raw.keypoints)
    np.testing.assert_array_equal(motion.wrist_pos, raw.wrist_pos)
    assert motion.fps == 25.0
    t = motion.num_frames
    assert motion.keypoints.shape == (t, 21, 3) and motion.object_pose.shape == (t, 7)
    np.testing.assert_array_equal(motion.keypoints[:, 0], 0.0)
    np.testing.assert_allclose(np.linalg.norm(motion.wrist_quat, axis=1), 1, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(motion.object_pose[:, 3:], axis=1), 1, atol=1e-9)
    assert motion.meta["sim_lifted"] and not motion.meta["sim_nan"]
    # the cube starts where the plan said and ends near the place target (tag jitter ~1.5 mm)
    np.testing.assert_allclose(motion.object_pose[0, :3], motion.meta["cube_start"], atol=0.01)
    assert motion.meta["sim_place_error"] < 0.04
    assert sorted(set(motion.meta["phase"])) == list(range(len(PHASES)))


def test_seeds_are_reproducible_and_differ(robot_frame):
    cfg = DemonstratorConfig()
    a, b = demonstrate(cfg, 7, robot_frame), demonstrate(cfg, 7, robot_frame)
    np.testing.assert_array_equal(a.keypoints, b.keypoints)
    np.testing.assert_array_equal(a.wrist_quat, b.wrist_quat)
    c = demonstrate(cfg, 8, robot_frame)
    assert a.num_frames != c.num_frames or not np.allclose(a.wrist_pos, c.wrist_pos)


def test_keypoints_are_the_demonstrators_skeleton_exactly(robot_frame):
    """Without glove noise every finger bone of every frame has the length of the demo's
    skeleton and every base its place (closed form: the bones are unit directions times
    lengths); the skeleton is the generator's scaled by the hand's factor, each phalanx
    jittered by at most 2 bone_jitter; without tag jitter the wrist is the plan's palm."""
    from dexjax.data import generator

    cfg = DemonstratorConfig(keypoint_sigma=0.0, tag_pos_sigma=0.0)
    for seed in (0, 3):
        m = demonstrate(cfg, seed, robot_frame)
        plan = make_plan(cfg, np.random.default_rng(seed), CEnv(cfg.env))  # the demo's own
        assert len(plan.palm_pos) == m.num_frames
        for f, (base, bones) in enumerate(zip(plan.bases, plan.bones)):
            idx = list(FINGER_KEYPOINTS[FINGERS[f]])
            np.testing.assert_allclose(m.keypoints[:, idx[0]], np.tile(base, (m.num_frames, 1)),
                                       atol=1e-12)
            lengths = np.linalg.norm(np.diff(m.keypoints[:, idx], axis=1), axis=-1)
            np.testing.assert_allclose(lengths, np.tile(bones, (m.num_frames, 1)), rtol=1e-9)
        scale = m.meta["hand_scale"]
        assert cfg.hand_scale[0] <= scale <= cfg.hand_scale[1]
        np.testing.assert_allclose(plan.bases, generator.BASES * scale, rtol=1e-12)
        rel = plan.bones / (generator.BONES * scale) - 1.0
        assert np.all(np.abs(rel) <= 2 * cfg.bone_jitter + 1e-12)
        np.testing.assert_allclose(m.wrist_pos, plan.palm_pos, atol=1e-12)


def test_plan_timing_follows_the_speed_factor():
    cfg = DemonstratorConfig(pause_prob=0.0, tremor_pos=0.0, tremor_rot=0.0, tremor_joint=0.0,
                             insert_jitter=(0.0, 0.0, 0.0), start_jitter=(0.0, 0.0, 0.0))
    env = CEnv(cfg.env)
    nominal = sum(cfg.durations)
    for seed in range(5):
        plan = make_plan(cfg, np.random.default_rng(seed), env)
        dur = len(plan.palm_pos) / cfg.fps
        lo = nominal * (1 - cfg.phase_jitter) / plan.speed
        hi = nominal * (1 + cfg.phase_jitter) / plan.speed
        assert lo - 0.1 <= dur <= hi + 0.1
        assert np.all(np.diff(plan.phase) >= 0)
        assert len(plan.angles) == len(plan.phase) == len(plan.palm_pos)
        np.testing.assert_allclose(plan.palm_pos[0] - plan.cube_pos,
                                   np.asarray(cfg.insert_offset)
                                   + [0, cfg.pre_insert_dy, 0]
                                   + np.asarray(cfg.start_offset), atol=1e-6)


def _motion(t=60, fps=25.0, name="demo_x", **over):
    rng = np.random.default_rng(0)
    kw = dict(keypoints=rng.normal(size=(t, 21, 3)) * 0.05, wrist_pos=np.zeros((t, 3)),
              wrist_quat=np.tile([1.0, 0, 0, 0], (t, 1)), fps=fps,
              object_pose=np.tile([0, 0, 0.05, 1.0, 0, 0, 0], (t, 1)), meta={"name": name})
    kw.update(over)
    return HandMotion(**kw)


def test_bad_motions_get_errors_naming_demo_and_field():
    check_motion(_motion(), 25.0, 30)
    with pytest.raises(ValueError, match=r"demo 'demo_x': fps is 30.0; expected 25"):
        check_motion(_motion(fps=30.0), 25.0, 30)
    with pytest.raises(ValueError, match=r"demo 'demo_x': keypoints has 10 frames.*too short"):
        check_motion(_motion(t=10), 25.0, 30)
    bad = np.tile([0, 0, 0.05, 1.0, 0, 0, 0], (60, 1))
    bad[7, 1] = np.nan
    with pytest.raises(ValueError, match=r"demo 'demo_x': object_pose has NaN.*\[7\]"):
        check_motion(_motion(object_pose=bad), 25.0, 30)
    wp = np.zeros((60, 3))
    wp[3] = np.inf
    with pytest.raises(ValueError, match=r"demo 'demo_x': wrist_pos has NaN"):
        check_motion(_motion(wrist_pos=wp), 25.0, 30)
    kp = np.zeros((60, 21, 3))
    kp[:20] = np.nan
    with pytest.raises(ValueError, match=r"demo 'demo_x': keypoints has 20 of 60 frames with NaN"):
        check_motion(_motion(keypoints=kp), 25.0, 30)
    with pytest.raises(ValueError, match=r"demo 'demo_x': object_pose is missing"):
        check_motion(_motion(object_pose=None), 25.0, 30)
    with pytest.raises(ValueError, match=r"HandMotion\(demo_x\): mismatched lengths.*object_pose"):
        _motion(object_pose=np.tile([0, 0, 0.05, 1.0, 0, 0, 0], (50, 1)))


def _demo(t=40, fps=30.0, name="demo_y", **over):
    a = np.tile(np.r_[np.zeros(16), 0, 0, 0.2, 1, 0, 0, 0, 1, 0], (t, 1))
    kw = dict(actions=a, robot_state=a.copy(), object_pose=np.tile([0, 0, 0.05, 1.0, 0, 0, 0],
                                                                   (t, 1)),
              fps=fps, meta={"name": name})
    kw.update(over)
    return Demo(**kw)


def test_bad_demos_get_errors_naming_demo_and_field(tmp_path):
    check_demo(_demo())
    with pytest.raises(ValueError, match=r"demo 'demo_y': fps is 25.0; expected 30"):
        check_demo(_demo(fps=25.0))
    with pytest.raises(ValueError, match=r"demo 'demo_y': actions has 1 frames.*too short"):
        check_demo(_demo(t=1))
    rs = _demo().robot_state.copy()
    rs[5, 3] = np.nan
    with pytest.raises(ValueError, match=r"demo 'demo_y': robot_state has NaN.*\[5\]"):
        check_demo(_demo(robot_state=rs))
    with pytest.raises(ValueError, match=r"Demo\(demo_y\): mismatched lengths.*robot_state"):
        _demo(robot_state=rs[:30])
    # a corrupted file in a dataset is reported with its name and field when loading
    save(tmp_path / "demo_y.npz", _demo(robot_state=rs))
    index = {"fps": 30.0, "demos": [{"name": "demo_y", "file": "demo_y.npz", "passed": True}]}
    (tmp_path / "index.json").write_text(json.dumps(index))
    with pytest.raises(ValueError, match=r"demo 'demo_y': robot_state has NaN"):
        load_demos(tmp_path)
    with pytest.raises(ValueError, match="no index.json"):
        load_demos(tmp_path / "nothing")


def test_a_crash_while_writing_leaves_no_index(tmp_path, monkeypatch):
    """index.json goes last (and an old one first): a crash mid-way through the demo files leaves
    no index.json, so the folder counts as not made, and no half-written demo file."""
    files = {f"demo_{i}.npz": _demo(name=f"demo_{i}") for i in range(3)}
    index = {"fps": 30.0, "demos": [{"name": f"demo_{i}", "file": f"demo_{i}.npz",
                                     "passed": True} for i in range(3)]}
    write_dataset(tmp_path, files, index)
    assert len(load_demos(tmp_path)[0]) == 3
    savez, calls = np.savez, []

    def savez_crashing_on_the_second(fh, **arrays):
        calls.append(1)
        if len(calls) == 2:
            fh.write(b"PK\x03\x04 half a zip")
            raise OSError("simulated crash: disk full")
        savez(fh, **arrays)

    monkeypatch.setattr(np, "savez", savez_crashing_on_the_second)
    with pytest.raises(OSError, match="disk full"):
        write_dataset(tmp_path, files, index)
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"demo_{i}.npz" for i in range(3)]
    assert load(tmp_path / "demo_1.npz", expect=Demo).meta["name"] == "demo_1"  # the old one
    with pytest.raises(ValueError, match="no index.json"):
        load_demos(tmp_path)
    monkeypatch.undo()
    write_dataset(tmp_path, files, index)
    demos, _ = load_demos(tmp_path)
    assert [d.meta["name"] for d in demos] == ["demo_0", "demo_1", "demo_2"]


def test_preprocess_undoes_a_known_time_warp():
    """Two demos that are time-warped copies of one motion come out of DTW on one time base and
    nearly equal (the reference: the known common motion)."""
    cfg = DemosConfig(filter_window=1)

    def motion(u):  # u in [0, 1]: a smooth 25-D action path
        a = np.zeros((len(u), 25))
        a[:, 5] = 1.5 * np.sin(np.pi * u) ** 2
        a[:, 16:19] = np.stack([0.1 * u, 0.05 * np.sin(2 * np.pi * u), 0.2 + 0.1 * u], 1)
        a[:, 19:25] = [1, 0, 0, 0, 1, 0]
        return a

    u_fast = np.linspace(0, 1, 100) ** 1.3  # 4 s at 25 fps, uneven speed
    u_slow = np.linspace(0, 1, 150)  # 6 s
    trajs = [Trajectory(motion(u), 25.0, meta={"name": n}) for u, n in ((u_fast, "a"),
                                                                       (u_slow, "b"))]
    objs = [np.tile([0, 0, 0.05, 1.0, 0, 0, 0], (t.num_frames, 1)) for t in trajs]
    acts, obj, filtered, al = preprocess(trajs, objs, cfg.preprocessing)
    assert len(acts[0]) == len(acts[1]) == len(obj[0]) == len(obj[1])
    assert abs(len(filtered[0]) - 120) <= 1 and abs(len(filtered[1]) - 180) <= 1  # 25 -> 30 fps
    assert np.abs(acts[0][:, 5] - acts[1][:, 5]).max() < 0.1
    with pytest.raises(ValueError, match=r"demo 'a': object_pose has 99 frames and actions 100"):
        preprocess(trajs, [objs[0][:99], objs[1]], cfg.preprocessing)


def test_mean_start_action_is_a_rotation():
    a = np.zeros((2, 25))
    a[0, 19:25] = [1, 0, 0, 0, 1, 0]
    a[1, 19:25] = [0, 1, 0, -1, 0, 0]
    m = mean_start_action(a)
    assert abs(np.linalg.norm(m[19:22]) - 1) < 1e-12 and abs(m[19:22] @ m[22:25]) < 1e-12


def test_config_validation():
    for bad in (dict(num=0), dict(filter_window=4), dict(fps=25.0), dict(validate_tol=0.0),
                dict(min_frames=1)):
        with pytest.raises(ValueError, match="DemosConfig"):
            DemosConfig(**bad)
    with pytest.raises(ValueError, match="DemonstratorConfig.fps"):
        DemonstratorConfig(fps=0.0)
    with pytest.raises(ValueError, match="DemonstratorConfig.durations"):
        DemonstratorConfig(durations=DemonstratorConfig().durations[:-1])
    with pytest.raises(dataclasses.FrozenInstanceError):
        DemosConfig().num = 3


@pytest.mark.slow
def test_make_demos_small_dataset(tmp_path):
    """End to end: demonstrator -> retarget -> preprocessing -> validation -> files; failures
    (forced by a tight tolerance) are reported and excluded. The tight tolerance lies between
    the smallest and the largest replay error of the same demos (a first run at the default
    tolerance; the pipeline is deterministic), so some demos pass and some fail."""
    from dexjax.sim.demos import make_demos, task_config

    quiet = lambda *_: None
    first = make_demos(DemosConfig(num=3), tmp_path / "default", retarget_batch, log=quiet)
    errs = sorted(r["replay_error"] for r in first["demos"] if r["lifted"] and not r["nan"])
    assert len(errs) >= 2 and errs[0] < errs[-1], first["demos"]
    tol = 0.5 * (errs[0] + errs[-1])
    tmp_path = tmp_path / "tight"
    idx = make_demos(DemosConfig(num=3, validate_tol=tol), tmp_path, retarget_batch, log=quiet)
    assert 1 <= idx["num_passed"] < 3
    assert [r["passed"] for r in idx["demos"]] == [
        r["lifted"] and not r["nan"] and r["replay_error"] < tol for r in first["demos"]
    ]
    demos, index = load_demos(tmp_path)
    assert len(demos) == index["num_passed"] == len(index["passed"])
    assert len(index["failed"]) == 3 - index["num_passed"]
    assert all(f["reason"] for f in index["failed"])
    passed = [r for r in idx["demos"] if r["passed"]]
    if passed:
        goal = np.mean([r["recorded_final_pos"] for r in passed], axis=0)
        np.testing.assert_allclose(index["goal"], goal)
        np.testing.assert_allclose(task_config(index).goal_pos, goal)
    all_demos, _ = load_demos(tmp_path, include_failed=True)
    assert len(all_demos) == 3
