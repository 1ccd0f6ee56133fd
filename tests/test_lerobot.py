"""LeRobotDataset v3.0 out and in (dexjax.lerobot, `dexjax export / import lerobot`).

The demos are real physics: the scripted grasp replayed in C MuJoCo (states and object track
measured before each action), written as a `dexjax demos make` folder. The export is read back
with pyarrow (CI) and with LeRobot's own loader where lerobot is installed."""

import json

import numpy as np
import pytest

from dexjax import schema as S
from dexjax.cli import main
from dexjax.configs import to_dict
from dexjax.data.containers import Demo
from dexjax.lerobot.export import demo_episodes, write_lerobot
from dexjax.lerobot.layout import TASK
from dexjax.lerobot.load import import_lerobot
from dexjax.sim.demos import load_demos, write_dataset

pa = pytest.importorskip("pyarrow", reason="pyarrow is in the test extra: pip install -e .[test]")
pq = pytest.importorskip("pyarrow.parquet")

CUBES = ((0.0, 0.0), (0.01, -0.01))


@pytest.fixture(scope="module")
def demos_dir(tmp_path_factory):
    """A demos folder of three demos all marked passed: two scripted grasps (the cube lifted and
    held) and the first 40 actions of one (the cube never lifted, which import's validation must
    catch)."""
    from dexjax.sim import scripted
    from dexjax.sim.cenv import CEnv
    from dexjax.sim.task import EnvConfig

    env = CEnv(EnvConfig())
    out = tmp_path_factory.mktemp("demos")
    files, records = {}, []
    cubes = [np.array([x, y, 0.05]) for x, y in CUBES]
    grasps = [(np.asarray(scripted.scripted_grasp(c)), c) for c in cubes]
    for i, (actions, cube) in enumerate([*grasps, (grasps[0][0][:40], cubes[0])]):
        robot, obj, _ = env.replay(actions, cube_pos=cube, start=actions[0])
        name = f"demo_{i:03d}"
        files[f"{name}.npz"] = Demo(actions, robot, obj, 30.0, meta={"name": name})
        records.append({"name": name, "file": f"{name}.npz", "passed": True, "success": i < 2,
                        "final_dist_goal": 0.01 * (i + 1)})
    write_dataset(out, files, {"fps": 30.0, "task": to_dict(EnvConfig()), "demos": records})
    return out


@pytest.fixture(scope="module")
def exported(demos_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("lerobot") / "ds"
    assert main(["export", "lerobot", "--demos", str(demos_dir), "--out", str(out),
                 "--no-video"]) == 0
    return out


def test_the_export_is_a_v3_dataset_read_back_with_pyarrow(demos_dir, exported):
    demos, _ = load_demos(demos_dir)
    lengths = [d.num_frames for d in demos]
    info = json.loads((exported / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 30
    assert info["total_episodes"] == 3 and info["total_frames"] == sum(lengths)
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["chunks_size"] == 1000 and info["video_path"] is None
    feats = info["features"]
    assert feats["action"]["shape"] == [25] and feats["observation.object_pose"]["shape"] == [7]
    names = feats["observation.state"]["names"]
    assert names[0] == "thumb_cmc_rad" and names[16:19] == ["wrist_x_m", "wrist_y_m", "wrist_z_m"]
    assert names[19] == "wrist_rot6d_r00" and feats["action"]["names"] == names

    data = pq.read_table(exported / "data" / "chunk-000" / "file-000.parquet")
    assert data.schema.field("action").type == pa.list_(pa.float32(), 25)
    ep = np.asarray(data.column("episode_index"))
    frame = np.asarray(data.column("frame_index"))
    np.testing.assert_array_equal(np.asarray(data.column("index")), np.arange(sum(lengths)))
    np.testing.assert_array_equal(np.bincount(ep), lengths)
    np.testing.assert_allclose(np.asarray(data.column("timestamp")), frame / 30.0, atol=1e-6)
    action = np.asarray(data.column("action").combine_chunks().flatten()).reshape(-1, 25)
    state = np.asarray(data.column("observation.state").combine_chunks().flatten())
    episodes = pq.read_table(exported / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    starts = np.asarray(episodes.column("dataset_from_index"))
    ends = np.asarray(episodes.column("dataset_to_index"))
    np.testing.assert_array_equal(ends - starts, lengths)
    np.testing.assert_array_equal(starts, np.concatenate([[0], np.cumsum(lengths)[:-1]]))
    assert episodes.column("dexjax/name").to_pylist() == [d.meta["name"] for d in demos]
    for d, lo, hi in zip(demos, starts, ends):
        np.testing.assert_array_equal(action[lo], np.float32(d.actions[0]))
        np.testing.assert_array_equal(action[hi - 1], np.float32(d.actions[-1]))
        np.testing.assert_array_equal(frame[lo:hi], np.arange(hi - lo))
    np.testing.assert_array_equal(state.reshape(-1, 25),
                                  np.float32(np.concatenate([d.robot_state for d in demos])))
    tasks = pq.read_table(exported / "meta" / "tasks.parquet")
    assert tasks.column("__index_level_0__").to_pylist() == [TASK]
    assert tasks.column("task_index").to_pylist() == [0]
    stats = json.loads((exported / "meta" / "stats.json").read_text())
    all_actions = np.float32(np.concatenate([d.actions for d in demos])).astype(float)
    np.testing.assert_allclose(stats["action"]["mean"], all_actions.mean(0), rtol=1e-9)
    np.testing.assert_allclose(stats["action"]["std"], all_actions.std(0), rtol=1e-9)
    assert stats["action"]["count"] == [sum(lengths)]
    assert stats["observation.object_pose"]["min"] == pytest.approx(
        np.float32(np.concatenate([d.object_pose for d in demos])).min(0).tolist())


def test_export_import_round_trip_gives_the_same_demos(demos_dir, exported, tmp_path, capsys):
    assert main(["import", "lerobot", str(exported), "--out", str(tmp_path / "back")]) == 0
    ours, _ = load_demos(demos_dir)
    back, index = load_demos(tmp_path / "back", include_failed=True)
    assert [d.meta["name"] for d in back] == [d.meta["name"] for d in ours]
    for a, b in zip(ours, back):
        assert b.fps == a.fps == 30.0
        for field in ("actions", "robot_state", "object_pose"):  # float32, LeRobot's convention
            np.testing.assert_array_equal(getattr(b, field), np.float32(getattr(a, field)))
    # the same validation as `dexjax demos make`: the truncated demo never lifts the cube
    assert index["passed"] == ["demo_000", "demo_001"]
    assert index["failed"] == [{"name": "demo_002", "reason": "cube not lifted"}]
    np.testing.assert_allclose(index["goal"],
                               np.mean([np.float32(d.object_pose[-1, :3]) for d in ours[:2]], 0))
    assert index["source"]["preprocessed"] is False
    assert "2/3 passed validation" in capsys.readouterr().out


def write_info(root, change):
    info = json.loads((root / "meta" / "info.json").read_text())
    change(info["features"])
    (root / "meta" / "info.json").write_text(json.dumps(info))


@pytest.mark.parametrize("change, message", [
    (lambda f: f.pop("observation.object_pose"),
     "feature 'observation.object_pose' is missing; expected float \\[7\\]"),
    (lambda f: f["action"].update(shape=[24]), "feature 'action' has shape \\[24\\]; expected \\[25\\]"),
    (lambda f: f["observation.state"]["names"].__setitem__(16, "wrist_x_mm"),
     "feature 'observation.state' entry 16 is named 'wrist_x_mm'; expected 'wrist_x_m'"),
])
def test_another_layout_is_refused_naming_the_feature(exported, tmp_path, change, message):
    import shutil

    root = tmp_path / "other"
    shutil.copytree(exported, root)
    write_info(root, change)
    with pytest.raises(ValueError, match=message):
        import_lerobot(root, tmp_path / "out", log=lambda s: None)
    assert not (tmp_path / "out" / "index.json").exists()


def test_another_rate_needs_preprocess(exported, tmp_path, capsys):
    import shutil

    root = tmp_path / "rate"
    shutil.copytree(exported, root)
    info = json.loads((root / "meta" / "info.json").read_text())
    (root / "meta" / "info.json").write_text(json.dumps({**info, "fps": 25}))
    assert main(["import", "lerobot", str(root), "--out", str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err
    assert "fps is 25; expected the control rate 30" in err and "--preprocess" in err


def test_lerobots_own_loader_reads_our_export(demos_dir, tmp_path):
    """LeRobot's LeRobotDataset(repo_id, root=DIR) reads the export (with its video where a
    renderer runs here): frames, episode boundaries, fps, first and last action of each
    episode."""
    pytest.importorskip("lerobot", reason="lerobot is not installed (pip install 'lerobot==0.4.*'"
                        " in a separate environment, with dexjax[test]; it pulls in torch)")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from dexjax.analysis.video import VideoConfig, video_unavailable

    video = VideoConfig(width=96, height=64) if video_unavailable() is None else None
    episodes, fps, env_cfg = demo_episodes(demos_dir)
    write_lerobot(tmp_path / "ds", episodes, fps, env_cfg, video, log=lambda s: None)
    # pyav: torchcodec, the default, needs the FFmpeg shared libraries of the system
    ds = LeRobotDataset("dexjax/test", root=tmp_path / "ds", video_backend="pyav")
    demos, _ = load_demos(demos_dir)
    assert ds.fps == 30 and ds.num_episodes == len(demos)
    assert ds.num_frames == sum(d.num_frames for d in demos)
    lo = 0
    for i, d in enumerate(demos):
        ep = ds.meta.episodes[i]
        assert (ep["dataset_from_index"], ep["dataset_to_index"]) == (lo, lo + d.num_frames)
        first, last = ds[lo], ds[lo + d.num_frames - 1]
        assert int(first["episode_index"]) == int(last["episode_index"]) == i
        assert int(first["frame_index"]) == 0 and int(last["frame_index"]) == d.num_frames - 1
        np.testing.assert_array_equal(first["action"].numpy(), np.float32(d.actions[0]))
        np.testing.assert_array_equal(last["action"].numpy(), np.float32(d.actions[-1]))
        assert first["task"] == TASK
        if video is not None:
            assert tuple(last["observation.images.front"].shape) == (3, 64, 96)
        lo += d.num_frames


def test_kept_evaluation_episodes_export_with_their_replayed_states(tmp_path):
    """`--rollouts`: an evaluation's kept episodes (actions only) are replayed for their states;
    here against CEnv.replay of the same actions."""
    from dexjax.evaluate.backends import save_rollout
    from dexjax.results import ResultsDir
    from dexjax.sim import scripted
    from dexjax.sim.cenv import CEnv
    from dexjax.sim.task import EnvConfig

    cube = np.array([0.005, 0.0, 0.05])
    actions = np.asarray(scripted.scripted_grasp(cube))[:30]
    run = ResultsDir(tmp_path / "eval")
    run.write_config({"env": to_dict(EnvConfig(noise_scale=1.0))}, study="evaluate")
    save_rollout(run.path / "rollouts" / "latent_ep0.npz", actions, cube, actions[0], 7,
                 {S.SUCCESS: False, S.FINAL_DIST: 0.1}, "latent", 1.0, 0)
    assert main(["export", "lerobot", "--rollouts", str(tmp_path / "eval"), "--out",
                 str(tmp_path / "ds"), "--no-video"]) == 0
    data = pq.read_table(tmp_path / "ds" / "data" / "chunk-000" / "file-000.parquet")
    state = np.asarray(data.column("observation.state").combine_chunks().flatten())
    robot, obj, _ = CEnv(EnvConfig()).replay(np.float32(actions).astype(float), seed=7,
                                             cube_pos=cube, start=actions[0])
    np.testing.assert_array_equal(state.reshape(-1, 25), np.float32(robot))
    meta = pq.read_table(tmp_path / "ds" / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    assert meta.column("dexjax/policy").to_pylist() == ["latent"]
    assert meta.column("dexjax/noise_scale").to_pylist() == [1.0]


# -- issue 26 ----------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["../../ESCAPED_demo", "sub/demo", "..", ""])
def test_import_lerobot_refuses_path_escape(exported, tmp_path, name):
    """H1: an episode name from a downloaded dataset's meta/episodes becomes <out>/<name>.npz;
    a name that is not one plain path component is refused before anything is written."""
    import shutil

    root = tmp_path / "a" / "b" / "ds"
    shutil.copytree(exported, root)
    path = next((root / "meta" / "episodes").glob("*/*.parquet"))
    table = pq.read_table(path)
    names = table.column("dexjax/name").to_pylist()
    names[0] = name
    column = table.column_names.index("dexjax/name")
    pq.write_table(table.set_column(column, "dexjax/name", pa.array(names)), path)
    with pytest.raises(ValueError, match=f"episode name {name!r} is not a plain file name"):
        import_lerobot(root, tmp_path / "a" / "b" / "out", log=lambda s: None)
    written = [p for p in tmp_path.rglob("*") if p.is_file() and root not in p.parents]
    assert written == []  # neither in --out nor two folders up


def tiny_episode(name="demo_000", frames=8):
    from dexjax.lerobot.layout import Episode

    a = np.zeros((frames, 25))
    obj = np.tile([0.4, 0.0, 0.05, 1.0, 0.0, 0.0, 0.0], (frames, 1))
    return Episode(a, a.copy(), obj, {"name": name}, (obj[0, :3], a[0], 0))


def test_export_refuses_nan_action_rows(tmp_path):
    """M10: an episode with NaN action rows is refused before anything is written, naming the
    episode, the field and the rows (a dataset holding them is refused by every reader)."""
    e = tiny_episode()
    e.actions[[2, 3, 4, 5, 6]] = np.nan
    with pytest.raises(ValueError) as err:
        write_lerobot(tmp_path / "ds", [e], 30.0, log=lambda s: None)
    assert str(err.value) == ("demo 'demo_000': actions has NaN or infinite values at 5 frames "
                              "(first [2, 3, 4, 5, 6]); expected finite values")
    assert not (tmp_path / "ds").exists()


def test_L1_disk_full_export_names_the_path(tmp_path, monkeypatch):
    """L1: a disk full while the export writes a table is one OSError naming the file."""
    import errno

    import pyarrow.parquet as pq

    def full(*_args, **_kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(pq, "write_table", full)
    with pytest.raises(OSError) as err:
        write_lerobot(tmp_path / "ds", [tiny_episode()], 30.0, log=lambda s: None)
    assert err.value.errno == errno.ENOSPC
    assert str(tmp_path / "ds" / "data") in str(err.value) and "No space left" in str(err.value)
    assert not (tmp_path / "ds" / "meta" / "info.json").exists()


def test_import_refuses_all_zero_object_quaternions(tmp_path):
    """M10: an episode whose object quaternion is (0, 0, 0, 0) at some frames is refused when
    read, naming the episode and the frames, not replayed and passed."""
    e = tiny_episode()
    e.object_pose[[1, 4], 3:7] = 0.0
    write_lerobot(tmp_path / "ds", [e], 30.0, log=lambda s: None)
    with pytest.raises(ValueError, match=r"episode 'demo_000' has an all-zero object quaternion "
                       r"at 2 of 8 frames \(first \[1, 4\]\); expected unit quaternions"):
        import_lerobot(tmp_path / "ds", tmp_path / "out", log=lambda s: None)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("info, words", [
    (lambda i: {k: v for k, v in i.items() if k != "fps"}, "info.json: fps is None; expected a"),
    (lambda i: {**i, "fps": "thirty"}, "info.json: fps is 'thirty'; expected a number"),
    (lambda i: [i], "info.json holds a JSON list; expected an object"),
    (None, "info.json is not valid JSON: "),
])
def test_L1_lerobot_info_json_errors_name_the_file(info, words, tmp_path):
    """L1: an info.json without fps, with fps "thirty", holding a list or invalid JSON is
    refused naming the file (not KeyError 'fps', AttributeError or a bare JSON error)."""
    write_lerobot(tmp_path / "ds", [tiny_episode()], 30.0, log=lambda s: None)
    path = tmp_path / "ds" / "meta" / "info.json"
    path.write_text("{not json" if info is None else json.dumps(info(json.loads(
        path.read_text()))))
    with pytest.raises(ValueError) as e:
        import_lerobot(tmp_path / "ds", tmp_path / "out", log=lambda s: None)
    assert str(e.value).startswith(str(path)) and words in str(e.value), str(e.value)


def test_L1_lerobot_data_without_an_index_column_names_the_file(tmp_path):
    """L1: a data file without the `index` column is refused naming the file and the column
    (not pyarrow's FieldRef text)."""
    write_lerobot(tmp_path / "ds", [tiny_episode()], 30.0, log=lambda s: None)
    path = next((tmp_path / "ds" / "data").glob("*/*.parquet"))
    table = pq.read_table(path)
    pq.write_table(table.drop(["index"]), path)
    with pytest.raises(ValueError, match=r"file-000.parquet: no column 'index'; expected the "):
        import_lerobot(tmp_path / "ds", tmp_path / "out", log=lambda s: None)
