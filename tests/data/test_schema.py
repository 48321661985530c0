import pytest
import torch

from trajhf_rl.data.schema import RasterConfig, SceneSchema, SchemaError, empty_scenes, validate


def test_empty_scenes_follow_schema():
    td = empty_scenes(4)
    assert validate(td) is td
    assert td["bev"].shape == (4, 5, 80, 32)
    assert td["bev"].dtype == torch.uint8
    assert td["ego", "history"].shape == (4, 4, 3)


def test_custom_raster_size():
    schema = SceneSchema(raster=RasterConfig(rows=40, cols=20, resolution=2.0), max_agents=4)
    td = empty_scenes(2, schema)
    validate(td, schema)
    assert td["bev"].shape == (2, 5, 40, 20)
    with pytest.raises(SchemaError, match="shape"):
        validate(td)  # default schema expects 80 x 32


def test_missing_key_named():
    td = empty_scenes(2)
    del td["agents", "mask"]
    with pytest.raises(SchemaError, match=r"missing key 'agents.mask'"):
        validate(td)


def test_wrong_shape_and_dtype():
    td = empty_scenes(2)
    td["future"] = torch.zeros(2, 7, 3)
    with pytest.raises(SchemaError, match=r"key 'future': shape \(2, 7, 3\), expected \(2, 8, 3\)"):
        validate(td)
    td = empty_scenes(2)
    td["style"] = torch.zeros(2, dtype=torch.float32)
    with pytest.raises(SchemaError, match="key 'style': dtype torch.float32, expected torch.int64"):
        validate(td)


def test_nan_reports_index():
    td = empty_scenes(3)
    td["ego", "state"][2, 1] = float("inf")
    with pytest.raises(SchemaError, match=r"ego.state': non-finite value at batch index \(2,\), element \(1,\)"):
        validate(td)


def test_masked_entries_not_checked_but_valid_ones_are():
    td = empty_scenes(2)
    td["agents", "pose"][0, 3, 0] = float("nan")  # agent 3 is masked out
    validate(td)
    td["agents", "mask"][0, 3] = True
    with pytest.raises(SchemaError, match="agents.pose"):
        validate(td)


def test_out_of_range():
    td = empty_scenes(2)
    td["ego", "state"][1, 0] = -3.0  # negative speed
    with pytest.raises(SchemaError, match=r"ego.state': value -3 out of range \[0.0, 70.0\] at batch index \(1,\)"):
        validate(td)


def test_schema_roundtrip_dict():
    s = SceneSchema(max_agents=5, raster=RasterConfig(rows=10, cols=10))
    assert SceneSchema.from_dict(s.to_dict()) == s
