import re

import numpy as np
import pytest

from trajhf_rl.data.commonroad import CommonRoadError, collect_xml, commonroad_scenes, parse_commonroad
from trajhf_rl.data.dataset import stack_scenes
from trajhf_rl.data.schema import SceneSchema, validate
from trajhf_rl.keys import SCENE


def test_parse_both_formats(ngsim_dir):
    r18 = parse_commonroad(ngsim_dir / "USA_US101-3_1_T-1.xml")  # 2018b: <obstacle><role>dynamic
    r20 = parse_commonroad(ngsim_dir / "USA_US101-4_1_T-1.xml")  # 2020a: <dynamicObstacle>
    assert r18.version == "2018b" and r20.version == "2020a"
    for r in (r18, r20):
        assert r.num_agents >= 5 and r.dt == pytest.approx(0.1)
        assert len(r.lanes) > 0 and np.isfinite(r.acc[r.valid]).all()
        assert (r.speed[r.valid] >= 0).all()


def test_smoothing_reduces_noise(ngsim_dir):
    raw = parse_commonroad(ngsim_dir / "USA_US101-22_1_T-1.xml", smooth_s=0.0)
    sm = parse_commonroad(ngsim_dir / "USA_US101-22_1_T-1.xml", smooth_s=1.0)
    d_raw = np.abs(np.diff(raw.acc, axis=1))[raw.valid[:, 1:] & raw.valid[:, :-1]].mean()
    d_sm = np.abs(np.diff(sm.acc, axis=1))[sm.valid[:, 1:] & sm.valid[:, :-1]].mean()
    assert d_sm < 0.5 * d_raw


def test_scenes_valid_and_padded(ngsim_dir):
    files = [ngsim_dir / "USA_US101-4_1_T-1.xml", ngsim_dir / "USA_Peach-4_8_T-1.xml"]
    scenes, meta = commonroad_scenes(files, progress=False)
    td = stack_scenes(scenes, SceneSchema())
    validate(td)
    assert (td["source"] == 1).all()
    hm = td["ego", "history_mask"]
    assert (~hm).any() and hm.any()  # short histories are padded and masked
    assert len(meta["files"]) == 2 and sum(f["scenes"] for f in meta["files"]) == len(scenes)


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_interval_values_use_midpoint(tmp_path, ngsim_dir):
    text = (ngsim_dir / "USA_US101-4_1_T-1.xml").read_text()
    first = text.index("<velocity>\n        <exact>")
    end = text.index("</velocity>", first)
    text = text[:first] + "<velocity><intervalStart>10</intervalStart><intervalEnd>20</intervalEnd>" + text[end:]
    rec = parse_commonroad(_write(tmp_path, "iv.xml", text), smooth_s=0.0)
    assert rec.speed[0, 0] == pytest.approx(15.0)


def test_errors_name_file_and_element(tmp_path, ngsim_dir):
    with pytest.raises(CommonRoadError, match="nope.xml: file not found"):
        parse_commonroad(tmp_path / "nope.xml")
    text = (ngsim_dir / "USA_US101-4_1_T-1.xml").read_text()
    trunc = _write(tmp_path, "trunc.xml", text[: len(text) // 2])
    with pytest.raises(CommonRoadError, match="trunc.xml: not well-formed XML"):
        parse_commonroad(trunc)
    i = text.index("<dynamicObstacle")
    j = text.index("<orientation>", i)
    k = text.index("</orientation>", j) + len("</orientation>")
    bad = _write(tmp_path, "bad.xml", text[:j] + text[k:])
    good = parse_commonroad(ngsim_dir / "USA_US101-4_1_T-1.xml")
    rec = parse_commonroad(bad)  # the damaged car is skipped and counted, the others are kept
    assert rec.num_agents == good.num_agents - 1 and len(rec.skipped) == 1
    assert re.search(r"bad.xml: <dynamicObstacle id=\d+> state 0: missing <orientation>", rec.skipped[0])
    with pytest.raises(CommonRoadError, match="holds no .xml files"):
        collect_xml([tmp_path / "empty"] if (tmp_path / "empty").mkdir() is None else [])


def test_recording_ids_are_per_car(ngsim_dir):
    scenes, _ = commonroad_scenes([ngsim_dir / "USA_US101-26_1_T-1.xml"], progress=False)
    ids = np.array([int(s[SCENE.recording_id]) for s in scenes])
    assert len(np.unique(ids)) > 5


def _first_obstacle_value(text: str, tag: str, value: str) -> str:
    """``text`` with the first obstacle's first <tag><exact> (or <x> for tag="x") replaced by ``value``."""
    i = text.index("<dynamicObstacle")
    if tag == "x":
        j = text.index("<x>", i) + 3
        return text[:j] + value + text[text.index("</x>", j) :]
    j = text.index(f"<{tag}>", i)
    j = text.index("<exact>", j) + len("<exact>")
    return text[:j] + value + text[text.index("</exact>", j) :]


@pytest.mark.parametrize(
    "tag, value, reason",
    [
        ("time", "100000000", "<time> must be a step index"),
        ("x", "nan", "<position> is not a finite number"),
        ("x", "1e400", "<position> is not a finite number"),
        ("velocity", "1e9", "<velocity> exceeds"),
    ],
)
def test_absurd_obstacle_values_skip_that_obstacle(tmp_path, ngsim_dir, tag, value, reason):
    import resource

    text = (ngsim_dir / "USA_US101-4_1_T-1.xml").read_text()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    rec = parse_commonroad(_write(tmp_path, "x.xml", _first_obstacle_value(text, tag, value)))
    assert len(rec.skipped) == 1 and reason in rec.skipped[0] and "x.xml: <dynamicObstacle id=" in rec.skipped[0]
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 500_000  # KiB: no 1e8-frame arrays
    scenes, meta = commonroad_scenes([tmp_path / "x.xml"], progress=False)
    assert scenes and meta["skipped_obstacles"] == 1


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda t: t.replace('timeStepSize="0.1"', 'timeStepSize="0"'), "timeStepSize must be in"),
        (lambda t: t.replace('timeStepSize="0.1"', 'timeStepSize="nan"'), "timeStepSize must be in"),
        (
            lambda t: re.sub(r"<x>[^<]*</x>", "<x>1e300</x>", t, count=1),
            "lanelet id=2> <leftBound>: a point coordinate exceeds",
        ),
        (lambda t: re.sub(r"<x>[^<]*</x>", "<x>nan</x>", t, count=1), "a point coordinate is not a finite number"),
    ],
)
def test_bad_time_step_and_lanelet_points_name_the_file(tmp_path, ngsim_dir, edit, message):
    text = (ngsim_dir / "USA_US101-4_1_T-1.xml").read_text()
    assert 'timeStepSize="0.1"' in text
    f = _write(tmp_path, "y.xml", edit(text))
    with pytest.raises(CommonRoadError, match=f"y.xml.*{re.escape(message)}"):
        parse_commonroad(f)
