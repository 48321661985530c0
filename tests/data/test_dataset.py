import json

import pytest
import torch

from trajhf_rl.data.dataset import DatasetError, SceneDataset, split_by_recording, stack_scenes, write_dataset
from trajhf_rl.data.schema import SceneSchema, SchemaError, empty_scenes
from trajhf_rl.keys import SCENE


@pytest.fixture()
def written(tmp_path, highway_scenes):
    scenes, meta = highway_scenes
    td = stack_scenes(scenes, SceneSchema())
    out = tmp_path / "ds"
    card = write_dataset(out, td, schema=SceneSchema(), meta={**meta, "source": "highway", "style": "normal"})
    return out, td, card


def test_roundtrip_and_card(written):
    out, td, card = written
    ds = SceneDataset(out)
    assert card["num_scenes"] == 16 == sum(card["splits"].values())
    total = sum(ds.split(s).batch_size[0] for s in ("train", "val", "test"))
    assert total == 16
    got = torch.cat([ds.split(s)["scene_id"].clone() for s in ("train", "val", "test")]).sort().values
    assert torch.equal(got, torch.arange(16))
    tr = ds.split("train")
    idx = tr["scene_id"][0].item()
    assert torch.equal(tr["bev"][0], td["bev"][idx])
    assert card["statistics"]["style"]["speed"]["n"] == 16
    assert json.loads((out / "card.json").read_text())["schema_version"] == 1


def test_splits_never_share_a_recording():
    ids = torch.arange(60) // 3  # 20 recordings, 3 scenes each
    s = split_by_recording(ids, seed=4)
    sets = {k: set(ids[v].tolist()) for k, v in s.items()}
    assert not (sets["train"] & sets["val"]) and not (sets["train"] & sets["test"]) and not (sets["val"] & sets["test"])
    assert sum(len(v) for v in s.values()) == 60 and all(len(v) > 0 for v in s.values())


def test_loaders_stream_batches(written):
    out, _, _ = written
    ds = SceneDataset(out)
    batches = list(ds.dataloader("train", batch_size=4, shuffle=True, seed=0))
    assert sum(b.batch_size[0] for b in batches) == ds.split("train").batch_size[0]
    assert batches[0]["future"].shape == (4, 8, 3)
    rb = ds.replay_buffer("train", batch_size=5)
    sample = rb.sample()
    assert sample["bev"].shape == (5, 5, 80, 32)
    assert sum(b.batch_size[0] for b in ds.iter_batches("val", 1)) == ds.split("val").batch_size[0]


def test_refuses_existing_and_non_dataset(written, tmp_path):
    out, td, _ = written
    with pytest.raises(DatasetError, match="already holds a dataset"):
        write_dataset(out, td, schema=SceneSchema(), meta={})
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("x")
    with pytest.raises(DatasetError, match="folder is not empty"):
        write_dataset(other, td, schema=SceneSchema(), meta={})
    with pytest.raises(DatasetError, match="not a dataset"):
        SceneDataset(other)


def test_invalid_scenes_leave_nothing(tmp_path):
    td = empty_scenes(4)
    td["ego", "state"][2, 0] = float("nan")
    out = tmp_path / "bad"
    with pytest.raises(SchemaError, match=r"bad: key 'ego.state': non-finite"):
        write_dataset(out, td, schema=SceneSchema(), meta={})
    assert not out.exists() and not list(tmp_path.iterdir())


def test_interrupted_write_leaves_no_dataset(tmp_path, monkeypatch):
    td = empty_scenes(6)
    td.set(SCENE.recording_id, torch.arange(6))
    out = tmp_path / "ds"

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr("trajhf_rl.data.dataset._float_stats", boom)
    with pytest.raises(KeyboardInterrupt):
        write_dataset(out, td, schema=SceneSchema(), meta={})
    assert not out.exists() and not list(tmp_path.iterdir())


def test_schema_version_mismatch(written):
    out, _, _ = written
    card = json.loads((out / "card.json").read_text())
    card["schema_version"] = 99
    (out / "card.json").write_text(json.dumps(card))
    with pytest.raises(DatasetError, match="schema_version 99"):
        SceneDataset(out)


def test_card_counts_come_from_the_data_not_from_a_copied_meta(tmp_path, highway_scenes):
    """A meta copied from another card (e.g. half of D_p written with its parent's card) must not
    relabel the new dataset's size and splits."""
    td = stack_scenes(highway_scenes[0], SceneSchema())[:8]
    card = write_dataset(
        tmp_path / "half", td, schema=SceneSchema(), meta={"num_scenes": 999, "splits": {"train": 999}, "kind": "x"}
    )
    ds = SceneDataset(tmp_path / "half")
    assert card["num_scenes"] == 8 and ds.card["num_scenes"] == 8 and ds.card["kind"] == "x"
    assert sum(ds.card["splits"].values()) == 8


def test_given_splits_are_kept_and_bad_ones_named(tmp_path, highway_scenes):
    """``splits=`` writes each scene into the split it is given (a subset keeping its source's splits);
    a split missing, or a scene in two or none, is refused naming the folder."""
    td = stack_scenes(highway_scenes[0], SceneSchema())[:6]
    given = {"train": torch.tensor([0, 3]), "val": torch.tensor([5]), "test": torch.tensor([1, 2, 4])}
    card = write_dataset(tmp_path / "kept", td, schema=SceneSchema(), meta={}, splits=given)
    ds = SceneDataset(tmp_path / "kept")
    assert card["splits"] == {"train": 2, "val": 1, "test": 3}
    for name, idx in given.items():
        assert torch.equal(ds.split(name)["scene_id"].clone(), td["scene_id"][idx])
    with pytest.raises(ValueError, match=r"bad1: splits must name exactly \['train', 'val', 'test'\]"):
        write_dataset(tmp_path / "bad1", td, schema=SceneSchema(), meta={}, splits={"train": torch.arange(6)})
    twice = {**given, "val": torch.tensor([5, 0])}
    with pytest.raises(ValueError, match="bad2: splits must hold every one of the 6 scenes exactly once"):
        write_dataset(tmp_path / "bad2", td, schema=SceneSchema(), meta={}, splits=twice)
    assert not (tmp_path / "bad1").exists() and not (tmp_path / "bad2").exists()


@pytest.fixture()
def small_ds(tmp_path, highway_scenes):
    td = stack_scenes(highway_scenes[0], SceneSchema())[:8]
    write_dataset(tmp_path / "ds", td, schema=SceneSchema(), meta={})
    return tmp_path / "ds"


def test_truncated_memmap_is_refused_and_left_untouched(small_ds):
    f = small_ds / "train" / "future.memmap"
    data = f.read_bytes()
    f.write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError, match=r"future.memmap: \d+ bytes, expected \d+ .*truncated"):
        SceneDataset(small_ds).split("train")
    assert f.read_bytes() == data[: len(data) // 2]  # not re-extended, not zeroed


def test_missing_memmap_and_corrupt_split_meta_are_named(small_ds):
    (small_ds / "train" / "ego" / "state.memmap").unlink()
    with pytest.raises(DatasetError, match=r"state.memmap: missing \(field 'state'"):
        SceneDataset(small_ds).split("train")
    (small_ds / "val" / "meta.json").write_text("{not json")
    with pytest.raises(DatasetError, match=r"val/meta.json: not valid JSON"):
        SceneDataset(small_ds).split("val")


@pytest.mark.parametrize(
    "card, message",
    [("[]", "expected a JSON object"), ('{"schema_version": 1}', "field 'schema' missing"), ("", "not valid JSON")],
)
def test_bad_cards_are_named(small_ds, card, message):
    (small_ds / "card.json").write_text(card)
    with pytest.raises(DatasetError, match=message):
        SceneDataset(small_ds)


def test_counterfactual_scenes_swap_only_the_future():
    from trajhf_rl.data.dataset import counterfactual_scenes
    from trajhf_rl.keys import PREF

    td = empty_scenes(3, SceneSchema())
    td.set(SCENE.future, torch.ones(3, 8, 3))
    td.set(PREF.counterfactual, torch.full((3, 8, 3), 2.0))
    cf = counterfactual_scenes(td)
    assert torch.equal(cf.get(SCENE.future), td.get(PREF.counterfactual))
    assert torch.equal(td.get(SCENE.future), torch.ones(3, 8, 3))  # the original keeps its styled future
    assert torch.equal(cf.get(SCENE.ego_history), td.get(SCENE.ego_history))  # the same scenes otherwise


def test_counterfactual_scenes_name_what_is_missing_or_misshapen():
    from trajhf_rl.data.dataset import counterfactual_scenes
    from trajhf_rl.keys import PREF

    td = empty_scenes(2, SceneSchema())
    with pytest.raises(DatasetError, match=r"data/x/test: no field pref\.counterfactual_future"):
        counterfactual_scenes(td, "data/x/test")
    td.set(PREF.counterfactual, torch.zeros(2, 4, 3))
    with pytest.raises(DatasetError, match=r"shape \(2, 4, 3\), expected the future's \(2, 8, 3\)"):
        counterfactual_scenes(td, "data/x/test")
