"""dexjax.train.checkpoint: round trips, latest step, and clear errors for missing, mismatched
and corrupt checkpoints."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from dexjax.train.checkpoint import Checkpointer, config_differences, tree_signature


def _items(scale=1.0, width=3):
    params = {
        "dense": {
            "kernel": scale * jnp.arange(2 * width, dtype=jnp.float32).reshape(2, width),
            "bias": jnp.ones(width),
        }
    }
    opt_state = optax.adamw(1e-3).init(params)
    extra = {
        "step": jnp.int32(7),
        "key": jax.random.PRNGKey(3),
        "mean": jnp.zeros(25),
        "std": jnp.ones(25),
    }
    return {"params": params, "opt_state": opt_state, "extra": extra}


def test_round_trip_keeps_structure_and_values(tmp_path):
    ck = Checkpointer(tmp_path / "ck", max_to_keep=2)
    assert ck.latest_step() is None
    for step in (1, 2, 3):
        ck.save(step, _items(scale=step), {"config": {"a": step}})
    assert ck.all_steps() == [2, 3] and ck.latest_step() == 3
    target = _items()
    got, meta = ck.restore(target)
    assert meta["config"] == {"a": 3}
    assert jax.tree.structure(got["opt_state"]) == jax.tree.structure(target["opt_state"])
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(_items(scale=3))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    raw, _ = ck.restore({"params": None}, step=2)
    np.testing.assert_array_equal(raw["params"]["dense"]["kernel"], 2 * np.arange(6).reshape(2, 3))


def test_missing_and_mismatched(tmp_path):
    ck = Checkpointer(tmp_path / "ck")
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        ck.restore({"params": None})
    ck.save(5, _items(), {})
    with pytest.raises(FileNotFoundError, match="step 4"):
        ck.restore({"params": None}, step=4)
    with pytest.raises(ValueError, match=r"does not match.*kernel"):
        ck.restore({"params": _items(width=4)["params"]})
    with pytest.raises(ValueError, match="no item 'ema'"):
        ck.restore({"ema": None})


def test_corrupt_checkpoint_names_folder(tmp_path):
    ck = Checkpointer(tmp_path / "ck")
    ck.save(1, _items(), {"config": {}})
    step_dir = tmp_path / "ck" / "1"
    for f in step_dir.rglob("*"):
        if f.is_file() and f.parent.name != "meta":
            f.write_bytes(b"garbage")
    with pytest.raises(ValueError, match=r"ck/1 is corrupt"):
        Checkpointer(tmp_path / "ck").restore({"params": _items()["params"]})
    for f in (step_dir / "meta").rglob("*"):
        if f.is_file():
            f.write_bytes(b"\x00not json")
    with pytest.raises(ValueError, match=r"ck/1 is corrupt"):
        Checkpointer(tmp_path / "ck").read_meta()


def test_signature_and_config_differences():
    sig = tree_signature({"a": jnp.zeros((2, 3), jnp.float32), "b": np.int32(1)})
    assert sig == {"['a']": [[2, 3], "float32"], "['b']": [[], "int32"]}
    diff = config_differences({"vae": {"d": 1, "n": 2}, "x": 1}, {"vae": {"d": 3, "n": 2}, "x": 1})
    assert diff == ["vae.d: checkpoint 1 != requested 3"]


def _flip_a_byte_of_the_params(step_dir):
    """Flip one byte in the middle of the largest data file of the saved params."""
    f = max((p for p in (step_dir / "params").rglob("*") if p.is_file() and "/d/" in p.as_posix()),
            key=lambda p: p.stat().st_size)
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0x01
    f.write_bytes(bytes(data))


def _refused_by_its_checksum(load, step_dir):
    _flip_a_byte_of_the_params(step_dir)
    with pytest.raises(ValueError) as e:
        load(step_dir.parent)
    msg = str(e.value)
    assert "\n" not in msg and f"checkpoint {step_dir} is corrupt" in msg
    assert "differ from the checksums saved with them" in msg


def test_corrupt_policy_checkpoint_is_refused_by_its_checksum(tmp_path):
    """Issue 26 M2: one flipped bit in a policy's saved params is refused on load, in one line
    naming the step folder (orbax alone reads such a byte as other numbers). The checksums are
    checked before the model's shapes are built, so small stand-in params do here."""
    from dexjax.models.policy import PolicyConfig
    from dexjax.train.policy_checkpoint import TrainState, load_policy, save_policy
    from dexjax.train.policy_config import PolicyTrainConfig
    from dexjax.train.policy_data import Normalizer

    pcfg = PolicyConfig(head="direct", past_len=3, shift=2, chunk_len=6, execute=2, d_model=8,
                        heads=2, ff=8, enc_layers=1, dropout=0.0)
    d = pcfg.object_dim
    norm = Normalizer(jnp.zeros(25), jnp.ones(25), jnp.zeros(25), jnp.ones(25), jnp.zeros(d),
                      jnp.ones(d))
    state = TrainState({"w": jnp.full(64, 0.25)}, {"m": jnp.zeros(1)}, jnp.int32(0),
                       jnp.int32(1))
    save_policy(tmp_path / "pol", state, norm, PolicyTrainConfig(policy=pcfg, epochs=1))
    _refused_by_its_checksum(load_policy, tmp_path / "pol" / "1")


def test_corrupt_vae_checkpoint_is_refused_by_its_checksum(tmp_path):
    """Issue 26 M2: as for a policy, one flipped bit in a VAE's saved params is refused."""
    from types import SimpleNamespace

    from dexjax.train.vae_checkpoint import TrainState, load_vae, save_state

    state = TrainState(jnp.int32(3), {"w": jnp.full(64, 0.5)}, {"m": jnp.zeros(1)},
                       jax.random.PRNGKey(0))
    data = SimpleNamespace(mean=jnp.zeros(25), std=jnp.ones(25), state_mean=jnp.zeros(25),
                           state_std=jnp.ones(25))
    save_state(Checkpointer(tmp_path / "vae" / "checkpoints"), state, data,
               {"vae": {"latent_dim": 2, "chunk_len": 6, "hidden": 4, "mlp": []}})
    _refused_by_its_checksum(load_vae, tmp_path / "vae" / "checkpoints" / "3")


def test_a_checkpoint_without_checksums_still_loads(tmp_path):
    """Issue 26 M2: a step saved before the checksums (no dexjax_sha256.json) loads unchecked."""
    ck = Checkpointer(tmp_path / "ck")
    ck.save(1, _items(scale=2.0), {"config": {}})
    (tmp_path / "ck" / "1" / "dexjax_sha256.json").unlink()
    got, _ = Checkpointer(tmp_path / "ck").restore({"params": None})
    np.testing.assert_array_equal(got["params"]["dense"]["kernel"],
                                  2 * np.arange(6).reshape(2, 3))


def test_disk_full_while_saving_a_checkpoint_is_one_line(tmp_path, monkeypatch, capsys):
    """Issue 26 M11: a checkpoint save that finds the disk full gives one OSError naming the
    folder and its free space; what orbax logged on the way (a traceback per writer) is not
    shown, and no partial step is left."""
    import errno
    import logging

    from absl import logging as absl_logging

    ck = Checkpointer(tmp_path / "ck")
    ck.save(1, _items(), {})

    def full(step, args=None):
        (tmp_path / "ck" / f"{step}.orbax-checkpoint-tmp-123").mkdir()
        try:
            raise OSError(errno.ENOSPC, "No space left on device")
        except OSError:
            absl_logging.error("writer failed", exc_info=True)
            raise

    orbax_save = ck._manager.save
    monkeypatch.setattr(ck._manager, "save", full)
    root = logging.getLogger()
    records = []
    handler = logging.Handler()
    handler.emit = records.append
    root.addHandler(handler)
    try:
        with pytest.raises(OSError) as e:
            ck.save(2, _items(), {})
    finally:
        root.removeHandler(handler)
    msg = str(e.value)
    assert e.value.errno == errno.ENOSPC and "\n" not in msg
    assert f"checkpoint {tmp_path / 'ck'}: the disk is full while saving step 2" in msg
    assert " MB free there" in msg
    assert e.value.__cause__ is None and e.value.__suppress_context__
    assert not records and "Traceback" not in capsys.readouterr().err
    assert sorted(p.name for p in (tmp_path / "ck").iterdir()) == ["1"]


    def warns(step, args=None):  # a save that goes through shows what orbax logged
        absl_logging.warning("orbax says")
        orbax_save(step, args=args)

    monkeypatch.setattr(ck._manager, "save", warns)
    root.addHandler(handler)
    try:
        ck.save(3, _items(), {})
    finally:
        root.removeHandler(handler)
    assert [r.getMessage() for r in records] == ["orbax says"]


def test_L6_an_empty_newer_step_falls_back_with_a_warning(tmp_path):
    """L6: an empty checkpoints/30 beside a good checkpoints/20 does not block loading: the
    latest complete step, 20, loads, with a warning naming the empty folder."""
    ck = Checkpointer(tmp_path / "ck")
    ck.save(20, _items(scale=2.0), {"config": {"a": 20}})
    (tmp_path / "ck" / "30").mkdir()
    with pytest.warns(RuntimeWarning, match=r"ck/30 is empty or incomplete; loading step 20"):
        got, meta = Checkpointer(tmp_path / "ck").restore({"params": None})
    assert meta["config"] == {"a": 20}
    np.testing.assert_array_equal(got["params"]["dense"]["kernel"],
                                  2 * np.arange(6).reshape(2, 3))


@pytest.mark.parametrize("target", [None, "params"])
def test_L1_a_checkpoint_error_quotes_no_tensorstore_spec(target, tmp_path):
    """L1: a checkpoint that orbax cannot read (here one saved before the checksums) is refused
    in one line naming the folder and TensorStore's reason, without the TensorStore spec (a JSON
    object of drivers and paths) its error text carries."""
    ck = Checkpointer(tmp_path / "ck")
    ck.save(1, _items(), {"config": {}})
    step_dir = tmp_path / "ck" / "1"
    (step_dir / "dexjax_sha256.json").unlink()
    for f in (step_dir / "params").rglob("*"):
        if f.is_file() and "METADATA" not in f.name:
            f.write_bytes(b"garbage")
    with pytest.raises(ValueError) as e:
        Checkpointer(tmp_path / "ck").restore(
            {"params": None if target is None else _items()["params"]})
    msg = str(e.value)
    assert msg.startswith(f"checkpoint {step_dir} is corrupt or unreadable: ") and "\n" not in msg
    assert "tensorstore_spec" not in msg and '"driver"' not in msg and len(msg) < 400, msg
