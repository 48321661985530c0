"""recipes/experiments/main_job.py: comparing two reports' figures."""

from __future__ import annotations

from . import load_driver


def test_compare_names_the_figures_that_differ_and_skips_timings():
    mod = load_driver("main_job")
    a = {"eval": {"min_ade": 0.5, "boe": 0.9}, "timings": {"pretrain_s": 12.0}, "n": 3, "ok": True}
    same = mod.compare(a, {**a, "timings": {"pretrain_s": 99.0}})
    assert same == ["- 3 figures in both reports; 0 differ."]
    moved = mod.compare({**a, "eval": {"min_ade": 0.6, "boe": 0.9}}, a)
    assert moved[0] == "- 3 figures in both reports; 1 differ." and "`eval.min_ade`: 0.5 -> 0.6" in moved[1]
    extra = mod.compare({**a, "new": 1.0}, a)
    assert extra[-1] == "- in one report only: `new`"


def test_the_embedded_report_names_its_images_instead_of_linking_them():
    mod = load_driver("main_job")
    got = mod.unlink_images("Plots: ![curves](learning_curves.png) end")
    assert got == "Plots: `OUT/report/learning_curves.png` end"
