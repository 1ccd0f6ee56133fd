"""Dataset loaders on small files written in each dataset's released layout, the restricted
unpickler, and the MANO layer against an independent numpy LBS and analytic cases."""

import pickle
import sys
import types

import jax
import numpy as np
import pytest
import scipy.sparse
import yaml
from scipy.spatial.transform import Rotation

from dexjax.data import mano, safe_pickle
from dexjax.data.handframe import split_world_keypoints
from dexjax.data.loaders.arctic import load_arctic_processed, load_arctic_raw
from dexjax.data.loaders.dexycb import load_dexycb
from dexjax.data.loaders.grab import load_grab
from dexjax.spaces import KEYPOINTS

_FORWARD = jax.jit(mano.forward)
PARENTS = (-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14)
# MANO's joint names (its kinematic order) and the 5 tips after them, mapped by name (not by the
# table under test) onto dexjax.spaces.KEYPOINTS
_MANO_NAMES = ["wrist"] + [f"{f}{k}" for f in ("index", "middle", "pinky", "ring", "thumb")
                           for k in (1, 2, 3)] + [f"{f}_tip" for f in
                                                  ("thumb", "index", "middle", "ring", "pinky")]
_AS_KEYPOINT = {"thumb1": "thumb_cmc", "thumb2": "thumb_mcp", "thumb3": "thumb_ip",
                **{f"{f}{k}": f"{f}_{j}" for f in ("index", "middle", "ring", "pinky")
                   for k, j in ((1, "mcp"), (2, "pip"), (3, "dip"))}}
MANO_TO_KEYPOINTS = [_MANO_NAMES.index(next(m for m in _MANO_NAMES
                                            if _AS_KEYPOINT.get(m, m) == name))
                     for name in KEYPOINTS]


# ---------------------------------------------------------------- fake MANO model ----------
def _fake_mano_dict(seed=0, posedirs_scale=1e-3, rigid=False):
    rng = np.random.default_rng(seed)
    v = rng.normal(scale=0.04, size=(778, 3))
    jreg = np.abs(rng.normal(size=(16, 778))) * (rng.random((16, 778)) < 0.02)
    jreg[np.arange(16), np.arange(16)] += 1.0
    jreg /= jreg.sum(1, keepdims=True)
    if rigid:  # every vertex follows one joint
        w = np.eye(16)[rng.integers(0, 16, size=778)]
        for vid, joint in zip(mano.TIP_VERTICES, (15, 3, 6, 12, 9)):
            w[vid] = np.eye(16)[joint]  # each tip on its finger's last joint
    else:
        w = rng.random((778, 16)) ** 4
        w /= w.sum(1, keepdims=True)
    kt = np.stack([np.array([4294967295] + list(PARENTS[1:]), np.int64), np.arange(16)])
    return {"v_template": v, "shapedirs": rng.normal(scale=1e-3, size=(778, 3, 10)),
            "posedirs": rng.normal(scale=posedirs_scale, size=(778, 3, 135)),
            "J_regressor": scipy.sparse.csc_matrix(jreg), "weights": w, "kintree_table": kt,
            "hands_components": rng.normal(size=(45, 45)), "hands_mean": rng.normal(
                scale=0.1, size=45), "bs_style": "lbs", "f": rng.integers(0, 778, (1538, 3))}


def _write_mano(path, d):
    """Pickle the model as MANO files are: shapedirs as a chumpy Ch object (a fake chumpy module
    is put in sys.modules only while pickling)."""
    chumpy = types.ModuleType("chumpy")
    ch = types.ModuleType("chumpy.ch")

    class Ch:
        def __init__(self, x):
            self.x = x
            self._dirty_vars = set()

    Ch.__module__ = "chumpy.ch"
    Ch.__qualname__ = "Ch"
    ch.Ch = Ch
    sys.modules["chumpy"], sys.modules["chumpy.ch"] = chumpy, ch
    try:
        d = dict(d, shapedirs=Ch(d["shapedirs"]))
        path.write_bytes(pickle.dumps(d, protocol=2))
    finally:
        del sys.modules["chumpy"], sys.modules["chumpy.ch"]
    return path


def _reference_keypoints(d, go, pose45, betas, transl):
    """Independent LBS: 4x4 homogeneous transforms, scipy rotations, dense J_regressor."""
    jreg = d["J_regressor"].toarray()
    v = d["v_template"] + d["shapedirs"][..., :len(betas)] @ betas
    j = jreg @ v
    rv = np.concatenate([go[None], pose45.reshape(15, 3)])
    rots = Rotation.from_rotvec(rv).as_matrix()
    v = v + d["posedirs"] @ (rots[1:] - np.eye(3)).ravel()
    world = []
    for k in range(16):
        local = np.eye(4)
        local[:3, :3] = rots[k]
        local[:3, 3] = j[k] - (j[PARENTS[k]] if k else 0)
        world.append(local if k == 0 else world[PARENTS[k]] @ local)
    skin = []
    for k in range(16):
        rest_inv = np.eye(4)
        rest_inv[:3, 3] = -j[k]
        skin.append(world[k] @ rest_inv)
    vh = np.concatenate([v, np.ones((778, 1))], 1)
    verts = np.einsum("vj,jab,vb->va", d["weights"], np.stack(skin), vh)[:, :3] + transl
    joints = np.stack([w[:3, 3] for w in world]) + transl
    kp = np.concatenate([joints, verts[list(mano.TIP_VERTICES)]])
    return kp[list(MANO_TO_KEYPOINTS)]


@pytest.fixture(scope="module")
def mano_file(tmp_path_factory):
    d = _fake_mano_dict()
    return d, _write_mano(tmp_path_factory.mktemp("mano") / "MANO_RIGHT.pkl", d)


def test_safe_pickle_reads_chumpy_and_sparse_as_data_and_refuses_code(mano_file, tmp_path):
    d, path = mano_file
    got = safe_pickle.load(path)
    np.testing.assert_array_equal(got["shapedirs"], d["shapedirs"])
    np.testing.assert_allclose(got["J_regressor"], d["J_regressor"].toarray())
    assert got["bs_style"] == "lbs"

    class Evil:
        def __reduce__(self):
            import os
            return (os.system, ("echo should-not-run",))

    (tmp_path / "evil.pkl").write_bytes(pickle.dumps({"a": Evil()}))
    with pytest.raises(safe_pickle.UnsafePickleError, match="evil.pkl.*system"):
        safe_pickle.load(tmp_path / "evil.pkl")
    (tmp_path / "cut.pkl").write_bytes(path.read_bytes()[:1000])
    with pytest.raises(ValueError, match="cut.pkl"):
        safe_pickle.load(tmp_path / "cut.pkl")


def test_mano_matches_independent_lbs(mano_file):
    d, path = mano_file
    model = mano.load_mano(path)
    rng = np.random.default_rng(1)
    for _ in range(3):
        go, pose = rng.normal(scale=0.8, size=3), rng.normal(scale=0.4, size=45)
        betas, transl = rng.normal(size=10), rng.normal(size=3)
        _, kp = _FORWARD(model, go, pose, betas, transl)
        ref = _reference_keypoints(d, go, pose, betas, transl)
        np.testing.assert_allclose(np.asarray(kp), ref, atol=2e-6)
    seq = mano.keypoints_sequence(model, rng.normal(size=(5, 3)), rng.normal(size=(5, 45)) * 0.3,
                                  np.zeros(10), rng.normal(size=(5, 3)), chunk=2)
    assert seq.shape == (5, 21, 3)


def test_mano_zero_pose_gives_template_joints(mano_file):
    d, path = mano_file
    model = mano.load_mano(path)
    _, kp = _FORWARD(model, np.zeros(3), np.zeros(45), np.zeros(10), np.zeros(3))
    jreg = d["J_regressor"].toarray()
    ref = np.concatenate([jreg @ d["v_template"], d["v_template"][list(mano.TIP_VERTICES)]])
    np.testing.assert_allclose(np.asarray(kp), ref[list(MANO_TO_KEYPOINTS)], atol=1e-6)
    # hands_mean is added unless the pose is relative to the flat hand
    np.testing.assert_allclose(np.asarray(mano.full_pose(model, np.zeros(45), False)),
                               d["hands_mean"], atol=1e-6)
    pca = np.asarray(mano.full_pose(model, np.ones(6), True, pca=True))
    np.testing.assert_allclose(pca, d["hands_components"][:6].sum(0), atol=1e-5)


def test_one_joint_rotation_moves_its_children_rigidly(tmp_path):
    d = _fake_mano_dict(seed=2, posedirs_scale=0.0, rigid=True)
    model = mano.load_mano(_write_mano(tmp_path / "MANO_RIGHT.pkl", d))
    _, rest = _FORWARD(model, np.zeros(3), np.zeros(45), np.zeros(10), np.zeros(3))
    pose = np.zeros(45)
    rv = np.array([0.3, -0.5, 0.9])
    pose[0:3] = rv  # joint 1 = index1 (MCP)
    _, moved = _FORWARD(model, np.zeros(3), pose, np.zeros(10), np.zeros(3))
    rest, moved = np.asarray(rest), np.asarray(moved)
    rot = Rotation.from_rotvec(rv).as_matrix()
    pivot = rest[5]  # index MCP keypoint
    for k in (6, 7, 8):  # index PIP, DIP, tip
        np.testing.assert_allclose(moved[k], pivot + rot @ (rest[k] - pivot), atol=1e-6)
    others = [k for k in range(21) if k not in (6, 7, 8)]
    np.testing.assert_allclose(moved[others], rest[others], atol=1e-7)


def test_missing_mano_model_says_what_and_where(tmp_path):
    (tmp_path / "s1").mkdir()
    np.savez(tmp_path / "s1" / "apple_lift.npz", framerate=np.array(120.0))
    with pytest.raises(FileNotFoundError, match="MANO_RIGHT.pkl.*mano.is.tue.mpg.de.*--mano-model"):
        load_grab(tmp_path, None)
    with pytest.raises(ValueError, match="missing"):
        mano.model_from_dict({"v_template": np.zeros((3, 3))})


# ---------------------------------------------------------------- real-layout files ----------
def _world_sequence(t=30, seed=0):
    from tests.conftest import REAL_SEQUENCE
    local = np.load(REAL_SEQUENCE)[:t]
    rot = Rotation.from_rotvec(np.random.default_rng(seed).normal(scale=0.3, size=3))
    world = local @ rot.as_matrix().T + np.array([0.1, -0.2, 0.7])
    return world


def _write_dexycb(root, subject, seq, points, side="right", serial="836212060125"):
    d = root / subject / seq
    (d / serial).mkdir(parents=True)
    (d / "meta.yml").write_text(yaml.safe_dump({
        "serials": [serial, "839512060362"], "num_frames": len(points), "mano_sides": [side],
        "ycb_ids": [2], "ycb_grasp_ind": 0,
        "mano_calib": ["mano_20200709_140042_subject-01_right"]}))
    for i, p in enumerate(points):
        np.savez_compressed(d / serial / f"labels_{i:06d}.npz",
                            seg=np.zeros((4, 4), np.uint8), pose_y=np.zeros((1, 3, 4), np.float32),
                            pose_m=np.zeros((1, 51), np.float32),
                            joint_3d=p[None].astype(np.float32),
                            joint_2d=np.zeros((1, 21, 2), np.float32))
    return d


def test_dexycb_layout(tmp_path):
    world = _world_sequence()
    world_nan = world.copy()
    world_nan[7] = -1.0  # not annotated
    _write_dexycb(tmp_path, "20200709-subject-01", "20200709_141754", world_nan)
    _write_dexycb(tmp_path, "20200709-subject-01", "20200709_142000", world, side="left")
    motions = load_dexycb(tmp_path)
    assert [m.meta["side"] for m in motions] == ["right", "left"]
    assert motions[0].meta["joint_order"] == "keypoints"
    m = motions[0]
    assert m.fps == 30 and m.num_frames == 30 and m.meta["num_nan_frames"] == 1
    assert np.isnan(m.keypoints[7]).all()
    local, pos, _ = split_world_keypoints(world.astype(np.float32).astype(np.float64))
    ok = np.arange(30) != 7
    np.testing.assert_allclose(m.keypoints[ok], local[ok], atol=1e-6)
    np.testing.assert_allclose(m.wrist_pos[ok], pos[ok], atol=1e-6)
    assert motions[1].meta["mirrored"]
    assert len(load_dexycb(tmp_path, left="skip")) == 1
    # a truncated label file is named
    f = tmp_path / "20200709-subject-01" / "20200709_141754" / "836212060125" / "labels_000003.npz"
    f.write_bytes(f.read_bytes()[:40])
    with pytest.raises(ValueError, match="labels_000003.npz"):
        load_dexycb(tmp_path)
    f.unlink()
    with pytest.raises(ValueError, match="labels_000003.npz.*missing"):
        load_dexycb(tmp_path)
    with pytest.raises(ValueError, match="no DexYCB sequences"):
        load_dexycb(tmp_path / "20200709-subject-01")


def test_arctic_processed_layout(tmp_path):
    world = _world_sequence(40)
    inv = np.argsort(MANO_TO_KEYPOINTS)  # write joints in MANO order (16 joints + tips)
    views = np.stack([world + 0.01 * v for v in range(9)], axis=1)[:, :, inv]  # [T, 9, 21, 3]
    views[5, 1] = np.nan
    data = {"data_dict": {"s01/box_grab_01": {"cam_coord": {"joints.right": views,
                                                            "joints.left": views},
                                              "2d": {}, "bbox": np.zeros((40, 9, 3))}},
            "imgnames": ["./arctic_data/data/images/s01/box_grab_01/1/00010.jpg"]}
    (tmp_path / "splits").mkdir()
    np.save(tmp_path / "splits" / "p1_val.npy", data, allow_pickle=True)
    motions = load_arctic_processed(tmp_path, view=1)
    m = motions[0]
    assert m.meta["joint_order"] == "mano" and m.meta["num_nan_frames"] == 1 and m.fps == 30
    local, _, _ = split_world_keypoints(world)
    ok = np.arange(40) != 5
    np.testing.assert_allclose(m.keypoints[ok], local[ok], atol=1e-6)
    raw = (tmp_path / "splits" / "p1_val.npy").read_bytes()
    (tmp_path / "splits" / "p1_val.npy").write_bytes(raw[: len(raw) // 3])
    with pytest.raises(ValueError, match="p1_val.npy"):
        load_arctic_processed(tmp_path)


def test_arctic_raw_and_grab_layouts_through_mano(mano_file, tmp_path):
    d, path = mano_file
    rng = np.random.default_rng(4)
    t = 12
    go, pose, tr = rng.normal(size=(t, 3)), 0.3 * rng.normal(size=(t, 45)), rng.normal(size=(t, 3))
    shape = rng.normal(size=10)
    # ARCTIC raw_seqs
    (tmp_path / "raw_seqs" / "s01").mkdir(parents=True)
    np.save(tmp_path / "raw_seqs" / "s01" / "box_grab_01.mano.npy",
            {"right": {"rot": go, "pose": pose, "trans": tr, "shape": shape,
                       "fitting_err": np.zeros(t)},
             "left": {"rot": go, "pose": pose, "trans": tr, "shape": shape}}, allow_pickle=True)
    m = load_arctic_raw(tmp_path, path, flat_hand_mean=True)[0]
    ref = np.stack([_reference_keypoints(d, go[i], pose[i], shape, tr[i]) for i in range(t)])
    local, pos, _ = split_world_keypoints(ref)
    np.testing.assert_allclose(m.keypoints, local, atol=5e-6)
    np.testing.assert_allclose(m.wrist_pos, pos, atol=5e-6)
    assert m.meta["name"] == "s01/box_grab_01"
    # GRAB
    (tmp_path / "grab" / "s1").mkdir(parents=True)
    params = {"global_orient": go, "hand_pose": pose[:, :24], "transl": tr, "fullpose": pose}
    np.savez(tmp_path / "grab" / "s1" / "airplane_fly_1.npz", gender="male", sbj_id="s1",
             obj_name="airplane", motion_intent="fly", framerate=120.0, n_frames=t,
             rhand={"params": params, "vtemp": "tools/subject_meshes/male/s1_rhand.ply"},
             lhand={"params": params}, body={"params": {}}, object={"params": {}})
    g = load_grab(tmp_path / "grab", path)[0]
    assert g.fps == 120 and g.meta["name"] == "s1/airplane_fly_1"
    ref0 = np.stack([_reference_keypoints(d, go[i], pose[i], np.zeros(10), tr[i])
                     for i in range(t)])
    np.testing.assert_allclose(g.keypoints, split_world_keypoints(ref0)[0], atol=5e-6)
    f = tmp_path / "grab" / "s1" / "airplane_fly_1.npz"
    f.write_bytes(f.read_bytes()[:300])
    with pytest.raises(ValueError, match="airplane_fly_1.npz"):
        load_grab(tmp_path / "grab", path)
