"""`dexjax` for a newcomer (issue 13, items 5, 10, 11): a trained policy keeps its task and
`dexjax evaluate` runs it; one noise setting; no mistyped path is created; errors are one line
(exit 2: bad command line, 1: failed run; --debug: the traceback); paths are checked before any
work; every config flag shows its docstring help, its default and its choices."""

import argparse
import functools
import json
import os
import re
import subprocess
import sys

import jax
import jax.numpy as jnp
import pytest

from dexjax import pipeline, presets, study
from dexjax.cli import build_parser, main
from dexjax.commands.evaluate import one_noise
from dexjax.configs import UsageError, load_json, to_dict
from dexjax.models.policy import PolicyConfig, init_policy
from dexjax.results import ResultsDir
from dexjax.sim.demos import read_index, task_config
from dexjax.sim.task import EnvConfig
from dexjax.train import policy_checkpoint
from dexjax.train.policy_checkpoint import TrainState, save_policy
from dexjax.train.policy_config import PolicyTrainConfig
from dexjax.train.policy_data import Normalizer
from dexjax.train.policy_loop import make_optimizer

# A policy small enough to save and evaluate in seconds; zero weights: every chunk is the mean.
PCFG = PolicyConfig(head="direct", past_len=3, shift=2, chunk_len=6, execute=2, d_model=16,
                    heads=2, ff=16, enc_layers=1, dropout=0.0, chunk_frame="absolute")


def save_zero_policy(directory) -> None:
    cfg = PolicyTrainConfig(policy=PCFG, epochs=1)
    shapes = jax.eval_shape(functools.partial(init_policy, PCFG), jax.random.PRNGKey(0))
    params = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)
    d = PCFG.object_dim
    action = jnp.zeros(25).at[jnp.array([19, 23])].set(1.0)  # rot6d of the identity
    norm = Normalizer(action, jnp.ones(25), action, jnp.ones(25), jnp.zeros(d), jnp.ones(d))
    state = TrainState(params, make_optimizer(cfg).init(params), jnp.int32(0), jnp.int32(1))
    save_policy(directory, state, norm, cfg)


def demos_folder(path, goal, episode_len=4):
    """A demos folder as far as its task goes: index.json with the task make_demos records."""
    path.mkdir(parents=True)
    task = EnvConfig(goal_pos=goal, episode_len=episode_len)
    (path / "index.json").write_text(json.dumps({"fps": 30.0, "demos": [], "task": to_dict(task)}))
    return path


class Stop(Exception):
    """Ends a pipeline run at its training step."""


def trained_by_the_pipeline(out, env_cfg, monkeypatch):
    """A policy folder as dexjax.study.train_and_evaluate leaves it for the task ``env_cfg``
    (training replaced by saving a zero-weight policy; no evaluation conditions)."""
    def train(tcfg, demos, vae, seeds, out_dirs, eval_stacked, log):
        save_zero_policy(ResultsDir(out_dirs[0]).checkpoint_dir)
        raise Stop  # the folder as training leaves it

    monkeypatch.setattr(study, "train_policies", train)
    prep = study.Prepared(vae_dir=out / "vae", demos=[], env_cfg=env_cfg)
    with pytest.raises(Stop):
        study.train_and_evaluate(presets.quickstart_config("tiny"), prep, "direct", (0,), 1, 1,
                                 (), [out], log=None)
    return out


def run(argv, capsys):
    """(exit code, stdout, stderr lines) of `dexjax argv`."""
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err.splitlines()


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    """Two demos folders whose tasks have different goals."""
    root = tmp_path_factory.mktemp("demos")
    return (demos_folder(root / "a", (0.45, 0.02, 0.078)),
            demos_folder(root / "b", (0.40, -0.03, 0.115), episode_len=3))


# -- item 5: the task travels with the policy; one noise setting; no path is created ---------


@pytest.mark.parametrize("entry", ["run_quickstart", "train_and_evaluate"])
def test_a_trained_policy_folder_holds_its_task(entry, demos, tmp_path, monkeypatch):
    task = task_config(read_index(demos[0]))
    prep = study.Prepared(vae_dir=tmp_path / "vae", demos=[], env_cfg=task)
    seen = {}

    def train_seeds(tcfg, demos, vae, seeds, out_dirs, eval_stacked, log):
        seen["task"] = load_json(EnvConfig, out_dirs[0] / "task.json")
        raise Stop

    monkeypatch.setattr(study, "train_policies", train_seeds)
    monkeypatch.setattr(pipeline, "prepare", lambda cfg, out, log, timings, inputs: prep)
    cfg = presets.quickstart_config("tiny")
    (tmp_path / "vae" / "checkpoints" / "1").mkdir(parents=True)  # the inputs the policy stage
    demos_folder(tmp_path / "qs" / "demos", task.goal_pos)  # hashes before it trains (issue 26)
    with pytest.raises(Stop):
        if entry == "run_quickstart":
            pipeline.run_quickstart(cfg, tmp_path / "qs", log=lambda s: None)
        else:
            study.train_and_evaluate(cfg, prep, "latent", (0,), 1, 1, (), [tmp_path / "p"],
                                     log=None)
    assert seen["task"] == task and task.goal_pos == (0.45, 0.02, 0.078)


def test_evaluate_runs_the_saved_task_unless_demos_are_given(demos, tmp_path, monkeypatch,
                                                             capsys):
    trained_on, other = (task_config(read_index(d)) for d in demos)
    policy = trained_by_the_pipeline(tmp_path / "policy", trained_on, monkeypatch)
    flags = ["--episodes", "1", "--backend", "c"]
    assert run(["evaluate", "--policy", policy, *flags, "--env.noise-scale", "0.5",
                "--out", tmp_path / "own"], capsys)[0] == 0
    assert run(["evaluate", "--policy", policy / "checkpoints", *flags, "--demos", demos[1],
                "--out", tmp_path / "other"], capsys)[0] == 0
    own = json.loads((tmp_path / "own" / "config.json").read_text())
    assert own["env"] == {**to_dict(trained_on), "noise_scale": 0.5}  # goal, start, length
    assert own["eval"]["noise"] == 0.5  # the noise used, recorded once and the same in both
    with_demos = json.loads((tmp_path / "other" / "config.json").read_text())
    assert with_demos["env"] == {**to_dict(other), "noise_scale": 1.0}


def test_evaluate_without_a_saved_task_or_demos_is_refused(tmp_path, capsys):
    save_zero_policy(tmp_path / "ckpt")  # a checkpoint that never went through the pipeline
    code, _, err = run(["evaluate", "--policy", tmp_path / "ckpt", "--episodes", "1"], capsys)
    assert code == 2 and len(err) == 1
    assert "no task.json" in err[0] and "--demos DIR" in err[0]


def test_one_noise_setting():
    assert one_noise(None, None, 1.0) == 1.0
    assert one_noise(0.5, None, 1.0) == one_noise(None, 0.5, 1.0) == one_noise(0.5, 0.5, 1.0)
    with pytest.raises(UsageError, match="--noise 0.5 and --env.noise-scale 1 disagree"):
        one_noise(0.5, 1.0, 1.0)


def test_conflicting_noise_flags_are_refused(tmp_path, capsys):
    code, _, err = run(["evaluate", "--policy", tmp_path, "--noise", "0.5",
                        "--env.noise-scale", "1.0"], capsys)
    assert code == 2 and len(err) == 1
    assert "--noise 0.5" in err[0] and "--env.noise-scale 1" in err[0]


def test_a_mistyped_policy_is_named_and_never_created(tmp_path, capsys):
    typo = tmp_path / "x" / "TYPO"
    code, _, err = run(["evaluate", "--policy", typo, "--demos", tmp_path], capsys)
    assert code == 2 and len(err) == 1 and f"{typo}: no such file or folder" in err[0]
    assert not (tmp_path / "x").exists()


# -- item 10: one-line errors, exit codes, --debug, output paths checked first -----------------


def test_a_failed_run_is_one_line_with_exit_code_1_and_debug_raises(tmp_path, capsys):
    code, _, err = run(["demos", "show", tmp_path], capsys)
    assert code == 1 and len(err) == 1
    assert err[0].startswith(f"dexjax: error: {tmp_path}: no index.json")
    assert "--debug" in err[0]
    with pytest.raises(ValueError, match="no index.json"):
        main(["--debug", "demos", "show", str(tmp_path)])


def test_the_program_prints_no_traceback(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "dexjax.cli", "demos", "show", str(tmp_path)],
                          capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    assert [ln for ln in proc.stderr.splitlines() if ln.startswith("dexjax:")] == [
        f"dexjax: error: {tmp_path}: no index.json; expected a folder written by make_demos "
        "(`dexjax --debug demos ...` shows the traceback)"]


@pytest.mark.parametrize("argv, message", [
    (["evaluate"], "the following arguments are required: --policy"),
    (["evaluate", "--policy", ".", "--episodes", "0"], "EvalConfig.episodes must be a positive"),
    (["quickstart", "--scale", "huge"], "invalid choice: 'huge'"),
    (["vae", "trian"], "invalid choice: 'trian'"),
])
def test_a_bad_command_line_is_one_line_with_exit_code_2(argv, message, capsys):
    code, out, err = run(argv, capsys)
    assert code == 2 and out == "" and len(err) == 1
    assert err[0].startswith("dexjax: error: ") and message in err[0]


@pytest.fixture
def no_work(monkeypatch):
    """The first step of each command's work fails loudly: a path error must come before it."""
    def work(*args, **kwargs):
        raise AssertionError("the work started")

    import dexjax.sim.demos
    import dexjax.sim.render

    monkeypatch.setattr(policy_checkpoint, "load_policy", work)
    monkeypatch.setattr(dexjax.sim.demos, "make_demos", work)
    monkeypatch.setattr(dexjax.sim.render, "render_pose", work)


@pytest.mark.parametrize("argv, message", [
    (["evaluate", "--policy", "{dir}", "--out", "{file}"], "{file} is an existing file"),
    (["demos", "make", "--out", "{file}/sub"], "{file}/sub: {file} is a file, not a folder"),
    (["render", "--out", "{dir}"], "{dir} is an existing folder; expected a file"),
])
def test_outputs_are_checked_before_the_work(argv, message, tmp_path, no_work, capsys):
    paths = {"dir": tmp_path, "file": tmp_path / "taken.txt"}
    paths["file"].write_text("")
    code, _, err = run([a.format(**paths) for a in argv], capsys)
    assert code == 2 and len(err) == 1 and message.format(**paths) in err[0]


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes anywhere")
def test_an_unwritable_output_is_refused(tmp_path, no_work, capsys):
    (tmp_path / "ro").mkdir(mode=0o500)
    code, _, err = run(["demos", "make", "--out", tmp_path / "ro" / "new"], capsys)
    assert code == 2 and f"{tmp_path / 'ro'} is not writable" in err[0]


# -- item 11: help of every flag, defaults, choices, the description --------------------------


def help_of(command, flag, capsys, monkeypatch) -> str:
    """What `dexjax <command> --help` prints for ``flag``: its line and the help below it."""
    monkeypatch.setenv("COLUMNS", "2000")  # no wrapping
    with pytest.raises(SystemExit) as stop:
        main(command + ["--help"])
    assert stop.value.code == 0
    text = capsys.readouterr().out
    block = re.search(rf"^  {re.escape(flag)}\b.*(?:\n {{3,}}.*)*", text, re.M).group(0)
    return " ".join(block.split())


def test_help_shows_the_docstring_defaults_and_choices(capsys, monkeypatch):
    gamma = help_of(["quickstart"], "--vae.gamma", capsys, monkeypatch)
    assert gamma.startswith("--vae.gamma VAE.GAMMA KL weight. A trade-off measured on")
    assert gamma.endswith("1e-3 is kept. (default: 0.001)")
    assert help_of(["quickstart"], "--scale", capsys, monkeypatch) == (
        "--scale {tiny,default,paper} the preset it started from (informational). "
        "(default: default)")
    steps = help_of(["quickstart"], "--vae-train.steps", capsys, monkeypatch)
    assert steps.endswith("optimiser steps in the whole run. (default: 3000)")  # --scale default's
    assert help_of(["render"], "--height", capsys, monkeypatch) == (
        "--height HEIGHT pixels. (default: 720)")  # from the entry "width, height: pixels."
    assert help_of(["evaluate"], "--backend", capsys, monkeypatch).startswith("--backend {mjx,c}")


def test_the_description_is_a_complete_sentence():
    description = build_parser().description
    assert description[0].isupper() and description.endswith(".") and "\n\n" not in description


def option_actions(parser, name="dexjax"):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub, p in action.choices.items():
                yield from option_actions(p, f"{name} {sub}")
        elif action.option_strings and action.dest != "help":
            yield name, action


def test_every_flag_has_its_help():
    undocumented = {"kl_warmup"}  # VAEConfig's docstring has no entry for it (dexjax/models/vae.py)
    missing = [(name, a.option_strings[0]) for name, a in option_actions(build_parser())
               if not a.help or (a.help.startswith("(default:")
                                 and a.dest.rsplit(".", 1)[-1] not in undocumented)]
    assert missing == []



def test_a_quickstart_folder_of_other_settings_is_refused_before_any_work(tmp_path):
    """Issue 13 item 1: rerunning into a finished folder with a changed setting refuses, naming
    the setting, instead of reusing the old stages under a rewritten config.json."""
    import dataclasses

    from dexjax.pipeline import run_quickstart
    from dexjax.presets import quickstart_config
    from dexjax.results import ResultsDir

    cfg = quickstart_config("tiny")
    ResultsDir(tmp_path).write_config(cfg, study="quickstart")
    before = (tmp_path / "config.json").read_text()
    gen = dataclasses.replace(cfg.prior.gen, num_sequences=48)
    changed = dataclasses.replace(cfg, prior=dataclasses.replace(cfg.prior, gen=gen))
    # L1 (issue 26): the recorded value is named as config.json's, not a checkpoint's
    with pytest.raises(ValueError, match=r"other settings \(prior.gen.num_sequences: "
                                         r"config.json 24 != requested 48"):
        run_quickstart(changed, tmp_path, log=lambda _: None)
    assert (tmp_path / "config.json").read_text() == before  # the record is not rewritten
    assert sorted(p.name for p in tmp_path.iterdir()) == ["config.json"]  # nothing was made


def test_a_resumed_quickstart_keeps_each_stages_own_timing(tmp_path):
    """summary.json of a resumed run: a stage skipped now keeps the time of the run that did it."""
    import json

    from dexjax.pipeline import _stage_timings

    assert _stage_timings(tmp_path) == {}
    (tmp_path / "summary.json").write_text(json.dumps({"prior_s": 12.5, "vae_s": 70.0,
                                                       "total_s": 82.5}))
    assert _stage_timings(tmp_path) == {"prior_s": 12.5, "vae_s": 70.0}


@pytest.mark.parametrize("flags, words", [
    (["--method", "paper", "--policy-train.lr", "0.001"], ["--policy-train.lr", "--method paper",
                                                            "1e-05"]),
    (["--method", "papr"], ["'papr'", "default", "paper"]),
])
def test_the_quickstart_refuses_a_method_word_it_cannot_honour(flags, words, tmp_path, capsys):
    code, _, err = run(["quickstart", *flags, "--out", tmp_path / "q"], capsys)
    assert code == 2 and len(err) == 1 and all(w in err[0] for w in words), err
    assert not (tmp_path / "q").exists()


# -- issue 26: results folders that stay true ---------------------------------------------------


def test_evaluate_refuses_an_out_that_holds_another_run(demos, tmp_path, capsys):
    """H2: `evaluate --out` a policy folder (its config.json and checkpoints) or a quickstart
    folder (config.json of the quickstart) is refused in one line before any episode runs; the
    folder keeps every file as it was."""
    policy = tmp_path / "policy"
    save_zero_policy(policy / "checkpoints")
    ResultsDir(policy).write_config(PolicyTrainConfig(policy=PCFG, epochs=1), study="policy")
    quick = tmp_path / "quick"
    ResultsDir(quick).write_config(presets.quickstart_config("tiny"), study="quickstart")
    (quick / "summary.json").write_text('{"vae_s": 70.0}\n')
    flags = ["evaluate", "--policy", policy, "--episodes", "1", "--backend", "c",
             "--demos", demos[0]]
    for out, held in ((policy, "'policy'"), (quick, "'quickstart'")):
        before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
        code, _, err = run([*flags, "--out", out], capsys)
        assert code == 1 and len(err) == 1, err
        assert f"{out} holds another run (config.json of a {held} run)" in err[0]
        assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    (policy / "config.json").unlink()  # checkpoints alone: a training run all the same
    code, _, err = run([*flags, "--out", policy], capsys)
    assert code == 1 and f"{policy} holds checkpoints/ (a training run)" in err[0]


def test_evaluate_into_an_earlier_evaluation_keeps_only_the_new_episodes(tmp_path,
                                                                          monkeypatch):
    """M5: an evaluation's --out reused by a second evaluation holds that evaluation's kept
    episodes alone (the first kept 2 at noise 0; the second keeps 1 at noise 1). The episodes
    are stood in for: each kept one is a file, as evaluate_c saves them."""
    import types

    from dexjax.evaluate import backends
    from dexjax.evaluate.metrics import episode_rows

    def episodes(policy, env_cfg, eval_cfg, config, rollout_dir=None, **extra):
        for i in range(eval_cfg.keep_rollouts):
            (rollout_dir / f"{config}_ep{i}.npz").parent.mkdir(parents=True, exist_ok=True)
            (rollout_dir / f"{config}_ep{i}.npz").write_bytes(b"episode")
        k = eval_cfg.episodes
        return episode_rows({"final_dist_m": [0.1] * k, "success": [False] * k,
                             "lifted": [False] * k, "nan": [False] * k}, config, 0,
                            noise=eval_cfg.noise, backend="c", real_robot=False, head="direct")

    monkeypatch.setattr(backends, "evaluate_policy", episodes)
    policy = types.SimpleNamespace(cfg=PolicyTrainConfig(policy=PCFG, epochs=1))
    out = tmp_path / "ev"
    for noise, kept, name in ((0.0, 2, "first"), (1.0, 1, "second")):
        ecfg = backends.EvalConfig(episodes=2, keep_rollouts=kept, noise=noise, backend="c")
        backends.run_evaluation(policy, EnvConfig(), ecfg, out, config=name)
    assert sorted(p.name for p in (out / "rollouts").iterdir()) == ["second_ep0.npz"]
    assert json.loads((out / "config.json").read_text())["eval"]["noise"] == 1.0


def test_evaluate_refuses_a_second_writer(demos, tmp_path, capsys):
    """M4: a second `evaluate` into the --out another process writes is refused in one line;
    the first one's files stay."""
    from dexjax.results import folder_lock

    policy = tmp_path / "policy"
    save_zero_policy(policy / "checkpoints")
    with folder_lock(tmp_path / "ev"):
        code, _, err = run(["evaluate", "--policy", policy, "--episodes", "1", "--backend", "c",
                            "--demos", demos[0], "--out", tmp_path / "ev"], capsys)
    assert code == 1 and len(err) == 1 and "is being written by another dexjax process" in err[0]
    assert sorted(p.name for p in (tmp_path / "ev").iterdir()) == [".dexjax.lock"]


def test_ctrl_c_is_one_line_and_exit_130(tmp_path, monkeypatch, capsys):
    """M1: Ctrl-C (KeyboardInterrupt) in a command prints one line saying how to resume, no
    traceback, and exits with 130."""
    def interrupted(cfg, out, log=print):
        raise KeyboardInterrupt

    monkeypatch.setattr(pipeline, "run_quickstart", interrupted)
    code, _, err = run(["quickstart", "--scale", "tiny", "--out", tmp_path / "q"], capsys)
    assert code == 130 and err == ["dexjax: interrupted; resume with the same command "
                                   "(`dexjax quickstart ...`)"]


class StoppedReceiver:
    """A glove receiver whose stream the user stops with Ctrl-C before any datagram."""

    def __init__(self, cfg):
        from dexjax.acquisition.glove_stream import PacketStats

        self.stats = PacketStats()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def samples(self, max_samples=None, timeout_s=None):
        raise KeyboardInterrupt
        yield


def test_listen_glove_stopped_by_ctrl_c_prints_its_stats(tmp_path, monkeypatch, capsys):
    """M1: Ctrl-C, how a user stops `record --listen-glove`, ends it with the stats line and the
    file written (exit 130), no traceback."""
    from dexjax.acquisition import glove_stream

    monkeypatch.setattr(glove_stream, "GloveReceiver", StoppedReceiver)
    code, out, err = run(["record", "--listen-glove", tmp_path / "g.jsonl"], capsys)
    assert code == 130 and err == ["stopped by Ctrl-C"]
    assert f"wrote {tmp_path / 'g.jsonl'}: 0 samples" in out and '"accepted": 0' in out
    assert (tmp_path / "g.jsonl").is_file()


def test_L1_listen_glove_refuses_an_unresolvable_host_before_listening(tmp_path, capsys):
    """L1: an unresolvable --host fails in one line naming the host, before "listening on"."""
    code, out, err = run(["record", "--listen-glove", tmp_path / "g.jsonl",
                          "--host", "no-such-host.invalid"], capsys)
    assert code == 2 and len(err) == 1 and "'no-such-host.invalid'" in err[0]
    assert "listening" not in out and not (tmp_path / "g.jsonl").exists()


def test_listen_glove_refuses_an_existing_recording(tmp_path, monkeypatch, capsys):
    """M9: `record --listen-glove FILE` never empties an existing FILE: refused in one line
    before listening, unless --overwrite."""
    from dexjax.acquisition import glove_stream

    monkeypatch.setattr(glove_stream, "GloveReceiver", StoppedReceiver)
    path = tmp_path / "g.jsonl"
    path.write_text("the old recording\n")
    code, out, err = run(["record", "--listen-glove", path], capsys)
    assert code == 2 and len(err) == 1 and "the file exists" in err[0] and "--overwrite" in err[0]
    assert path.read_text() == "the old recording\n" and "listening" not in out
    assert run(["record", "--listen-glove", path, "--overwrite"], capsys)[0] == 130
    assert path.read_text() != "the old recording\n"


@pytest.mark.parametrize("flags, words", [
    (["--noise-levels", "-1"], ["noise_levels is (-1.0,)", "finite factors >= 0"]),
    (["--noise-levels", "0", "nan"], ["noise_levels is (0.0, nan)", "finite factors >= 0"]),
    (["--seeds", "-1"], ["seeds is (-1,)", "ints >= 0"]),
])
def test_quickstart_checks_its_settings_before_any_work(flags, words, tmp_path, capsys):
    """M6 (in part): a negative or NaN noise level, a negative seed, refused in one line before
    the results folder exists (so no bad value ever sits in its config.json)."""
    code, _, err = run(["quickstart", "--scale", "tiny", *flags, "--out", tmp_path / "q"], capsys)
    assert code == 2 and len(err) == 1 and all(w in err[0] for w in words), err
    assert not (tmp_path / "q").exists()


@pytest.mark.parametrize("flag, field", [
    ("prior.gen.pose-noise-deg", "GeneratorConfig.pose_noise_deg"),
    ("prior.gen.bone-jitter", "GeneratorConfig.bone_jitter"),
    ("prior.gen.wrist-range-m", "GeneratorConfig.wrist_range_m"),
    ("prior.gen.wrist-rot-deg", "GeneratorConfig.wrist_rot_deg"),
    ("demos.demonstrator.pre-insert-dy", "DemonstratorConfig.pre_insert_dy"),
    ("demos.demonstrator.lift-height", "DemonstratorConfig.lift_height"),
    ("demos.demonstrator.retreat-height", "DemonstratorConfig.retreat_height"),
])
def test_quickstart_refuses_a_nan_setting_before_any_work(flag, field, tmp_path, capsys):
    """M6: each float field that took NaN is refused in one line naming the field and the value,
    before the results folder exists."""
    code, _, err = run(["quickstart", "--scale", "tiny", f"--{flag}", "nan",
                        "--out", tmp_path / "q"], capsys)
    assert code == 2 and len(err) == 1 and f"{field} is nan; expected a finite" in err[0], err
    assert not (tmp_path / "q").exists()


@pytest.mark.parametrize("argv, words", [
    (["record", "--listen-glove", "{tmp}/g.jsonl", "--seconds", "-5"],
     "argument --seconds: '-5': expected a finite number > 0"),
    (["record", "--listen-glove", "{tmp}/g.jsonl", "--seconds", "nan"],
     "argument --seconds: 'nan': expected a finite number > 0"),
    (["record", "--video", "{tmp}", "--camera", "{tmp}", "--out", "{tmp}/m.npz", "--video-fps",
      "0"], "argument --video-fps: '0': expected a finite number > 0"),
    (["vae", "train", "--prior", "{tmp}", "--out", "{tmp}/vae", "--stop-after", "-1"],
     "argument --stop-after: '-1': expected an int >= 0"),
    (["quickstart", "--scale", "tiny", "--eval.keep-rollouts", "-1", "--out", "{tmp}/q"],
     "EvalConfig.keep_rollouts must be an int >= 0, got -1"),
])
def test_L1_L2_bad_numbers_are_refused_naming_the_flag(argv, words, tmp_path, capsys):
    """L1, L2: a negative or NaN duration, a zero video rate, a negative --stop-after or
    --eval.keep-rollouts are refused in one line naming the flag and value (not an internal
    object: LineProgress, KalmanConfig.out_fps), before anything is written or listened to."""
    code, out, err = run([a.format(tmp=tmp_path) for a in argv], capsys)
    assert code == 2 and len(err) == 1 and words in err[0], err
    assert "listening" not in out and sorted(p.name for p in tmp_path.iterdir()) == []


def test_L3_evaluate_accepts_a_step_folder_as_policy(tmp_path, monkeypatch, capsys):
    """L3: `evaluate --policy P/checkpoints/20` loads step 20 of P's checkpoints (not the
    latest) and finds the task saved in P."""
    from dexjax.commands import evaluate as evaluate_command

    step = tmp_path / "P" / "checkpoints" / "20"
    step.mkdir(parents=True)
    (tmp_path / "P" / "task.json").write_text("{}")
    calls = []

    def load(path, step=None):
        calls.append((path, step))
        raise Stop

    monkeypatch.setattr(policy_checkpoint, "load_policy", load)
    code, _, err = run(["evaluate", "--policy", step], capsys)
    assert code == 1 and calls == [(str(step.parent), 20)], (calls, err)
    assert evaluate_command.saved_task(step.parent) == tmp_path / "P" / "task.json"


def test_L9_demos_show_refuses_a_folder_missing_a_demo_file(tmp_path, capsys):
    """L9: `demos show` of a folder whose index lists demo_001.npz, which is gone, says so in
    one line (exit 1) instead of printing the index's "2/2 passed validation"."""
    records = [{"name": f"demo_{i:03d}", "file": f"demo_{i:03d}.npz", "passed": True,
                "success": True, "frames": 10, "raw_frames": 10, "replay_error": 0.001,
                "final_dist_goal": 0.01, "lifted": True, "reason": ""} for i in range(2)]
    (tmp_path / "index.json").write_text(json.dumps({
        "demos": records, "num_passed": 2, "num_demos": 2, "num_success": 2,
        "goal": [0.4, 0.0, 0.1], "reference": "demo_000"}))
    (tmp_path / "demo_000.npz").write_bytes(b"")
    code, out, err = run(["demos", "show", tmp_path], capsys)
    assert code == 1 and "passed validation" not in out and len(err) == 1
    assert (f"{tmp_path}: 1 of the 2 demo files its index.json lists are missing (demo_001.npz)"
            in err[0])
    (tmp_path / "demo_001.npz").write_bytes(b"")
    code, out, _ = run(["demos", "show", tmp_path], capsys)
    assert code == 0 and "2/2 passed validation" in out


@pytest.mark.parametrize("target", ["loop", "nowhere"])
def test_L4_an_out_that_is_a_symlink_loop_is_refused_before_the_work(target, tmp_path, no_work,
                                                                       capsys):
    """L4: `evaluate --out` a symlink loop (or a symlink to nothing) is refused when the
    command line is read, not after the episodes ran."""
    (tmp_path / "loop").symlink_to(tmp_path / target)
    code, _, err = run(["evaluate", "--policy", tmp_path, "--out", tmp_path / "loop"], capsys)
    assert code == 2 and len(err) == 1
    assert f"{tmp_path / 'loop'} is a symlink to nothing (broken, or a loop)" in err[0], err
