"""Property-based fuzzing of every input boundary: each generated input either succeeds or ends in the
project's own error type (never another exception), within a memory bound.

CI runs a short budget per boundary; ``pytest -m slow tests/test_fuzz.py`` runs the long one
(``FUZZ_EXAMPLES``, default 2000 per boundary) and, with ``FUZZ_REPORT=path.json``, writes the
inputs tried, the errors by type and the peak RSS.
"""

from __future__ import annotations

import atexit
import json
import os
import resource
import socket
import threading
from collections import Counter

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.conftest import tiny_planner
from trajhf_rl.data.commonroad import CommonRoadError, parse_commonroad
from trajhf_rl.data.dataset import DatasetError, SceneDataset, stack_scenes, write_dataset
from trajhf_rl.data.schema import SceneSchema
from trajhf_rl.modules.checkpoint import CheckpointError
from trajhf_rl.modules.planner import load_planner
from trajhf_rl.training.config import ConfigError, apply_overrides

LONG = int(os.environ.get("FUZZ_EXAMPLES", "2000"))
RSS_BOUND_KIB = 1_500_000  # the fuzzed process stays under 1.5 GB
STATS: dict[str, Counter] = {}


def _record(boundary: str, outcome: str) -> None:
    STATS.setdefault(boundary, Counter())[outcome] += 1


def _rss_kib() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


@atexit.register
def _report() -> None:
    path = os.environ.get("FUZZ_REPORT")
    if path and STATS:
        with open(path, "w") as f:
            json.dump({"peak_rss_kib": _rss_kib(), "boundaries": {k: dict(v) for k, v in STATS.items()}}, f, indent=2)


def budget(n_ci: int):
    """Hypothesis settings: ``n_ci`` examples in CI, FUZZ_EXAMPLES in the long (slow-marked) run."""
    long_run = os.environ.get("FUZZ_LONG") == "1"
    return settings(
        max_examples=LONG if long_run else n_ci,
        deadline=None,
        suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
        database=None,
    )


NUMBERS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(min_value=-(10**12), max_value=10**12),
    st.sampled_from(["1e400", "-1e400", "nan", "inf", "", " ", "abc", "1e8", "100000000", "0", "-1"]),
)

XML = """<?xml version="1.0"?>
<commonRoad commonRoadVersion="2020a" timeStepSize="{dt}">
  <lanelet id="1">
    <leftBound><point><x>{lx}</x><y>3.5</y></point><point><x>100</x><y>3.5</y></point></leftBound>
    <rightBound><point><x>0</x><y>0</y></point><point><x>100</x><y>{ry}</y></point></rightBound>
  </lanelet>
  <dynamicObstacle id="{oid}">
    <type>car</type>
    <shape><rectangle><length>{length}</length><width>1.8</width></rectangle></shape>
    <initialState>
      <position><point><x>{x0}</x><y>1.7</y></point></position>
      <orientation><exact>0</exact></orientation>
      <time><exact>{t0}</exact></time>
      <velocity><exact>{v0}</exact></velocity>
      <acceleration><exact>{a0}</exact></acceleration>
    </initialState>
    <trajectory>{states}</trajectory>
  </dynamicObstacle>
</commonRoad>
"""

STATE = """<state><position><point><x>{x}</x><y>1.7</y></point></position>
<orientation><exact>0</exact></orientation><time><exact>{t}</exact></time>
<velocity><exact>{v}</exact></velocity></state>"""


@st.composite
def commonroad_files(draw) -> str:
    n = draw(st.integers(min_value=0, max_value=6))
    states = "".join(
        STATE.format(x=draw(NUMBERS), t=draw(st.one_of(st.just(i + 1), NUMBERS)), v=draw(NUMBERS)) for i in range(n)
    )
    fields = {
        k: draw(st.one_of(st.just(d), NUMBERS))
        for k, d in (
            ("dt", 0.1),
            ("lx", 0),
            ("ry", 0),
            ("oid", 7),
            ("length", 4.5),
            ("x0", 0),
            ("t0", 0),
            ("v0", 10),
            ("a0", 0),
        )
    }
    text = XML.format(states=states, **fields)
    if draw(st.booleans()):  # also cut or splice the file
        i = draw(st.integers(min_value=0, max_value=len(text)))
        text = text[:i] + draw(st.text(max_size=40))
    return text


@budget(60)
@given(text=commonroad_files())
def test_fuzz_commonroad_reader(tmp_path_factory, text):
    f = tmp_path_factory.mktemp("cr") / "f.xml"
    f.write_bytes(text.encode("utf-8", "surrogatepass"))
    try:
        parse_commonroad(f)
        _record("commonroad", "ok")
    except CommonRoadError:
        _record("commonroad", "CommonRoadError")
    assert _rss_kib() < RSS_BOUND_KIB


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory, highway_scenes):
    d = tmp_path_factory.mktemp("ds") / "ds"
    write_dataset(d, stack_scenes(highway_scenes[0], SceneSchema())[:8], schema=SceneSchema(), meta={})
    return d


JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=8),
    lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=8), c, max_size=4),
    max_leaves=12,
)


@budget(60)
@given(
    card_edit=st.dictionaries(
        st.sampled_from(["schema_version", "schema", "num_scenes", "splits", "num_recordings"]), JSON, max_size=3
    ),
    cut=st.integers(min_value=0, max_value=4000),
    field=st.sampled_from(["future.memmap", "bev.memmap", "ego/state.memmap", "meta.json", "ego/meta.json"]),
)
def test_fuzz_dataset_cards_and_memmaps(tmp_path_factory, dataset_dir, card_edit, cut, field):
    import shutil

    d = tmp_path_factory.mktemp("dsf") / "ds"
    shutil.copytree(dataset_dir, d)
    card = json.loads((d / "card.json").read_text())
    card.update(card_edit)
    (d / "card.json").write_text(json.dumps(card))
    f = d / "train" / field
    f.write_bytes(f.read_bytes()[:cut])
    try:
        ds = SceneDataset(d)
        td = ds.split("train")
        _ = td[: min(2, td.batch_size[0])].clone()
        _record("dataset", "ok")
    except DatasetError:
        _record("dataset", "DatasetError")
    assert _rss_kib() < RSS_BOUND_KIB


FLOAT_FIELDS = ["future.memmap", "ego/state.memmap", "ego/history.memmap", "agents/pose.memmap"]


@budget(60)
@given(
    field=st.sampled_from(FLOAT_FIELDS),
    value=st.sampled_from([float("nan"), float("inf"), float("-inf")]),
    where=st.lists(st.integers(min_value=0, max_value=10**6), min_size=1, max_size=5),
)
def test_fuzz_nan_content(tmp_path_factory, dataset_dir, field, value, where):
    """A dataset of the right sizes with NaN or inf written anywhere in a float field: refused on opening,
    the file named (a NaN never reaches training)."""
    import shutil

    import numpy as np

    d = tmp_path_factory.mktemp("dsn") / "ds"
    shutil.copytree(dataset_dir, d)
    f = d / "train" / field
    if not f.is_file():
        _record("nan_content", "no such field")
        return
    arr = np.memmap(f, dtype=np.float32, mode="r+")
    for w in where:
        arr[w % arr.size] = value
    arr.flush()
    with pytest.raises(DatasetError, match=f"{field}: .* non-finite"):
        SceneDataset(d).split("train")
    _record("nan_content", "DatasetError")
    assert _rss_kib() < RSS_BOUND_KIB


SPARSE_CAR = """<dynamicObstacle id="{oid}"><type>car</type>
<shape><rectangle><length>4.5</length><width>1.8</width></rectangle></shape>
<initialState><position><point><x>0</x><y>1.7</y></point></position><orientation><exact>0</exact></orientation>
<time><exact>{t0}</exact></time><velocity><exact>10</exact></velocity></initialState>
<trajectory>{states}</trajectory></dynamicObstacle>"""


@st.composite
def sparse_recordings(draw) -> str:
    """Cars with dense tracks at time steps spread over up to 1e7 steps (a small file, a long recording)."""
    cars = []
    for i in range(draw(st.integers(min_value=1, max_value=8))):
        t0 = draw(st.integers(min_value=0, max_value=9_999_000))
        n = draw(st.integers(min_value=1, max_value=80))
        states = "".join(STATE.format(x=k, t=t0 + k, v=10) for k in range(1, n))
        cars.append(
            SPARSE_CAR.format(oid=draw(st.integers(min_value=0, max_value=12)) if i else 100, t0=t0, states=states)
        )
    head = XML.split("<dynamicObstacle")[0].format(dt=0.1, lx=0, ry=0)
    return head + "".join(cars) + "</commonRoad>\n"


@budget(30)
@given(text=sparse_recordings())
def test_fuzz_sparse_time(tmp_path_factory, text):
    """Sparse recordings parse (or fail with the file named) without allocating for their empty time."""
    f = tmp_path_factory.mktemp("sparse") / "s.xml"
    f.write_text(text)
    before = _rss_kib()
    try:
        rec = parse_commonroad(f)
        assert rec.valid.shape[1] <= rec.valid.sum() + 400 * rec.num_agents  # frames: states and gaps, no more
        _record("sparse_time", "ok")
    except CommonRoadError:
        _record("sparse_time", "CommonRoadError")
    assert _rss_kib() - before < 500_000 and _rss_kib() < RSS_BOUND_KIB


@pytest.fixture(scope="module")
def checkpoint_dir(tmp_path_factory, highway_scenes):

    scenes = stack_scenes(highway_scenes[0], SceneSchema())
    p = tiny_planner(scenes)
    d = tmp_path_factory.mktemp("ck") / "m"
    p.save_pretrained(d)
    return d


@budget(60)
@given(
    weights=st.one_of(st.none(), st.binary(max_size=2000), st.integers(min_value=0, max_value=100_000)),
    config=st.one_of(st.none(), JSON, st.text(max_size=50)),
)
def test_fuzz_checkpoints(tmp_path_factory, checkpoint_dir, weights, config):
    import shutil

    d = tmp_path_factory.mktemp("ckf") / "m"
    shutil.copytree(checkpoint_dir, d)
    if isinstance(weights, bytes):
        (d / "model.safetensors").write_bytes(weights)
    elif isinstance(weights, int):  # a truncation of the real file
        (d / "model.safetensors").write_bytes((d / "model.safetensors").read_bytes()[:weights])
    if isinstance(config, str):
        (d / "config.json").write_text(config)
    elif config is not None:
        cfg = json.loads((d / "config.json").read_text())
        if isinstance(config, dict):
            cfg.update(config)
            (d / "config.json").write_text(json.dumps(cfg))
        else:
            (d / "config.json").write_text(json.dumps(config))
    try:
        load_planner(d)
        _record("checkpoint", "ok")
    except CheckpointError:
        _record("checkpoint", "CheckpointError")


BASE_CFG = {"train": {"steps": 10, "lr": 1e-3, "amp": False, "name": "x"}, "seed": 0, "data": None, "rows": [1]}
KEYS = st.sampled_from(
    [
        "train.steps",
        "train.lr",
        "train.amp",
        "train.name",
        "seed",
        "data",
        "rows",
        "train",
        "nope",
        "train.nope",
        "a.b.c",
        "",
        "=",
    ]
)


@budget(200)
@given(
    overrides=st.lists(st.one_of(st.tuples(KEYS, st.text(max_size=20)).map("=".join), st.text(max_size=20)), max_size=4)
)
def test_fuzz_config_overrides(overrides):
    try:
        apply_overrides(BASE_CFG, overrides, strict=True)
        _record("overrides", "ok")
    except ConfigError:
        _record("overrides", "ConfigError")


@pytest.fixture(scope="module")
def live_server(tmp_path_factory, highway_scenes):
    from trajhf_rl.labeling.server import StudyServer
    from trajhf_rl.labeling.study import Study

    from .labeling.helpers import make_study

    path = tmp_path_factory.mktemp("study") / "s"
    make_study(path, highway_scenes, n=2, annotators=["a1"])
    srv = StudyServer(("127.0.0.1", 0), Study(path), timeout_s=0.3, max_connections=16)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    yield srv
    srv.shutdown()
    srv.server_close()


METHODS = st.sampled_from([b"GET", b"POST", b"HEAD", b"PUT", b"DELETE", b"G\x00T", b""])
PATHS = st.sampled_from(
    [
        b"/",
        b"/a",
        b"/a/",
        b"/a/AAAAAAAAAAAA",
        b"/a/AAAAAAAAAAAA/answer",
        b"/healthz",
        b"/enter?token=x",
        b"/../../etc/passwd",
        b"/%00",
        b"*",
    ]
)


@st.composite
def http_requests(draw) -> bytes:
    if draw(st.integers(0, 9)) == 0:
        return draw(st.binary(max_size=300))
    head = draw(METHODS) + b" " + draw(PATHS) + draw(st.sampled_from([b" HTTP/1.1", b" HTTP/1.0", b"", b" HTTP/9"]))
    headers = draw(
        st.lists(
            st.sampled_from(
                [
                    b"Host: 127.0.0.1",
                    b"Content-Length: -1",
                    b"Content-Length: 99999999",
                    b"Content-Length: 5",
                    b"Content-Type: application/x-www-form-urlencoded",
                    b"Transfer-Encoding: chunked",
                    b"Accept: application/json",
                    b"X: " + b"y" * 70000,
                    b"bad header",
                ]
            ),
            max_size=4,
        )
    )
    return head + b"\r\n" + b"".join(h + b"\r\n" for h in headers) + b"\r\n" + draw(st.binary(max_size=200))


@budget(60)
@given(req=http_requests())
def test_fuzz_server_request_parser(live_server, req):
    s = socket.create_connection(live_server.server_address[:2], timeout=3)
    try:
        s.sendall(req)
        try:
            s.shutdown(socket.SHUT_WR)
        except OSError:
            pass
        out = b""
        while len(out) < 200_000:
            chunk = s.recv(65536)
            if not chunk:
                break
            out += chunk
    except (TimeoutError, ConnectionResetError):
        out = b""
    finally:
        s.close()
    status = out[9:12] if out.startswith(b"HTTP/1.") else b"none"
    _record("server", status.decode("latin-1"))
    assert not out.startswith(b"HTTP/1.1 500") and b"Traceback" not in out
    assert len(out) < 100_000  # never an echo of a large body
    # the server still answers
    ok = socket.create_connection(live_server.server_address[:2], timeout=3)
    ok.sendall(f"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1:{live_server.server_address[1]}\r\n\r\n".encode())
    assert ok.recv(100).startswith(b"HTTP/1.1 200")
    ok.close()
    assert _rss_kib() < RSS_BOUND_KIB


@pytest.mark.slow
def test_fuzz_long_run():
    """The long run: every boundary with FUZZ_EXAMPLES examples (in a subprocess, with its report)."""
    import subprocess
    import sys

    env = {**os.environ, "FUZZ_LONG": "1", "FUZZ_REPORT": os.environ.get("FUZZ_REPORT", "fuzz_report.json")}
    r = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", __file__, "-k", "not long_run"],
        env=env,
    )
    assert r.returncode == 0
