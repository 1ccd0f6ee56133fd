"""experiments/vae_sweep.py end to end on a tiny grid: vmapped seeds equal separate runs, and the
table and heatmap are written."""

from __future__ import annotations

import dataclasses
import importlib.util
import sys

import jax
import numpy as np
import pytest
from conftest import REPO
from test_vae import TINY, write_smooth_prior

from dexjax.results import read_csv
from dexjax.train.vae_config import TrainConfig
from dexjax.train.vae_data import make_data
from dexjax.train.vae_loop import make_train

_spec = importlib.util.spec_from_file_location("vae_sweep", REPO / "experiments" / "vae_sweep.py")
vae_sweep = importlib.util.module_from_spec(_spec)
sys.modules["vae_sweep"] = vae_sweep
_spec.loader.exec_module(vae_sweep)

TCFG = TrainConfig(
    steps=20,
    batch_size=16,
    lr=5e-3,
    warmup_steps=2,
    log_every=10,
    eval_every=10,
    max_val_windows=32,
)
SMALL = dataclasses.replace(TINY, hidden=8, mlp=(8,))


def test_tiny_sweep_end_to_end(tmp_path):
    prior = write_smooth_prior(tmp_path / "prior", num_seq=8, length=60)
    cfg = vae_sweep.SweepConfig(
        prior=str(prior),
        out=str(tmp_path / "sweep"),
        latent_dims=(2, 3),
        chunk_lens=(6,),
        seeds=(0, 1),
        vae=SMALL,
        train=TCFG,
    )
    rd = vae_sweep.run_sweep(cfg, show=False)
    rows = read_csv(rd.path / "tables" / "sweep.csv")
    assert len(rows) == 4 and {(r["latent_dim"], r["seed"]) for r in rows} == {
        (2, 0),
        (2, 1),
        (3, 0),
        (3, 1),
    }
    for r in rows:
        assert r["val_joint_rad"] > 0 and r["val_wrist_mm"] > 0 and np.isfinite(r["val_kl"])
    assert rows[0]["val_joint_rad"] != rows[1]["val_joint_rad"]  # seeds differ
    assert (rd.path / "figures" / "heatmap.png").stat().st_size > 1000
    # the vmapped seed 1 equals training seed 1 alone
    cell = dataclasses.replace(SMALL, latent_dim=3)
    data = make_data(prior, 6, 1, 32)
    _, alone = jax.jit(make_train(cell, TCFG))(jax.random.PRNGKey(1), data)
    r = next(r for r in rows if r["latent_dim"] == 3 and r["seed"] == 1)
    assert r["val_joint_rad"] == pytest.approx(float(alone["val"]["val_joint_rad"]), rel=1e-4)


def test_sweep_config_validation():
    with pytest.raises(ValueError, match="latent_dims"):
        vae_sweep.SweepConfig(latent_dims=())
    assert len(vae_sweep.SweepConfig().cells()) >= 25
