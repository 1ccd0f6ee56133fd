"""dexjax.data.containers: file round trips, shape checks, and errors that name the file."""

import numpy as np
import pytest

from dexjax.data.containers import Demo, HandMotion, Trajectory, load, save


def test_round_trips(tmp_path):
    rng = np.random.default_rng(0)
    hm = HandMotion(rng.normal(size=(5, 21, 3)), rng.normal(size=(5, 3)),
                    np.tile([1.0, 0, 0, 0], (5, 1)), 25.0, object_pose=rng.normal(size=(5, 7)),
                    meta={"name": "a"})
    tr = Trajectory(rng.normal(size=(5, 25)), 30.0, {"name": "b"},
                    {"converged": np.ones((5, 5), bool)})
    de = Demo(rng.normal(size=(5, 25)), rng.normal(size=(5, 25)), rng.normal(size=(5, 7)), 30.0)
    for item in (hm, tr, de):
        back = load(save(tmp_path / f"{type(item).__name__}.npz", item), expect=type(item))
        assert back.fps == item.fps and back.meta == item.meta
        for name in ("keypoints", "actions", "robot_state", "object_pose"):
            if hasattr(item, name):
                np.testing.assert_array_equal(getattr(back, name), getattr(item, name))
    np.testing.assert_array_equal(load(tmp_path / "Trajectory.npz").extras["converged"],
                                  tr.extras["converged"])


def test_trajectory_with_top_level_per_frame_arrays_loads_them_as_extras(tmp_path):
    path = save(tmp_path / "t.npz", Trajectory(np.zeros((4, 25)), 30.0))
    with np.load(path) as z:
        arrays = dict(z)
    arrays["fingertip_residual"] = np.ones((4, 5))
    np.savez(path, **arrays)
    assert load(path).extras["fingertip_residual"].shape == (4, 5)


def test_errors_name_the_file_and_field(tmp_path):
    with pytest.raises(ValueError, match=r"actions has shape \(4, 24\)"):
        Trajectory(np.zeros((4, 24)), 30.0)
    with pytest.raises(ValueError, match="mismatched lengths"):
        Demo(np.zeros((4, 25)), np.zeros((5, 25)), np.zeros((4, 7)), 30.0)
    with pytest.raises(ValueError, match="fps"):
        Trajectory(np.zeros((4, 25)), 0.0)
    path = save(tmp_path / "d.npz", Trajectory(np.zeros((4, 25)), 30.0))
    path.write_bytes(path.read_bytes()[:40])
    with pytest.raises(ValueError, match="d.npz"):
        load(path)
    with pytest.raises(ValueError, match="expected a Demo"):
        load(save(tmp_path / "e.npz", Trajectory(np.zeros((4, 25)), 30.0)), expect=Demo)


@pytest.mark.parametrize("meta, words", [
    ("{not json", "its '__meta__' entry is not valid JSON"),
    ('["a list"]', "its '__meta__' entry is \"['a list']\"; expected a JSON object with kind"),
    ('{"kind": "Demo"}', "expected a JSON object with kind and fps"),
])
def test_L1_a_malformed_meta_names_the_file(meta, words, tmp_path):
    """L1: data.containers.load of a file whose __meta__ is not JSON, not an object or without
    fps raises ValueError naming the file (not a bare KeyError / TypeError)."""
    path = tmp_path / "m.npz"
    np.savez(path, __meta__=np.array(meta), actions=np.zeros((2, 25)))
    with pytest.raises(ValueError) as e:
        load(path)
    assert str(e.value).startswith(f"{path}: ") and words in str(e.value), str(e.value)


def test_L1_a_text_file_named_npy_names_the_file(tmp_path):
    """L1: a text file named .npy is refused as no .npy array, naming the file (np.load alone
    says it "cannot load file containing pickled data")."""
    from dexjax.data.containers import load_npy

    path = tmp_path / "keypoints.npy"
    path.write_text("0.1 0.2 0.3\n")
    with pytest.raises(ValueError, match=r"keypoints.npy: not a NumPy .npy array file"):
        load_npy(path)
    np.save(path, np.ones((2, 3)))
    np.testing.assert_array_equal(load_npy(path), np.ones((2, 3)))
    np.save(path, np.ones(2, complex))
    with pytest.raises(ValueError, match=r"holds dtype complex128; expected an array of real"):
        load_npy(path)
