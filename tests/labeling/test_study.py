import sqlite3
import threading

import pytest
import torch

from trajhf_rl.evaluation.boe import boe
from trajhf_rl.keys import PREF
from trajhf_rl.labeling.study import AnswerError, Study, StudyError, create_study

from .helpers import ANNOTATORS, N_SCENES, make_study


def queue(st: Study, token: str):
    who = st.annotator(token)
    out = []
    while (a := st.next_assignment(who[0])) is not None:
        out.append(a)
        st.record_answer(token, a.pair_id, "A")
    return out


def test_queues_are_per_annotator_and_blind(study):
    path, tokens = study
    st = Study(path)
    con = sqlite3.connect(path / "study.sqlite")
    assert con.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    rows = con.execute("SELECT annotator_id, item, a_is_model_1, colour_a, colour_b FROM assignments").fetchall()
    assert len(rows) == N_SCENES * len(ANNOTATORS)
    assert {r[2] for r in rows} == {0, 1}  # model 1 is shown as A in some pairs and as B in others
    assert all(r[3] != r[4] for r in rows)  # two different colours per pair
    orders = {tuple(r[1] for r in rows if r[0] == a) for a in {r[0] for r in rows}}
    assert len(orders) > 1  # random queue order per annotator
    seen = queue(st, tokens["ann1"])
    assert sorted(a.item for a in seen) == list(range(N_SCENES))
    assert st.progress(tokens["ann1"]) == (N_SCENES, N_SCENES)
    assert st.progress(tokens["ann2"]) == (0, N_SCENES)
    assert "token" not in (path / "study.json").read_text()


def test_judgement_resolves_the_blinding(study):
    path, tokens = study
    st = Study(path)
    for a in queue(st, tokens["ann1"]):  # always "A"
        assert st.judgements()["ann1"][a.item] == (1 if a.a_is_model_1 else -1)


def test_record_answer_errors(study):
    path, tokens = study
    st = Study(path)
    mine = st.next_assignment(st.annotator(tokens["ann1"])[0])
    theirs = st.next_assignment(st.annotator(tokens["ann2"])[0])
    cases = [
        ((tokens["ann1"], mine.pair_id, "maybe"), 400),
        (("not-a-token", mine.pair_id, "A"), 401),
        ((tokens["ann1"], theirs.pair_id, "A"), 403),
        ((tokens["ann1"], "0" * 24, "A"), 404),
    ]
    for args, status in cases:
        with pytest.raises(AnswerError) as e:
            st.record_answer(*args)
        assert e.value.status == status
    st.record_answer(tokens["ann1"], mine.pair_id, "tie")
    with pytest.raises(AnswerError, match="already answered") as e:
        st.record_answer(tokens["ann1"], mine.pair_id, "B")
    assert e.value.status == 409
    assert st.answer_count() == 1


def test_concurrent_writers_store_each_answer_once(study):
    path, tokens = study
    st = Study(path)
    errors, ok = [], []

    def annotate(name):
        who = st.annotator(tokens[name])
        con = st.connect()
        pairs = [r[0] for r in con.execute("SELECT pair_id FROM assignments WHERE annotator_id = ?", (who[0],))]
        con.close()
        for p in pairs + pairs:  # every pair twice: the second is a double submit
            try:
                st.record_answer(tokens[name], p, "B")
                ok.append(p)
            except AnswerError as e:
                errors.append(e.status)

    threads = [threading.Thread(target=annotate, args=(a,)) for a in ANNOTATORS]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(ok) == st.answer_count() == N_SCENES * len(ANNOTATORS)
    assert errors == [409] * (N_SCENES * len(ANNOTATORS))


def test_boe_uses_the_judge_code_and_export(study, tmp_path):
    path, tokens = study
    st = Study(path)
    queue(st, tokens["ann1"])
    who = st.annotator(tokens["ann2"])
    a = st.next_assignment(who[0])
    st.record_answer(tokens["ann2"], a.pair_id, "tie")
    res = st.boe()
    j1 = torch.tensor(list(st.judgements()["ann1"].values()))
    assert res["per_annotator"]["ann1"] == pytest.approx(boe(j1)["boe"])
    assert res["per_annotator"]["ann2"] == 1.0  # a tie counts as better-or-equal
    assert res["boe"] == pytest.approx((res["per_annotator"]["ann1"] + 1.0) / 2)
    assert res["answers"] == {"ann1": N_SCENES, "ann2": 1, "ann3": 0, "ann4": 0, "ann5": 0}
    n = st.export_pairs(tmp_path / "pairs")
    assert n == N_SCENES  # the tie is left out
    from tensordict import TensorDict

    pairs = TensorDict.load_memmap(tmp_path / "pairs")
    plans = st.plans
    for i, item in enumerate(sorted(st.judgements()["ann1"])):
        j = st.judgements()["ann1"][item]
        want = plans["plans_1"][item] if j > 0 else plans["plans_2"][item]
        torch.testing.assert_close(pairs.get(PREF.chosen)[i], want[..., :3])


def test_create_study_rejects_bad_input(tmp_path, highway_scenes):
    make_study(tmp_path / "s", highway_scenes)
    with pytest.raises(StudyError, match="already holds a study"):
        make_study(tmp_path / "s", highway_scenes)
    with pytest.raises(StudyError, match="annotators must be distinct"):
        make_study(tmp_path / "t", highway_scenes, annotators=["a", "a"])
    from trajhf_rl.data.schema import empty_scenes

    with pytest.raises(StudyError, match=r"plans_2: expected shape \[2, L, >=2\]"):
        create_study(
            tmp_path / "u",
            empty_scenes(2),
            torch.zeros(2, 8, 3),
            torch.zeros(3, 8, 3),
            models=({}, {}),
            style="aggressive",
            instruction="",
            annotators=["a"],
        )
    with pytest.raises(StudyError, match="not a study"):
        Study(tmp_path / "nothing")
