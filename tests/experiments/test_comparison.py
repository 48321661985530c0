"""The comparison experiment (trajhf_rl.experiments.comparison, run by recipes/experiments/results.py) on
a tiny pipeline folder: tables with intervals over seeds, resume, reruns when a job or the code changes,
the retrained reward models of an ablation point, and styles run apart merged through records."""

import json
from pathlib import Path

import pytest

from tests.experiments_drivers import load_driver
from trajhf_rl.experiments import provenance

# the smallest experiment: one RL row, one seed, one RL iteration
ONE_TINY_RL_ROW = [
    "seeds=1",
    "workers=1",
    "rows={rl_alone: {name: RL alone}}",
    "rl.online.iterations=1",
    "rl.online.num_scenes=2",
    "rl.online.group_size=2",
    "rl.grpo.regularizer_scenes=2",
]


def results_main(argv):
    """The driver's main, as the command line runs it."""
    return load_driver("results").main(argv)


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
        "closed_loop.fallback=[rl_last]",  # and w/o FT with the braking fallback, added as its baseline
        "closed_loop.seeds={sl: 1}",  # SL drives its first seed only
        "closed_loop.episodes=2",
        "closed_loop.duration_s=1.0",
    ]
    res = results_main(args)
    cl = res["closed_loop"]["aggressive"]["highway"]
    assert set(cl["groups"]) == {
        *("rl_alone", "sl", "rl_last", "rl_rounds", "wo_ft+select", "rl_alone+select"),
        *("wo_ft+brake", "rl_last+brake"),
    }
    fb, fb_base = "RL last + safety selection (brake fallback) seed0", "w/o FT + safety selection (brake fallback)"
    assert cl["groups"]["rl_last+brake"] == [fb, fb.replace("seed0", "seed1")]
    assert cl["style"]["oracle"][fb]["baseline"] == fb_base  # the baseline driven the same way
    fb_cfg = json.loads((Path(cl["planners"][fb]["checkpoint"]) / "config.json").read_text())
    assert fb_cfg["inference"]["fallback"] == "brake" and fb_cfg["inference"]["safety_select"]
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
    shares = [b[f"boe_oracle_{k}"]["mean"] for k in ("wins", "losses", "ties")]
    assert sum(shares) == pytest.approx(1.0)  # every scene is a win, a loss or a tie
    assert 0.0 <= b["boe_oracle_sign_p"]["mean"] <= 1.0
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
    assert (
        "Written by `recipes/experiments/results.py` on " in text
        and "; code version `" in text
        and "EM ADE" in text
        and "oracle decisive wins" in text
        and "oracle wins / losses / ties" in text
    )
    assert "### Ablation: floor (aggressive)" in text and "beta = 5.0" in text
    assert "### Closed loop (highway, 2 episodes of 1 s per planner)" in text and "| RL last | w/o FT | 2 |" in text
    assert "Each row is the mean over the seeds it drives" in text
    assert "| RL alone + safety selection | w/o FT + safety selection | 2 |" in text
    assert "| w/o FT + safety selection | - | 1 |" in text
    assert f"| RL last + safety selection (brake fallback) | {fb_base} | 2 |" in text
    assert "1 safety rounds on the `RL alone` runs" in text
    assert (out / "figures" / "velocity_aggressive.png").is_file()
    again = results_main(args)  # finished runs and evaluations are reused
    assert all(v == 0.0 for v in again["finetune_seconds"].values())
    again_rows = {k.split(" (")[0]: v for k, v in again["styles"]["aggressive"]["style"].items()}
    assert again_rows["SL"]["min_ade"] == rows["SL"]["min_ade"]
    changed = results_main([*args, "dpo_beta_sweep={style: aggressive, values: [6.0]}"])  # one job's arguments changed
    ran = {k for k, v in changed["finetune_seconds"].items() if v > 0}
    assert len(ran) == 1 and "6.0" in next(iter(ran))  # that job runs again, the others are kept
    assert f"config hash `{changed['config_hash']}`" in (tmp_path / "results.md").read_text()
    assert changed["config_hash"] != again["config_hash"]
    # the code changed: every job reruns (a subset of the jobs above, which would otherwise be reused)
    few = [a for a in args if not a.startswith(("rows=", "ablations=", "dpo_beta_sweep=", "closed_loop."))]
    few += ["rows={rl_alone: {name: RL alone}}", "ablations={}", "dpo_beta_sweep=null", "closed_loop.rows=[]"]
    kept = results_main(few)
    assert set(kept["finetune_seconds"]) and all(v == 0.0 for v in kept["finetune_seconds"].values())
    monkeypatch.setattr(provenance, "code_key", lambda: "another-code-version")
    redone = results_main(few)
    assert set(redone["finetune_seconds"]) == set(kept["finetune_seconds"])
    assert all(v > 0 for v in redone["finetune_seconds"].values())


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
    res = results_main(args)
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
    again = results_main(args)  # the reward model is reused like the finetunes
    assert all(v == 0.0 for v in again["finetune_seconds"].values())


def test_experiment_inputs_fingerprint_follows_the_pipeline_folder(tmp_path):
    (tmp_path / "pretrain" / "model").mkdir(parents=True)
    (tmp_path / "pretrain" / "model" / "model.safetensors").write_bytes(b"weights a")
    a = provenance.inputs_fingerprint.__wrapped__(str(tmp_path))
    (tmp_path / "pretrain" / "model" / "model.safetensors").write_bytes(b"weights b")  # generated again
    assert provenance.inputs_fingerprint.__wrapped__(str(tmp_path)) != a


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
    with pytest.raises(ValueError, match=r"run_styles: \['sporty'\] are not among styles"):
        results_main([*common, f"out={tmp_path / 'x'}", "run_styles=[sporty]"])
    # the first style alone: the other has no record yet, so the report leaves it out and says so
    first = results_main(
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
    both = results_main([*common, f"out={tmp_path / 'b'}", "run_styles=[aggressive@b]", f"docs={docs}"])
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
        results_main([*common, f"out={tmp_path / 'b'}", "run_styles=[aggressive@b]", "evaluate.k=3"])
    monkeypatch.setattr(provenance, "code_key", lambda: "another-code-version")
    with pytest.raises(ValueError, match="code_key is .*'another-code-version'"):
        results_main([*common, f"out={tmp_path / 'b'}", "run_styles=[aggressive@b]"])


def test_recorded_driving_is_scored_without_a_normal_future_split(tiny_run, tmp_path):
    """A style split of recorded driving (its card's source is not highway) has no normal counterfactual
    future: the models are scored on the style and normal-episode splits, the report says why the
    normal-future table is missing and gives the normal-episode meanADE ratio instead."""
    import shutil

    from trajhf_rl.experiments.model_eval import recorded_split

    base = tmp_path / "recorded"
    shutil.copytree(tiny_run[0], base, symlinks=True)
    card = base / "data" / "aggressive" / "card.json"
    assert not recorded_split(card.parent)  # generated data: the normal future is scored
    meta = json.loads(card.read_text())
    card.write_text(json.dumps({**meta, "source": "commonroad"}))
    assert recorded_split(card.parent) and not recorded_split(tmp_path / "no-card")
    docs = tmp_path / "results.md"
    res = results_main(
        [
            f"styles={{aggressive@ngsim: {{folder: {base}, style: aggressive, source: ngsim}}}}",
            f"out={tmp_path / 'exp'}",
            f"docs={docs}",
            *ONE_TINY_RL_ROW,
            "ablations={}",
            "dpo_beta_sweep=null",
            "closed_loop.rows=[]",
            "closed_loop.safety_select=[]",
            "evaluate.k=2",
            "evaluate.max_scenes=4",
        ]
    )
    st = res["styles"]["aggressive@ngsim"]
    assert not any(st["counterfactual"].values())  # nothing scored on a future nobody drove
    rl = next(n for n in st["style"] if n.startswith("RL alone"))  # the name may say what the selection kept
    assert st["style"][rl]["mean_ade"]["n"] == 1 and st["normal"][rl]["mean_ade"]["n"] == 1
    text = docs.read_text()
    assert "there is no normal-future split" in text and "### normal-future" not in text
    assert "### normal-episode test split" in text
    line = next(t for t in text.splitlines() if t.startswith(f"- {rl} vs w/o FT"))
    assert "normal-future" not in line and "normal-episode minADE" in line and "meanADE" in line.split(";")[-2]
