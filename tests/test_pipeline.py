import json
from pathlib import Path

import pytest

from tests.experiments_drivers import load_driver
from trajhf_rl import pipeline as pipeline_module

REPO = Path(__file__).resolve().parents[1]

TINY = [
    "data.mixture_scenes=24",
    "data.style_scenes=40",
    "data.normal_scenes=16",
    "data.workers=1",
    "pretrain.steps=6",
    "mine.reject_below=0.0",
    "reward_model.epochs=1",
    "finetune.iterations=2",
    "finetune.num_scenes=2",
    "finetune.group_size=2",
    "finetune.refresh_steps=1",
    "finetune.regularizer_scenes=2",
    "evaluate.k=2",
    "evaluate.max_scenes=4",
    "safety_rounds.rounds=1",
    "safety_rounds.episodes=1",
    "safety_rounds.duration_s=1.0",
    "safety_rounds.keep_passing=1.0",
    "safety_rounds.workers=1",
    "closed_loop.episodes=2",
    "closed_loop.duration_s=1.0",
    "closed_loop.workers=1",
    "threads=1",
]


def _recipe():
    return pipeline_module


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> tuple[Path, dict]:
    """One whole pipeline run with TINY settings (the defaults otherwise: parallel=true), shared by the
    tests that only read it: (its folder, its result)."""
    out = tmp_path_factory.mktemp("pipeline") / "run"
    return out, _recipe().run_pipeline(["style=aggressive", f"out={out}", *TINY])


def test_pipeline_end_to_end_and_resume(tiny_run):
    """The whole pipeline with tiny settings, then a rerun that redoes nothing."""
    out, res = tiny_run
    assert set(res["splits"]) == {"aggressive", "normal_future", "normal"}
    name = res["finetuned"]  # the row says what produced it (TINY has one refresh step; the selection
    # checks its 2 iterations and may keep the pretrained weights, and then the refresh did all the work), and
    # that the safety round's finetune did it
    assert name in {
        "DPGRPO + refresh + safety rounds (1)",
        "refresh only (DPGRPO's checkpoint selection kept the pretrained weights) + safety rounds (1)",
    }
    rd = out / "safety" / "round1"
    assert (rd / "finetune" / "model" / "config.json").is_file()
    card = json.loads((rd / "states" / "card.json").read_text())
    assert card["hard_states"]["kept"] == card["hard_states"]["collected"] == card["num_scenes"]  # keep_passing 1
    cfg = json.loads((rd / "finetune" / "config.resolved.json").read_text())
    assert cfg["online"]["extra_data"] == [str(rd / "states")] and cfg["safety"]["collision"] == 2.0
    for key in ("aggressive", "normal"):
        split = res["splits"][key]
        assert {"w/o FT", name} <= set(split) and 0 <= split[name]["boe_oracle"] <= 1
        assert 0 <= split[name]["boe_rm_judge"] <= 1
    # the style scenes scored against their normal counterfactual future: other figures, no BOE (the judges
    # score the target style, which this future is not)
    nf, st = res["splits"]["normal_future"], res["splits"]["aggressive"]
    assert "boe_oracle" not in nf[name] and nf["w/o FT"]["min_ade"] != st["w/o FT"]["min_ade"]
    assert "normal-future" in (out / "report" / "results.md").read_text()
    assert (out / "report" / "results.md").read_text().startswith("# TrajHF pipeline")
    assert (out / "report" / "learning_curves.png").is_file() and "learning_curves.png" in (
        out / "report" / "results.md"
    ).read_text()
    # the closed loop: both planners on the same 2 episodes, the finetuned one's style oracle against w/o FT
    cl = res["closed_loop"]
    sel = f"{name} + safety selection"
    assert set(cl["planners"]) == {"w/o FT", name, sel} and cl["style"]["baseline"] == "w/o FT"
    assert cl["planners"][sel]["safety_select"] and not cl["planners"][name]["safety_select"]
    assert cl["style"]["oracle"][name]["target"] == "aggressive" and cl["style"]["oracle"][name]["episodes"] == 2
    md = (out / "report" / "results.md").read_text()
    assert "## Closed loop (highway, 2 episodes of 1 s" in md and "Closed-loop style oracle" in md
    assert (out / "report" / "closed_loop.json").is_file() and (out / "report" / cl["plot"]).is_file()
    again = _recipe().run_pipeline(["style=aggressive", f"out={out}", *TINY])
    assert all(v == "kept" for v in again["stages"].values())
    assert json.loads((out / "report" / "results.json").read_text())["style"] == "aggressive"


def test_parallel_stages_give_the_results_of_one_by_one(tiny_run, tmp_path):
    """parallel=true runs the style/normal splits beside pretraining and the judge beside the reward model
    and finetuning, each in its own process: the same numbers as running the stages one after another."""
    res = {"true": tiny_run[1]}
    res["false"] = _recipe().run_pipeline(["style=aggressive", f"out={tmp_path / 'false'}", *TINY, "parallel=false"])
    assert res["true"]["splits"] == res["false"]["splits"]
    assert res["true"]["stages"]["judge_model"].endswith("(beside)")
    assert res["true"]["stages"]["data_splits"].endswith("(beside)") and "data_splits" not in res["false"]["stages"]
    # until stops after a stage, with the stages started beside it finished (not killed)
    out = tmp_path / "until"
    stopped = _recipe().run_pipeline(["style=aggressive", f"out={out}", *TINY, "until=pretrain"])
    assert stopped["until"] == "pretrain"
    assert (out / "data" / "done").exists() and (out / "data" / "normal" / "card.json").exists()
    assert not (out / "dp").exists()


def test_a_failed_stage_beside_names_itself(tmp_path):
    import os

    pipeline = pipeline_module
    log: dict = {}
    side = pipeline._Beside("judge_model", tmp_path / "done", os.remove, (str(tmp_path / "missing"),), {}, log)
    with pytest.raises(RuntimeError, match="pipeline stage judge_model .* failed with exit code 1"):
        side.join()
    assert "judge_model" not in log


def test_pipeline_forwards_whole_stage_sections(tmp_path):
    """Any key of a stage's recipe passes through its pipeline section (and device/amp/logger/progress
    reach every training stage); the finetuned row is named after its objective."""
    out = tmp_path / "run"
    extra = [
        "finetune.objective=ppo",
        "finetune.refresh_steps=0",
        "device=cpu",
        "logger=csv",
        "progress=false",
        "pretrain.train.lr=5.0e-4",
        "pretrain.batch_size=8",
        "reward_model.autoencoder.epochs=2",
        "judge_model.lr=2.0e-3",
    ]
    res = _recipe().run_pipeline(["style=aggressive", f"out={out}", *TINY, *extra])
    assert res["finetuned"].startswith("PPO") and res["finetuned"] in res["splits"]["aggressive"]
    assert res["objective"] == "ppo"
    pre = json.loads((out / "pretrain" / "config.resolved.json").read_text())
    assert pre["train"]["lr"] == 5.0e-4 and pre["train"]["batch_size"] == 8 and pre["progress"] is False
    rm = json.loads((out / "reward_model" / "config.resolved.json").read_text())
    judge = json.loads((out / "judge_model" / "config.resolved.json").read_text())
    assert rm["autoencoder"]["epochs"] == 2 and judge["autoencoder"]["epochs"] == 2  # the judge inherits
    assert judge["reward_model"]["lr"] == 2.0e-3 and rm["reward_model"]["lr"] != 2.0e-3
    ft = json.loads((out / "finetune" / "config.resolved.json").read_text())
    assert ft["objective"] == "ppo" and ft["logger"] == "csv" and ft["device"] == "cpu"
    with pytest.raises(ValueError, match="bogus: not a key of the pretrain config"):
        _recipe().run_pipeline(["style=aggressive", f"out={tmp_path / 'b'}", *TINY, "pretrain.bogus=1"])


def test_experiment_script_tables_intervals_and_resume(tiny_run, tmp_path, monkeypatch):
    """Two seeds of SL and RL alone plus an ablation on a tiny pipeline folder; a changed job reruns."""
    base = tiny_run[0]
    out = tmp_path / "exp"
    args = [
        f"styles={{aggressive: {base}}}",
        f"out={out}",
        f"docs={tmp_path / 'results.md'}",
        "seeds=2",
        "workers=2",
        "rows={rl_alone: {name: RL alone}, sl: {name: SL, objective: sl, set: {offline.steps: 2}}, "
        "rl_nofloor: {name: RL no floor, set: {grpo.adv_std_floor: 0.0}}, rl_last: {name: RL last, last_of: rl_alone}, "
        "rl_rounds: {name: RL rounds, after: rl_alone, seeds: 1, "
        "rounds: {rounds: 1, episodes: 1, keep_passing: 1.0, duration_s: 1.0}}}",
        "rl.online.iterations=2",
        "rl.online.num_scenes=2",
        "rl.online.group_size=2",
        "rl.grpo.regularizer_scenes=2",
        "ablations={floor: {base: rl_alone, plot: floor, points: {'0.05': {grpo.adv_std_floor: 0.05}, "
        "'0': {grpo.adv_std_floor: 0.0}}}}",
        "dpo_beta_sweep={style: aggressive, values: [5.0]}",
        "evaluate.k=2",
        "evaluate.max_scenes=4",
        "closed_loop.rows=[rl_alone, sl, rl_last, rl_rounds, ppo]",  # ppo: not a row here, left out
        "closed_loop.safety_select=[wo_ft, rl_alone]",
        "closed_loop.seeds={sl: 1}",  # SL drives its first seed only
        "closed_loop.episodes=2",
        "closed_loop.duration_s=1.0",
    ]
    exp = load_driver("results")
    res = exp.main(args)
    cl = res["closed_loop"]["aggressive"]["highway"]
    assert set(cl["groups"]) == {"rl_alone", "sl", "rl_last", "rl_rounds", "wo_ft+select", "rl_alone+select"}
    assert len(cl["groups"]["rl_alone"]) == len(cl["groups"]["rl_alone+select"]) == 2
    assert cl["groups"]["sl"] == ["SL seed0"]
    assert set(cl["planners"]) == {"w/o FT", *[n for g in cl["groups"].values() for n in g]}
    sel = cl["planners"]["RL alone + safety selection seed1"]
    assert sel["safety_select"] and sel["checkpoint"] == cl["planners"]["RL alone seed1"]["checkpoint"]
    assert (
        cl["planners"]["w/o FT + safety selection"]["safety_select"] and not cl["planners"]["w/o FT"]["safety_select"]
    )
    # the rounds row: one safety round on rl_alone's seed-0 run, its last round's model evaluated as a run's
    rr = out / "runs" / "aggressive" / "rl_rounds" / "seed0"
    assert (rr / "model").resolve() == (rr / "rounds" / "round1" / "finetune" / "model").resolve()
    rcfg = json.loads((rr / "rounds" / "round1" / "finetune" / "config.resolved.json").read_text())
    base_cfg = json.loads((out / "runs" / "aggressive" / "rl_alone" / "seed0" / "config.resolved.json").read_text())
    assert rcfg["online"]["extra_data"] == [str(rr / "rounds" / "round1" / "states")]
    assert rcfg["safety"]["collision"] == 2
    assert rcfg["grpo"]["alpha"] == base_cfg["grpo"]["alpha"] and rcfg["seed"] == base_cfg["seed"] == 0
    assert cl["planners"]["RL last seed0"]["checkpoint"].endswith("rl_alone/seed0/last_model")
    assert "toward_all" in cl["style"]["oracle"]["RL alone seed1"]
    rows = {k.split(" (")[0]: v for k, v in res["styles"]["aggressive"]["style"].items()}  # names: + the selection
    assert set(rows) == {"w/o FT", "SL", "RL alone", "RL no floor", "RL last", "RL rounds"}
    assert rows["RL rounds"]["min_ade"]["n"] == 1
    assert not any("rl_last" in k for k in res["finetune_seconds"])  # the last iterate of rl_alone's runs: no run
    assert rows["RL last"]["min_ade"]["n"] == 2 and "selected_iteration" not in rows["RL last"]
    assert 0.0 <= rows["RL alone"]["missed"]["mean"] <= 1.0  # the share of scenes every sample misses by > 1 m
    cell = rows["RL alone"]["min_ade"]
    assert cell["n"] == 2 and cell["ci95"] >= 0  # a mean and an interval over the two seeds
    assert 0 <= rows["SL"]["boe_oracle"]["mean"] <= 1
    b = rows["RL alone"]
    assert b["boe_oracle"]["mean"] == pytest.approx(b["boe_oracle_wins"]["mean"] + b["boe_oracle_ties"]["mean"])
    assert rows["RL alone"]["kl_ref"]["n"] == 2 and "kl_ref" not in rows["SL"]  # RL diagnostics, RL rows only
    # the checkpoint selection (experiment.yaml: every 10, here at 0 and the last of 2 iterations or steps)
    for r in ("RL alone", "SL"):
        assert rows[r]["selected_iteration"]["n"] == 2 and rows[r]["selected_iteration"]["mean"] in (0, 1, 2)
    cf = {k.split(" (")[0]: v for k, v in res["styles"]["aggressive"]["counterfactual"].items()}  # normal future
    assert cf["RL alone"]["min_ade"]["n"] == 2 and "boe_oracle" not in cf["RL alone"]
    assert cf["w/o FT"]["min_ade"]["mean"] != rows["w/o FT"]["min_ade"]["mean"]
    points = res["ablations"]["floor"]["aggressive"]
    assert set(points) == {"0.05 (RL alone)", "0 (RL no floor)"}  # a point equal to a row is that row's job
    assert (out / "figures" / "ablation_floor_aggressive.png").is_file()  # a numeric ablation is plotted
    text = (tmp_path / "results.md").read_text()
    assert "Code version `" in text and "EM ADE" in text and "oracle wins" in text
    assert "### Ablation: floor (aggressive)" in text and "beta = 5.0" in text
    assert "### Closed loop (highway, 2 episodes of 1 s per planner)" in text and "| RL last | 2 |" in text
    assert "Each row is the mean over the seeds it drives" in text
    assert "| RL alone + safety selection | 2 |" in text and "| w/o FT + safety selection | 1 |" in text
    assert "1 safety rounds on the `RL alone` runs" in text
    assert (out / "figures" / "velocity_aggressive.png").is_file()
    again = exp.main(args)  # finished runs and evaluations are reused
    assert all(v == 0.0 for v in again["finetune_seconds"].values())
    again_rows = {k.split(" (")[0]: v for k, v in again["styles"]["aggressive"]["style"].items()}
    assert again_rows["SL"]["min_ade"] == rows["SL"]["min_ade"]
    changed = exp.main([*args, "dpo_beta_sweep={style: aggressive, values: [6.0]}"])  # one job's arguments changed
    ran = {k for k, v in changed["finetune_seconds"].items() if v > 0}
    assert len(ran) == 1 and "6.0" in next(iter(ran))  # that job runs again, the others are kept
    assert f"config hash `{changed['config_hash']}`" in (tmp_path / "results.md").read_text()
    assert changed["config_hash"] != again["config_hash"]
    # the code changed: every job reruns (a subset of the jobs above, which would otherwise be reused)
    few = [a for a in args if not a.startswith(("rows=", "ablations=", "dpo_beta_sweep=", "closed_loop."))]
    few += ["rows={rl_alone: {name: RL alone}}", "ablations={}", "dpo_beta_sweep=null", "closed_loop.rows=[]"]
    kept = exp.main(few)
    assert set(kept["finetune_seconds"]) and all(v == 0.0 for v in kept["finetune_seconds"].values())
    monkeypatch.setattr(exp, "code_key", lambda: "another-code-version")
    redone = exp.main(few)
    assert set(redone["finetune_seconds"]) == set(kept["finetune_seconds"])
    assert all(v > 0 for v in redone["finetune_seconds"].values())


# one seed of one RL-alone row with a tiny DPGRPO run: the experiments that check something else
ONE_TINY_RL_ROW = [
    "seeds=1",
    "workers=1",
    "rows={rl_alone: {name: RL alone}}",
    "rl.online.iterations=1",
    "rl.online.num_scenes=2",
    "rl.online.group_size=2",
    "rl.grpo.regularizer_scenes=2",
]


def test_experiment_data_scale_point_retrains_the_reward_model_on_the_same_share(tiny_run, tmp_path):
    """A point with retrain_reward_model trains its own reward model (the pipeline's recorded settings plus
    the point's), on that share of D_p's reward-model half, and its finetune is rewarded by it."""
    base = tiny_run[0]
    out = tmp_path / "exp"
    args = [
        f"styles={{aggressive: {base}}}",
        f"out={out}",
        *ONE_TINY_RL_ROW,
        "ablations={scale: {base: rl_alone, points: {'0.5': {data_fraction: 0.5, retrain_reward_model: "
        "{data_fraction: 0.5}}, '1.0': {}}}}",
        "dpo_beta_sweep=null",
        "closed_loop.rows=[]",  # the experiment's default closed loop (50 episodes of 20 s) is not what this checks
        "evaluate.k=2",
        "evaluate.max_scenes=4",
    ]
    exp = load_driver("results")
    res = exp.main(args)
    rm_dirs = list((out / "reward_models" / "aggressive").iterdir())
    assert len(rm_dirs) == 1
    rm_cfg = json.loads((rm_dirs[0] / "config.resolved.json").read_text())
    pipe_cfg = json.loads((base / "reward_model" / "config.resolved.json").read_text())
    assert rm_cfg["data_fraction"] == 0.5 and rm_cfg["reward_model"] == pipe_cfg["reward_model"]
    assert Path(rm_cfg["dp"]) == base / "dp_rm" and Path(rm_cfg["planner"]) == base / "pretrain" / "model"
    ours = json.loads((rm_dirs[0] / "results.json").read_text())["pairs"]
    full = json.loads((base / "reward_model" / "results.json").read_text())["pairs"]
    assert ours["train"] < full["train"] and ours["test"] == full["test"]  # half the train scenes, the same test
    ft = json.loads((out / "runs" / "aggressive" / "scale-0.5" / "seed0" / "config.resolved.json").read_text())
    assert Path(ft["reward_model"]) == rm_dirs[0] / "model" and ft["data_fraction"] == 0.5
    assert set(res["ablations"]["scale"]["aggressive"]) == {"0.5", "1.0 (RL alone)"}
    text = (out / "results.md").read_text()
    assert "0.5: retrained" in text and f"| {ours['train']} | {ours['test']} |" in text
    again = exp.main(args)  # the reward model is reused like the finetunes
    assert all(v == 0.0 for v in again["finetune_seconds"].values())


def test_experiment_inputs_fingerprint_follows_the_pipeline_folder(tmp_path):
    exp = load_driver("results")
    (tmp_path / "pretrain" / "model").mkdir(parents=True)
    (tmp_path / "pretrain" / "model" / "model.safetensors").write_bytes(b"weights a")
    a = exp.inputs_fingerprint.__wrapped__(str(tmp_path))
    (tmp_path / "pretrain" / "model" / "model.safetensors").write_bytes(b"weights b")  # generated again
    assert exp.inputs_fingerprint.__wrapped__(str(tmp_path)) != a


def test_pipeline_source_errors(tmp_path):
    import pytest

    with pytest.raises(ValueError, match="source must be one of commonroad, highway, got 'carla'"):
        _recipe().run_pipeline(["style=aggressive", f"out={tmp_path / 'a'}", "source=carla", *TINY])
    with pytest.raises(FileNotFoundError, match="commonroad_dir: .* is not a folder"):
        _recipe().run_pipeline(
            [
                "style=aggressive",
                f"out={tmp_path / 'b'}",
                "source=commonroad",
                f"commonroad_dir={tmp_path / 'none'}",
                *TINY,
            ]
        )


def test_commonroad_pipeline_pretrains_on_normal_driving(tmp_path, ngsim_dir):
    """The data stage of source=commonroad: the recordings, their normal driving as the pretraining
    set and normal split; a bad data.commonroad_pretrain is refused by name."""
    import json

    import pytest

    xml = tmp_path / "xml"
    xml.mkdir()
    (xml / "USA_US101-4_1_T-1.xml").symlink_to(ngsim_dir / "USA_US101-4_1_T-1.xml")
    common = ["style=aggressive", "source=commonroad", f"commonroad_dir={xml}", *TINY]
    with pytest.raises(ValueError, match=r"data.commonroad_pretrain='some': expected 'normal' \| 'all'"):
        _recipe().run_pipeline([f"out={tmp_path / 'bad'}", "data.commonroad_pretrain=some", *common])
    out = tmp_path / "p"
    _recipe().run_pipeline([f"out={out}", *common])
    card = json.loads((out / "data" / "normal" / "card.json").read_text())
    recorded = json.loads((out / "data" / "recorded" / "card.json").read_text())
    assert card["kind"] == "normal_driving" and card["counts"]["input"] == recorded["num_scenes"]
    assert 0 < card["num_scenes"] < recorded["num_scenes"]
    assert (out / "data" / "mixture").resolve() == (out / "data" / "normal").resolve()
    pre = json.loads((out / "pretrain" / "config.resolved.json").read_text())
    assert Path(pre["data"]).resolve() == (out / "data" / "normal").resolve()  # the planner learned normal driving
    dp = json.loads((out / "dp" / "card.json").read_text())
    assert dp["kind"] == "preference_scenes" and "[all]" in dp["mined_from"]  # the style: from every recording
    rm = json.loads((out / "reward_model" / "results.json").read_text())
    half = json.loads((out / "dp_rm" / "card.json").read_text())  # the reward model's half of D_p
    rl = json.loads((out / "dp_rl" / "card.json").read_text())
    assert half["num_scenes"] + rl["num_scenes"] == dp["num_scenes"]
    assert rm["pairs"]["test"] == 5 * half["splits"]["test"]  # reward_model.q.commonroad = 5 samples per scene


def test_finetune_section_is_forwarded_whole():
    """Bare grpo keys, sectioned and top-level recipe keys pass through; the normal dataset fills the
    regulariser's data; an unknown key is refused by name."""
    pipe = _recipe()
    out = pipe.finetune_overrides(
        {"lr": 3e-4, "refresh_steps": 5, "ppo": {"kl_coef": 0.2}, "objective": "ppo", "regularizer_scenes": 4},
        normal_data=Path("N"),
    )
    assert out == [
        "train.lr=0.0003",
        "refresh.steps=5",
        "ppo.kl_coef=0.2",
        "objective=ppo",
        "grpo.regularizer_scenes=4",
        "grpo.regularizer_data=N",
    ]
    with pytest.raises(ValueError, match="finetune.bogus: not a key"):
        pipe.finetune_overrides({"bogus": 1})


def test_style_file_settings_apply_under_the_command_line(tmp_path, monkeypatch):
    """A style file's ``finetune`` and ``reward_model`` sections set the pipeline's keys, except those given on
    the command line; a style without one changes nothing; a malformed section names the file."""
    pipe = _recipe()
    styles = tmp_path / "styles"
    styles.mkdir()
    base = (Path(__file__).resolve().parents[1] / "envs" / "styles" / "aggressive.yaml").read_text()
    base = "\n".join(line for line in base.splitlines() if not line.startswith(("finetune:", "  alpha:")))
    (styles / "mine.yaml").write_text(
        base.replace("name: aggressive", "name: mine")
        + "\nfinetune:\n  alpha: 0.7\nreward_model:\n  raw_negatives: true\n"
    )
    (styles / "plain.yaml").write_text(base.replace("name: aggressive", "name: plain"))
    (styles / "bad.yaml").write_text(base + "\nfinetune: [1, 2]\n")
    monkeypatch.setenv("TRAJHF_ENVS_DIR", str(tmp_path))
    cfg = {"style": "mine", "finetune": {"alpha": 0.1, "lr": 1e-4}, "reward_model": {"q": 3}}
    got = pipe.with_style_settings(cfg, [])
    assert got["finetune"] == {"alpha": 0.7, "lr": 1e-4}
    assert got["reward_model"] == {"q": 3, "raw_negatives": True}
    assert got["style_reward_model"] == {"raw_negatives": True}
    assert pipe.with_style_settings(cfg, ["reward_model.raw_negatives=false"])["reward_model"] == {"q": 3}
    assert pipe.with_style_settings(cfg, ["finetune.alpha=0.2"])["finetune"]["alpha"] == 0.1  # the user's wins
    assert pipe.with_style_settings({**cfg, "style": "plain"}, [])["finetune"]["alpha"] == 0.1
    with pytest.raises(ValueError, match=r"bad.yaml: field 'finetune' must be a mapping"):
        pipe.with_style_settings({**cfg, "style": "bad"}, [])


def test_report_names_a_row_the_selection_left_at_the_pretrained_weights():
    pipeline = pipeline_module
    checks = [
        {"iteration": 0, "style": 4.9, "normal": 0.10, "eligible": True},
        {"iteration": 10, "style": 1.7, "normal": 0.34, "eligible": False},
    ]
    kept = {"selected_iteration": 0, "normal_bound": 0.12, "checks": checks}
    moved = {"selected_iteration": 10, "normal_bound": 0.5, "checks": checks}
    assert pipeline.finetuned_name({"objective": "ppo", "selection": moved}) == "PPO"
    assert pipeline.finetuned_name({"objective": "ppo", "selection": kept}) == (
        "PPO (checkpoint selection kept the pretrained weights)"
    )
    assert pipeline.finetuned_name({"objective": "grpo", "refresh_steps": 50, "selection": kept}).startswith(
        "refresh only"
    )
    assert pipeline.finetuned_name({"objective": "grpo", "refresh_steps": 50, "selection": moved}) == "DPGRPO + refresh"
    line = pipeline.selection_line(kept)
    assert "exported the pretrained weights" in line and "1 of 2 checks within the bound" in line
    assert line.endswith("the best outside it: iteration 10, EM ADE 1.700 at 0.340.")
    assert pipeline.selection_line(moved).startswith("Checkpoint selection: exported iteration 10 of 10")
    assert pipeline.selection_line(None) is None


def test_an_unknown_safety_weight_fails_before_any_stage(tmp_path):
    out = tmp_path / "x"
    with pytest.raises(ValueError, match=r"safety_rounds.weights: unknown safety term\(s\) \['speed'\]"):
        _recipe().run_pipeline(["style=aggressive", f"out={out}", "safety_rounds.weights={speed: 1}"])
    assert not out.exists()


def test_experiment_styles_run_apart_merge_through_records(tiny_run, tmp_path, monkeypatch):
    """Two styles run in two invocations (run_styles) report together through the first one's record;
    a record of other code or another config, or a missing one, is refused before anything runs."""
    base = tiny_run[0]
    rec = tmp_path / "records"
    common = [
        f"styles={{aggressive: {base}, aggressive@b: {{folder: {base}, style: aggressive}}}}",
        f"records={rec}",
        *ONE_TINY_RL_ROW,
        "ablations={}",
        "dpo_beta_sweep=null",
        "closed_loop.rows=[rl_alone]",
        "closed_loop.safety_select=[]",
        "closed_loop.episodes=1",
        "closed_loop.duration_s=1.0",
        "evaluate.k=2",
        "evaluate.max_scenes=4",
    ]
    exp = load_driver("results")
    with pytest.raises(ValueError, match=r"run_styles: \['sporty'\] are not among styles"):
        exp.main([*common, f"out={tmp_path / 'x'}", "run_styles=[sporty]"])
    # the first style alone: the other has no record yet, so the report leaves it out and says so
    first = exp.main(
        [*common, f"out={tmp_path / 'a'}", "run_styles=[aggressive]", "styles.aggressive@b.folder=/nowhere"]
    )
    assert set(first["styles"]) == {"aggressive"} and first["closed_loop"]["aggressive"]["highway"]["planners"]
    assert "no record yet, so not in this report: aggressive@b" in (tmp_path / "a" / "results.md").read_text()
    record = json.loads((rec / "aggressive.json").read_text())
    assert record["config_hash"] == first["config_hash"] and {e["tag"] for e in record["evals"]} == {
        "wo_ft",
        "rl_alone",
    }
    docs = tmp_path / "results.md"
    both = exp.main([*common, f"out={tmp_path / 'b'}", "run_styles=[aggressive@b]", f"docs={docs}"])
    assert both["config_hash"] == first["config_hash"]  # where things go is not what is measured
    same = lambda a, b: json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)  # noqa: E731 (NaN intervals)
    assert same(both["styles"]["aggressive"], first["styles"]["aggressive"])  # the record's figures, as measured
    assert same(both["closed_loop"]["aggressive"], first["closed_loop"]["aggressive"])
    assert set(both["styles"]) == {"aggressive", "aggressive@b"}
    assert (
        "aggressive/rl_alone/seed0" in both["finetune_seconds"]
        and "aggressive@b/rl_alone/seed0" in both["finetune_seconds"]
    )
    text = docs.read_text()
    assert "the aggressive style's from its record" in text and "## aggressive@b" in text
    assert text.count("### Closed loop (highway") == 2
    with pytest.raises(ValueError, match="config_hash is .* a report mixes no code versions or configs"):
        exp.main([*common, f"out={tmp_path / 'b'}", "run_styles=[aggressive@b]", "evaluate.k=3"])
    monkeypatch.setattr(exp, "code_key", lambda: "another-code-version")
    with pytest.raises(ValueError, match="code_key is .*'another-code-version'"):
        exp.main([*common, f"out={tmp_path / 'b'}", "run_styles=[aggressive@b]"])


def test_a_run_folder_is_not_resumed_with_another_config(tmp_path):
    """The first run records its config in OUT/pipeline.json; a later run into the same folder with other
    stage settings (another preset, say) is refused naming the keys, unless force_resume; the keys of how
    it runs or reports (threads, until, evaluate, ...) may change."""
    cfg = pipeline_module.effective_config(["style=aggressive", f"out={tmp_path}", "preset=fast"])
    pipeline_module.check_resume(tmp_path, cfg)
    assert json.loads((tmp_path / "pipeline.json").read_text())["preset"] == "fast"
    again = pipeline_module.effective_config(["style=aggressive", f"out={tmp_path}", "preset=fast", "until=pretrain"])
    pipeline_module.check_resume(tmp_path, {**again, "threads": 1, "evaluate": {"k": 4}})
    full = pipeline_module.effective_config(["style=aggressive", f"out={tmp_path}", "preset=full"])
    with pytest.raises(ValueError, match=r"another config \(data.mixture_scenes \(1200 -> 3000\).*force_resume=true"):
        pipeline_module.check_resume(tmp_path, full)
    pipeline_module.check_resume(tmp_path, {**full, "force_resume": True})
