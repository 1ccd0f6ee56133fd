"""The studies' machinery (dexjax.study, experiments/noise_robustness.py and num_demos.py): method
words, refused flags, a folder that stays one study, and summary.json's keys for every method.

Training and the pipeline are replaced by synthetic episode rows (the statistics on them are
dexjax.stats', tested in test_stats.py); the real tiny study is what the README's command runs.
"""

from __future__ import annotations

import json

import pytest
from study_fakes import experiment, noise_robustness, num_demos, patch_study

from dexjax import schema as S
from dexjax.presets import PAPER_SETTINGS, apply_method, quickstart_config
from dexjax.results import ResultsDir
from dexjax.study import check_heads_alike, policy_train_config


@pytest.fixture
def fake_study(monkeypatch):
    """Both experiments with prepare and train_and_evaluate replaced; returns the calls made."""
    return patch_study(monkeypatch)


def test_noise_study_summary_has_every_key_for_both_methods(fake_study, tmp_path):
    out = tmp_path / "R"
    noise_robustness.main(["--scale", "tiny", "--methods", "default", "paper", "--out", str(out)])
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary) == {"default", "paper"}
    for method in ("default", "paper"):
        s = summary[method]
        for key in ("reduction", "noise_increase", "epochs_to_accuracy", "ci", "nan_episodes",
                    "vae"):
            assert key in s, (method, key)
        assert set(s["reduction"]) == {"noise0", "noise1"}
        assert set(s["reduction"]["noise1"]) == {"5", "10"}  # every evaluated epoch
        assert s["reduction"]["noise1"]["10"]["seeds"] == 2
        assert s["ci"] == "seed-level two-level bootstrap, 2 seeds"
        assert s["vae"]["held_out"][S.VAL_WRIST_DIST_MM] == 3.0 and "cover" in s["vae"]
    # each method trained both heads on its own settings, rows tagged with the method word
    methods = {(c[2][S.METHOD], c[1]) for c in fake_study}
    assert methods == {(m, h) for m in ("default", "paper") for h in ("latent", "direct")}
    paper_base = next(c[0] for c in fake_study if c[2][S.METHOD] == "paper")
    assert paper_base.policy_train.epoch_unit == "act" and paper_base.eval.blend == "none"
    config = json.loads((out / "config.json").read_text())
    assert config["methods"] == ["default", "paper"]
    assert config["method_settings"]["paper"]["policy_train.lr"] == 1e-5
    figures = sorted(p.name for p in (out / "figures").iterdir())
    assert figures == ["error_vs_epochs_default.png", "error_vs_epochs_paper.png"]


def test_demos_study_summary_per_number_of_demos(fake_study, tmp_path):
    out = tmp_path / "D"
    num_demos.main(["--scale", "tiny", "--methods", "paper", "--out", str(out)])
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["paper"]["by_num_demos"]) == {"2", "4"}
    assert "reduction" in summary["paper"]["by_num_demos"]["4"]


@pytest.mark.parametrize("flags, words", [
    (["--base.policy-train.epochs", "5"], ["--base.policy-train.epochs", "--epochs"]),
    (["--base.eval.noise", "0.5"], ["--base.eval.noise", "--noise-levels"]),
    (["--base.seeds", "3"], ["--base.seeds", "--seeds"]),
    (["--methods", "paper", "--base.policy-train.lr", "0.001"],
     ["--base.policy-train.lr", "--method paper", "1e-05"]),
    (["--methods", "default", "paper", "--base.policy-train.ema-decay", "0.99"],
     ["--base.policy-train.ema-decay", "--method paper", "0.0"]),
    (["--methods", "paper", "--base.policy-train.latent-reg", "0.1"],
     ["--base.policy-train.latent-reg 0.1", "--method paper", "0.0"]),
    (["--methods", "default", "paper", "--base.policy-train.latent-noise", "0.5"],
     ["--base.policy-train.latent-noise 0.5", "--method paper", "0.0"]),
    (["--methods", "default", "default"], ["distinct"]),
    (["--methods", "papr"], ["'papr'", "default", "paper"]),
])
def test_refused_flags_name_themselves_and_write_nothing(flags, words, fake_study, tmp_path,
                                                         capsys):
    out = tmp_path / "R"
    with pytest.raises(SystemExit) as e:
        noise_robustness.main(["--scale", "tiny", *flags, "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert e.value.code == 2 and all(w in err for w in words), err
    assert not out.exists() and not fake_study


def test_a_study_folder_refuses_other_settings_and_keeps_its_own(fake_study, tmp_path, capsys):
    out = tmp_path / "R"
    noise_robustness.main(["--scale", "tiny", "--out", str(out)])
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    for flags, word in ((["--methods", "paper"], "methods"),
                        (["--base.policy-train.epoch-unit", "act"], "epoch_unit"),
                        (["--base.policy-train.ema-decay", "0.9"], "ema_decay"),
                        (["--base.policy-train.latent-reg", "0.1"], "latent_reg")):
        with pytest.raises(SystemExit) as e:
            noise_robustness.main(["--scale", "tiny", *flags, "--out", str(out)])
        err = capsys.readouterr().err.strip().splitlines()[-1]
        assert e.value.code == 2 and "other settings" in err and word in err, err
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    noise_robustness.main(["--scale", "tiny", "--out", str(out)])  # the same settings resume


def test_the_paper_method_sets_what_it_records():
    cfg = apply_method(quickstart_config("tiny"), "paper")
    assert cfg.method == "paper"
    for path, value in PAPER_SETTINGS.items():
        obj = cfg
        for name in path.split("."):
            obj = getattr(obj, name)
        assert obj == value, path
    assert cfg.policy_train.policy.object_dim == 7 and cfg.vae.chunk_frame == "absolute"
    with pytest.raises(ValueError, match="'act'.*expected one of"):
        apply_method(quickstart_config("tiny"), "act")


def test_heads_trained_otherwise_are_refused(tmp_path):
    """Both heads of a study get the same budget, data, recipe, checkpoint rule and evaluation:
    the recorded settings of the two heads' policies may differ only in the head."""
    base = quickstart_config("tiny")
    folders = {h: tmp_path / h for h in ("latent", "direct")}
    for head, folder in folders.items():
        ResultsDir(folder).write_config(policy_train_config(base, head, 0, epochs=10),
                                        study="policy")
    check_heads_alike(folders)  # the same function made both: alike
    ResultsDir(folders["direct"]).write_config(
        policy_train_config(base, "direct", 0, epochs=10, lr=3e-4), study="policy")
    with pytest.raises(ValueError, match="latent and direct policies .* lr: "):
        check_heads_alike(folders)


def test_the_quickstart_table_is_in_cm_and_percent_with_its_intervals():
    from dexjax.pipeline import format_comparison

    row = {S.HEAD: "latent", S.NOISE: 1.0, S.FINAL_DIST: 0.0623, S.FINAL_DIST_LO: 0.05,
           S.FINAL_DIST_HI: 0.0704, S.SUCCESS_RATE: 0.3056, S.SUCCESS_RATE_LO: 0.18,
           S.SUCCESS_RATE_HI: 0.47, S.LIFTED_RATE: 0.88, S.LIFTED_RATE_LO: 0.73,
           S.LIFTED_RATE_HI: 0.95, S.EPISODES: 36, S.NAN_EPISODES: 1}
    text = format_comparison([row], seeds=3)
    line = text.splitlines()[1].split()
    assert line[:2] == ["latent", "1"]
    assert "6.2 [5.0, 7.0]" in text and "31 [18, 47]" in text and "88 [73, 95]" in text
    assert "36 (1)" in text and "3 training seeds" in text


candidates = experiment("candidates")


@pytest.mark.parametrize("name", sorted(candidates.CANDIDATES))
def test_every_candidate_reaches_both_heads(name, fake_study, tmp_path):
    """A candidate's flags (experiments/candidates.py) are accepted by the study and set, in the
    config both heads train with, the fields they name, to the values they give."""
    flags = candidates.CANDIDATES[name]
    noise_robustness.main(["--scale", "tiny", *flags, "--out", str(tmp_path / name)])
    given = dict(zip(flags[::2], flags[1::2]))
    heads = {c[1] for c in fake_study}
    assert heads == {"latent", "direct"}
    for base, head, _ in fake_study:
        tcfg = policy_train_config(base, head, 0)
        for flag, value in given.items():
            path = flag.removeprefix("--base.").replace("-", "_").split(".")
            obj = tcfg if path[0] == "policy_train" else base
            for part in path[1:] if path[0] == "policy_train" else path:
                obj = getattr(obj, part)
            assert str(obj) == value or float(obj) == float(value), (flag, obj)


def test_a_study_folder_recorded_before_a_field_existed_resumes(fake_study, tmp_path):
    """A config.json without a field added since (here vae_train.patience) resumes as that
    field's default; a recorded value other than the requested one is still refused."""
    out = tmp_path / "R"
    noise_robustness.main(["--scale", "tiny", "--out", str(out)])
    path = out / "config.json"
    record = json.loads(path.read_text())
    del record["base"]["vae_train"]["patience"]
    path.write_text(json.dumps(record))
    noise_robustness.main(["--scale", "tiny", "--out", str(out)])
    record["base"]["vae_train"]["patience"] = 3
    path.write_text(json.dumps(record))
    with pytest.raises(SystemExit):
        noise_robustness.main(["--scale", "tiny", "--out", str(out)])


def test_a_paper_study_ignores_base_fields_its_method_sets(fake_study, tmp_path):
    """A study of the paper method alone resumes when the base changed only in a field the method
    sets itself (here the base's EMA); a default-method study does not."""
    for methods, resumes in ((["paper"], True), (["default"], False)):
        out = tmp_path / methods[0]
        noise_robustness.main(["--scale", "tiny", "--methods", *methods, "--out", str(out)])
        path = out / "config.json"
        record = json.loads(path.read_text())
        record["base"]["policy_train"]["ema_decay"] = 0.5
        path.write_text(json.dumps(record))
        if resumes:
            noise_robustness.main(["--scale", "tiny", "--methods", *methods, "--out", str(out)])
        else:
            with pytest.raises(SystemExit):
                noise_robustness.main(["--scale", "tiny", "--methods", *methods, "--out",
                                       str(out)])


def test_latent_only_table_pairs_each_latent_head_with_the_reference_direct_head(tmp_path):
    """candidates.py latent: the synthetic latent head is 20% closer than the direct one, so
    every row's reduction is about +20%; the epochs are those every head evaluated, and the
    latent head's later epochs are listed apart."""
    from study_fakes import fake_rows

    from dexjax.evaluate.epoch_rows import write_rows

    def write(folder, head, epochs):
        for s in (0, 1):
            rows = fake_rows(head, (s,), epochs, 5, (0.0, 1.0), "default")
            write_rows(folder / "default" / f"policy_{head}_seed{s}" / "episodes.jsonl", rows)

    ref, root = tmp_path / "constant", tmp_path / "cands"
    write(ref, "latent", 10), write(ref, "direct", 10), write(root / "latent_reg", "latent", 15)
    lines = candidates.latent_only_table(root, ["latent_reg"], ref).splitlines()
    assert [ln.split(" | ")[0] for ln in lines[2:]] == ["| constant", "| latent_reg"]
    for ln in lines[2:]:
        cells = ln.split(" | ")
        assert cells[1] == "5, 10"
        assert 15 <= int(cells[5].split("%")[0]) <= 25, ln
    assert lines[3].split(" | ")[6].startswith("15: ")
