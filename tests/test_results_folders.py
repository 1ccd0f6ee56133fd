"""Results folders that stay true under interruptions and reruns (issue 26): the quickstart
records each stage's inputs as the stage ends (and as a training stage begins), refuses a stage
whose inputs changed or were never recorded, resumes its policy stage from the last checkpoint
epoch with the epoch curves kept, and keeps its record and timings on a rerun.

The stages' heavy work (prior build, VAE training, demos, cover, the policies' epochs and
closed-loop episodes) is stood in for by small fakes that write files where the real stages do;
everything that decides what is reused, resumed, recorded or refused is the real code
(dexjax.pipeline, dexjax.study.train_and_evaluate, dexjax.train.policy_loop.fit_seeds and
policy_seeds.resume_seeds, orbax checkpoints, dexjax.evaluate.study.StudyEvaluator's rows)."""

from __future__ import annotations

import dataclasses
import json

import jax.numpy as jnp
import numpy as np
import pytest

from dexjax import pipeline
from dexjax.data.containers import Demo
from dexjax.evaluate import study as evaluate_study
from dexjax.evaluate.metrics import episode_rows
from dexjax.presets import quickstart_config
from dexjax.results import FolderBusy, folder_lock, read_csv, sha256_file
from dexjax.sim.task import EnvConfig
from dexjax.train import policy_loop
from dexjax.train.policy_checkpoint import TrainState

TINY = dataclasses.replace(quickstart_config("tiny"), real_sequence="")  # no real sequence


def fake_demos(n: int = 2, frames: int = 30) -> list[Demo]:
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        a = 0.1 * rng.standard_normal((frames, 25))
        obj = np.concatenate([0.01 * a[:, :3] + [0.4, 0.0, 0.05],
                              np.tile([1.0, 0, 0, 0], (frames, 1))], 1)
        out.append(Demo(a, a, obj, 30.0, meta={"name": f"demo_{i:03d}"}))
    return out


@pytest.fixture
def stages(monkeypatch):
    """The prepare stages stood in for; ``calls`` counts each stage's work."""
    calls = {"prior": 0, "vae": 0, "demos": 0, "cover": 0}

    def build_prior(prior_cfg, out_dir):
        calls["prior"] += 1
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "prior.npz").write_bytes(b"prior")
        return {}

    def train_vae(vae_cfg, train_cfg, prior_dir, vae_dir):
        calls["vae"] += 1
        step = vae_dir / "checkpoints" / str(train_cfg.steps)
        step.mkdir(parents=True, exist_ok=True)
        (step / "params").write_bytes((prior_dir / "prior.npz").read_bytes())
        return None, {}

    def make_demos(cfg, out, retarget, log):
        calls["demos"] += 1
        out.mkdir(parents=True, exist_ok=True)
        (out / "demo_000.npz").write_bytes(b"demo")
        (out / "index.json").write_text(json.dumps({"demos": [{"file": "demo_000.npz"}]}))

    def run_cover(prior_dir, vae_dir, demos, env_cfg, cfg, path):
        calls["cover"] += 1
        path.write_text("{}")
        return {}

    monkeypatch.setattr(pipeline, "build_prior", build_prior)
    monkeypatch.setattr(pipeline, "train_vae", train_vae)
    monkeypatch.setattr(pipeline, "vae_finished", lambda d, c, t: (
        d / "checkpoints" / str(t.steps)).exists())
    monkeypatch.setattr(pipeline, "make_demos", make_demos)
    monkeypatch.setattr(pipeline, "load_demos", lambda d: (
        fake_demos(), json.loads((d / "index.json").read_text())))
    monkeypatch.setattr(pipeline, "plot_demos", lambda *a: None)
    monkeypatch.setattr(pipeline, "task_config", lambda index: EnvConfig())
    monkeypatch.setattr(pipeline, "run_cover", run_cover)
    monkeypatch.setattr(pipeline, "format_cover", lambda report: "")
    monkeypatch.setattr(pipeline, "scene_workspace", lambda w: w)
    monkeypatch.setattr(pipeline, "keep_rollouts", lambda *a: None)
    figure = type("Axes", (), {"figure": None})  # the comparison figure: not under test here
    monkeypatch.setattr(pipeline, "comparison_bars", lambda agg, seeds: figure)
    monkeypatch.setattr(pipeline, "savefig", lambda fig, path, **kw: path)
    monkeypatch.setattr(pipeline, "pyplot", lambda: type("Plt", (), {"close": lambda fig: None}))
    return calls


class Interrupt(KeyboardInterrupt):
    """Ctrl-C (SIGINT) at a chosen point."""


def interrupt_policies(*args, **kwargs):
    raise Interrupt


def test_an_interrupted_quickstart_has_recorded_its_stages_inputs(stages, tmp_path, monkeypatch):
    """H5: a first run interrupted in the policy stage leaves summary.json with the inputs of
    every stage done (and of the policy stage begun); a demo edited afterwards is then named
    and the old cover is not reused."""
    monkeypatch.setattr(pipeline, "train_and_evaluate", interrupt_policies)
    out = tmp_path / "qs"
    with pytest.raises(Interrupt):
        pipeline.run_quickstart(TINY, out, log=lambda s: None)
    inputs = json.loads((out / "summary.json").read_text())["inputs"]
    assert set(inputs) == {"prior", "vae", "demos", "cover", "policy_latent"}
    assert inputs["vae"] == {"prior/prior.npz": sha256_file(out / "prior" / "prior.npz")}
    assert "demos/demo_000.npz" in inputs["cover"] and "demos/demo_000.npz" in inputs[
        "policy_latent"]
    (out / "demos" / "demo_000.npz").write_bytes(b"demo + 0.05 rad")
    with pytest.raises(ValueError, match=r"stage cover: its input demos/demo_000.npz changed"):
        pipeline.run_quickstart(TINY, out, log=lambda s: None)
    assert stages == {"prior": 1, "vae": 1, "demos": 1, "cover": 1}  # nothing made again


def test_a_stage_output_without_a_record_is_refused(stages, tmp_path, monkeypatch):
    """H5 / M7: a prior.npz in a fresh quickstart folder (foreign, or an older dexjax's) is not
    reused under a config.json that claims the configured prior."""
    monkeypatch.setattr(pipeline, "train_and_evaluate", interrupt_policies)
    (tmp_path / "qs" / "prior").mkdir(parents=True)
    (tmp_path / "qs" / "prior" / "prior.npz").write_bytes(b"someone else's prior")
    with pytest.raises(ValueError, match=r"stage prior: its output is in the folder but the "
                                         r"inputs it was made from were never recorded"):
        pipeline.run_quickstart(TINY, tmp_path / "qs", log=lambda s: None)
    assert stages == {"prior": 0, "vae": 0, "demos": 0, "cover": 0}


def test_a_second_quickstart_into_one_folder_is_refused(stages, tmp_path):
    """M4: while one quickstart writes a folder, a second one is refused before any stage."""
    with folder_lock(tmp_path / "qs"), pytest.raises(FolderBusy, match="another dexjax process"):
        pipeline.run_quickstart(TINY, tmp_path / "qs", log=lambda s: None)
    assert stages == {"prior": 0, "vae": 0, "demos": 0, "cover": 0}


def test_every_preset_checkpoints_the_policies_before_their_last_epoch(stages, tmp_path,
                                                                      monkeypatch):
    """H4: each scale's policy stage keeps a checkpoint before its last epoch (tiny: at its
    mid-run evaluation, 10 of 20; default 5 of 20; paper 50 of 1200), and the quickstart trains
    with the configured one."""
    seen = {}

    def train(cfg, prep, head, seeds, epochs, eval_every, noise_levels, outs, log,
              checkpoint_every):
        seen[head] = (epochs, eval_every, checkpoint_every)
        raise Interrupt

    for scale in ("tiny", "default", "paper"):
        p = quickstart_config(scale).policy_train
        assert 0 < p.checkpoint_every <= p.epochs // 2, scale
    monkeypatch.setattr(pipeline, "train_and_evaluate", train)
    with pytest.raises(Interrupt):
        pipeline.run_quickstart(TINY, tmp_path / "qs", log=lambda s: None)
    assert seen == {"latent": (20, 10, 10)}
    quick = dataclasses.replace(TINY, policy_train=dataclasses.replace(
        TINY.policy_train, checkpoint_every=2))
    with pytest.raises(Interrupt):
        pipeline.run_quickstart(quick, tmp_path / "qs2", log=lambda s: None)
    assert seen == {"latent": (20, 10, 2)}


# -- the must-show: the policy stage interrupted and resumed ------------------------------------


@pytest.fixture
def policies(monkeypatch):
    """The policies' epochs and episodes stood in for. ``log`` holds every evaluated epoch per
    head; each epoch's loss is 1 / epoch and its params count the epochs trained (so a resumed
    run ends with the params of an uninterrupted one only if it resumed at the right epoch)."""
    evaluated = []
    vae_cfg = TINY.vae

    def small_state(cfg, key, total_steps=None):
        return TrainState(params={"w": jnp.zeros(3)}, opt_state={"m": jnp.zeros(3)},
                          step=jnp.zeros((), jnp.int32), epoch=jnp.zeros((), jnp.int32), ema=None)

    def make_epochs(cfg, decode):
        def epochs(state, data, run_key, length):
            done = state.epoch + length
            return (state.replace(epoch=done, params={"w": state.params["w"] + length}),
                    1.0 / (state.epoch + 1 + jnp.arange(length)))
        return epochs

    def evaluate(policy, seeds, env_cfg, eval_cfg, noise_levels, *, envs=None, plan_fn=None,
                 episodes_fn=None, **extra):
        epoch = extra["epoch"]
        evaluated.append((policy.cfg.policy.head, epoch))
        w = np.asarray(policy.params["w"])[:, 0]  # [S]: the epochs each seed trained
        k = eval_cfg.episodes
        cols = {"backend": eval_cfg.backend, "real_robot": False,
                "head": policy.cfg.policy.head}  # as evaluate_study labels its rows
        return [[r for n in noise_levels for r in episode_rows(
            {"final_dist_m": np.full(k, w[s] / 100 + n), "success": np.zeros(k, bool),
             "lifted": np.zeros(k, bool), "nan": np.zeros(k, bool)},
            evaluate_study.condition_name(n), seed,
            **{"noise": float(n), **cols, "train_seed": seed, **extra})]
            for s, seed in enumerate(seeds)]

    fake_vae = type("FakeVAE", (), {"cfg": vae_cfg, "params": None, "mean": np.zeros(25),
                                    "std": np.ones(25), "state_mean": np.zeros(25),
                                    "state_std": np.ones(25)})
    monkeypatch.setattr(policy_loop, "init_state", small_state)
    monkeypatch.setattr(policy_loop, "make_epochs", make_epochs)
    monkeypatch.setattr(policy_loop, "load_vae", lambda d: fake_vae)
    monkeypatch.setattr(evaluate_study, "evaluate_study", evaluate)
    return evaluated


def interrupt_at(line_start: str):
    def log(line: str):
        if line.startswith(line_start):
            raise Interrupt
    return log


def curves(out, head):
    return read_csv(out / f"policy_{head}" / "tables" / "episodes.csv")


@pytest.mark.slow  # 2-4 s per case on a shared 2-core CPU (orbax saves, jit compiles)
@pytest.mark.parametrize("seeds", [(0,), (0, 1, 2)])
def test_quickstart_interrupted_in_the_policy_stage_resumes_from_its_last_checkpoint(
        stages, policies, tmp_path, seeds):
    """Must-show (H4, H3): the tiny quickstart interrupted (SIGINT) at epoch 14 of 20 of its
    latent policy, after the evaluation and checkpoint of epoch 10, and rerun: training resumes
    at epoch 10 (epochs 11-20 trained, epoch 10 not evaluated again), the epoch-10 rows of the
    first run are kept in the epoch curves, and each seed ends with 20 epochs trained. A third
    run of the finished folder evaluates nothing and keeps the same tables, timings and input
    hashes (H3). The tiny preset with one seed, and with its three seeds trained together."""
    cfg = dataclasses.replace(TINY, seeds=seeds)
    assert cfg.policy_train.checkpoint_every == 10 and cfg.policy_train.eval_every == 10
    out = tmp_path / "qs"
    with pytest.raises(Interrupt):
        pipeline.run_quickstart(cfg, out, log=interrupt_at("epoch 14/20"))
    assert policies == [("latent", 10)]
    seed0 = out / "policy_latent" / "seed0"
    assert sorted(p.name for p in (seed0 / "checkpoints").iterdir()) == ["10"]
    first = [r for r in map(json.loads, (seed0 / "episodes.jsonl").read_text().splitlines())]
    assert {r["epoch"] for r in first} == {10}

    lines = []
    pipeline.run_quickstart(cfg, out, log=lines.append)
    assert f"resumed {len(seeds)} seed(s) from their checkpoints at epoch 10" in lines
    assert policies == [("latent", 10), ("latent", 20), ("direct", 10), ("direct", 20)]
    latent = curves(out, "latent")
    assert sorted({r["epoch"] for r in latent}) == [10, 20]
    n = cfg.eval.episodes * len(cfg.noise_levels)
    assert len(latent) == 2 * len(cfg.seeds) * n
    # the epoch-10 rows are the first run's; the final params are those of 20 epochs
    assert [r["final_dist_m"] for r in latent if r["epoch"] == 10 and r["train_seed"] == 0] == [
        r["final_dist_m"] for r in first]
    assert [r["final_dist_m"] for r in latent if r["epoch"] == 20 and r["noise"] == 0] == \
        pytest.approx([0.2] * len(cfg.seeds) * cfg.eval.episodes)
    loss = read_csv(seed0 / "tables" / "policy_loss.csv")
    np.testing.assert_allclose([r["loss"] for r in loss], 1 / np.arange(1, 21), rtol=1e-6)

    files = ["policy_latent/tables/episodes.csv", "policy_direct/tables/episodes.csv",
             "eval/tables/episodes.csv", "eval/tables/aggregate.csv", "summary.json",
             "config.json"]
    before = {f: (out / f).read_text() for f in files}
    pipeline.run_quickstart(cfg, out, log=lambda s: None)
    assert len(policies) == 4  # nothing evaluated again
    assert {f: (out / f).read_text() for f in files} == before
    assert stages == {"prior": 1, "vae": 1, "demos": 1, "cover": 1}
