import pytest

from trajhf_rl.data.profiles import ProfileError, ScenarioSuite, StyleProfile, available


def test_default_styles_exist_and_differ():
    assert {"normal", "aggressive", "defensive"} <= set(available("styles"))
    a, n, d = (StyleProfile.load(s) for s in ("aggressive", "normal", "defensive"))
    assert a.target_speed > n.target_speed > d.target_speed
    assert a.time_wanted < n.time_wanted < d.time_wanted
    assert a.politeness < n.politeness < d.politeness


def test_vehicle_class_carries_parameters():
    cls = StyleProfile.load("defensive").vehicle_class()
    assert cls.TIME_WANTED == 2.6 and cls.POLITENESS == 0.6


def test_unknown_style_lists_available():
    with pytest.raises(ProfileError, match="unknown style 'sporty'.*available: aggressive"):
        StyleProfile.load("sporty")


def test_user_style_from_file_and_errors(tmp_path):
    good = tmp_path / "sporty.yaml"
    good.write_text(
        "name: sporty\nidm: {target_speed: 28, time_wanted: 1.1, distance_wanted: 8, acc_max: 6, comfort_acc_max: 3.5,"
        " comfort_acc_min: -5, delta: 4}\nmobil: {politeness: 0.1, lane_change_min_acc_gain: 0.1,"
        " lane_change_max_braking_imposed: 2, lane_change_delay: 1}\n"
    )
    p = StyleProfile.load(str(good))
    assert p.name == "sporty" and p.target_speed == 28.0
    bad = tmp_path / "bad.yaml"
    bad.write_text(good.read_text().replace("time_wanted: 1.1", "time_wanted: -1"))
    with pytest.raises(ProfileError, match=r"bad.yaml: field 'time_wanted' = -1.0 outside"):
        StyleProfile.load(str(bad))
    missing = tmp_path / "missing.yaml"
    missing.write_text("name: m\nidm: {target_speed: 20}\nmobil: {}\n")
    with pytest.raises(ProfileError, match="missing.yaml: missing field"):
        StyleProfile.load(str(missing))


def test_style_dir_from_env(tmp_path, monkeypatch):
    (tmp_path / "styles").mkdir()
    (tmp_path / "styles" / "calm.yaml").write_text(
        "idm: {target_speed: 18, time_wanted: 3, distance_wanted: 15, acc_max: 3, comfort_acc_max: 1,"
        " comfort_acc_min: -2, delta: 4}\n"
        "mobil: {politeness: 0.9, lane_change_min_acc_gain: 1, lane_change_max_braking_imposed: 1,"
        " lane_change_delay: 3}\n"
    )
    monkeypatch.setenv("TRAJHF_ENVS_DIR", str(tmp_path))
    assert available("styles") == ["calm"]
    assert StyleProfile.load("calm").name == "calm"


def test_suites():
    s = ScenarioSuite.load("highway")
    assert s.env_id == "highway-v0" and s.scenes_per_episode >= 1
    assert "merge" in available("suites")
