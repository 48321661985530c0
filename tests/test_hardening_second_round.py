"""The second round of hostile and careless input: NaN data, sparse and entity-laden CommonRoad files,
duplicate ids, deep JSON, out-of-range settings, atomic label exports, a missing answers database, and
dripping clients of the labeling server. Each case ends in a clear error naming the file or key (or,
for the server, in no annotator being locked out)."""

from __future__ import annotations

import resource
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.conftest import write_tiny_run
from trajhf_rl.data.commonroad import CommonRoadError, commonroad_scenes, parse_commonroad
from trajhf_rl.data.dataset import DatasetError, SceneDataset
from trajhf_rl.training.config import ConfigError
from trajhf_rl.training.loop import NonFiniteError, optimizer_step
from trajhf_rl.training.schema import FinetuneConfig, PretrainConfig

# -- CommonRoad files written from scratch


def _state(t: int, x: float, v: float = 10.0) -> str:
    return (
        f"<time><exact>{t}</exact></time><position><point><x>{x}</x><y>0.0</y></point></position>"
        f"<orientation><exact>0.0</exact></orientation><velocity><exact>{v}</exact></velocity>"
    )


def commonroad_xml(cars: list[tuple[int, int, int]], prolog: str = "") -> str:
    """A recording with one straight lanelet and ``cars`` = [(id, first time step, states)], each driving
    at 10 m/s."""
    pts = "".join(f"<point><x>{x}</x><y>{{y}}</y></point>" for x in (0.0, 5000.0))
    left, right = pts.format(y=1.8), pts.format(y=-1.8)
    lanelet = f'<lanelet id="1"><leftBound>{left}</leftBound><rightBound>{right}</rightBound></lanelet>'
    obstacles = []
    for oid, t0, n in cars:
        states = "".join(f"<state>{_state(t0 + i, i * 1.0)}</state>" for i in range(1, n))
        obstacles.append(
            f'<dynamicObstacle id="{oid}"><type>car</type><shape><rectangle><length>4.5</length><width>1.8</width>'
            f"</rectangle></shape><initialState>{_state(t0, 0.0)}</initialState><trajectory>{states}</trajectory>"
            "</dynamicObstacle>"
        )
    return (
        f'<?xml version="1.0" encoding="UTF-8"?>{prolog}<commonRoad commonRoadVersion="2020a" timeStepSize="0.1">'
        f"{lanelet}{''.join(obstacles)}</commonRoad>"
    )


def test_a_sparse_recording_allocates_for_its_states_not_its_time_span(tmp_path):
    f = tmp_path / "sparse.xml"
    cars = [(10 + i, i * 2_500_000, 200) for i in range(4)]  # four cars spread over 1e7 time steps
    f.write_text(commonroad_xml(cars))
    assert f.stat().st_size < 400_000
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    rec = parse_commonroad(f)
    grew_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
    assert grew_mb < 500, grew_mb
    assert rec.num_agents == 4 and rec.valid.sum() == 800 and rec.valid.shape[1] < 5_000
    assert rec.time_steps[rec.valid[3]].min() == 7_500_000  # each frame keeps its recorded time step
    scenes, _ = commonroad_scenes([f], progress=False)
    times = sorted({round(float(s["time"]), 1) for s in scenes})
    assert times and min(times) < 10 and max(times) > 750_000  # scenes from both ends, at their own times


def test_a_dense_recording_over_the_cell_limit_names_the_file(tmp_path, monkeypatch):
    from trajhf_rl.data import commonroad

    monkeypatch.setattr(commonroad, "MAX_CELLS", 1_000)
    f = tmp_path / "dense.xml"
    f.write_text(commonroad_xml([(10 + i, 0, 300) for i in range(4)]))
    with pytest.raises(CommonRoadError, match=r"dense.xml: 4 obstacles over 300 occupied time steps exceed"):
        parse_commonroad(f)


@pytest.mark.parametrize(
    "prolog",
    [
        '<!DOCTYPE r [<!ENTITY v "x">]>',  # an internal entity
        '<!DOCTYPE r [<!ENTITY a "aaaaaaaaaa"><!ENTITY b "&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;">]>',  # billion laughs
        '<!DOCTYPE r [<!ENTITY x SYSTEM "file:///etc/passwd">]>',  # an external entity
        '<!DOCTYPE commonRoad SYSTEM "http://example.invalid/cr.dtd">',  # an external DTD
        "<!doctype commonRoad>",
    ],
)
def test_entity_declarations_are_refused_before_parsing(tmp_path, prolog):
    f = tmp_path / "entity.xml"
    f.write_text(commonroad_xml([(10, 0, 60)], prolog=prolog))
    before = f.read_bytes()
    with pytest.raises(CommonRoadError, match=r"entity.xml: a <!DOCTYPE> or <!ENTITY> declaration"):
        parse_commonroad(f)
    assert f.read_bytes() == before


def test_an_entity_in_a_utf16_file_is_refused_too(tmp_path):
    f = tmp_path / "wide.xml"
    text = commonroad_xml([(10, 0, 60)], prolog='<!DOCTYPE r [<!ENTITY v "x">]>').replace("UTF-8", "UTF-16")
    f.write_bytes(text.encode("utf-16"))
    with pytest.raises(CommonRoadError, match="wide.xml: a <!DOCTYPE>"):
        parse_commonroad(f)


def test_duplicate_obstacle_ids_are_refused(tmp_path):
    f = tmp_path / "dup.xml"
    f.write_text(commonroad_xml([(10, 0, 60), (10, 100, 60)]))
    with pytest.raises(CommonRoadError, match=r"dup.xml: obstacle id\(s\) \[10\] appear more than once"):
        parse_commonroad(f)


def test_a_huge_lanelet_bound_names_the_file_and_lanelet(tmp_path):
    f = tmp_path / "lane.xml"
    many = "".join(f"<point><x>{i * 0.01}</x><y>1.8</y></point>" for i in range(30_000))
    f.write_text(commonroad_xml([(10, 0, 60)]).replace("<leftBound>", f"<leftBound>{many}", 1))
    with pytest.raises(CommonRoadError, match=r"lane.xml: <lanelet id=1> <leftBound>: 30002 points, more than"):
        parse_commonroad(f)


def test_a_stride_shorter_than_the_time_step_is_refused(tmp_path):
    f = tmp_path / "ok.xml"
    f.write_text(commonroad_xml([(10, 0, 80)]))
    with pytest.raises(CommonRoadError, match=r"ok.xml: a stride of 1e-09 s is shorter than the recording's 0.1 s"):
        commonroad_scenes([f], stride_s=1e-9, progress=False)


# -- the command line


def _cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "trajhf_rl", *args], capture_output=True, text=True, cwd=cwd)


@pytest.mark.parametrize(
    "args, message",
    [
        (["data", "commonroad", "a.xml", "--out", "X", "--stride", "1e-9"], "--stride: must be >= 0.05"),
        (["data", "highway", "--style", "normal", "--scenes", "999999999999", "--out", "X"], "--scenes: must be <="),
    ],
)
def test_out_of_range_arguments_exit_2_naming_the_flag(tmp_path, args, message):
    r = _cli(*args, cwd=tmp_path)
    assert r.returncode == 2 and message in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "X").exists()


# -- NaN data and non-finite losses


@pytest.fixture(scope="module")
def tiny(tmp_path_factory, highway_scenes):
    return write_tiny_run(tmp_path_factory.mktemp("nan"), highway_scenes)


def _poison(ds: Path, key: str = "future") -> Path:
    arr = np.memmap(ds / "train" / f"{key}.memmap", dtype=np.float32, mode="r+")
    arr[: arr.size // 2] = np.nan
    arr.flush()
    return ds


def test_a_nan_split_is_refused_when_opened(tmp_path, tiny):
    import shutil

    ds = tmp_path / "ds"
    shutil.copytree(tiny / "ds", ds)
    _poison(ds)
    with pytest.raises(DatasetError, match=r"ds/train/future.memmap: \d+ non-finite value\(s\), the first in scene 0"):
        SceneDataset(ds).split("train")
    r = _cli("data", "info", str(ds))  # `data info` checks what training checks
    assert r.returncode == 2 and "non-finite" in r.stderr and "Traceback" not in r.stderr


def test_pretraining_on_nan_data_stops_with_the_file_named(tmp_path, tiny):
    import shutil

    from trajhf_rl.training.pretrain import pretrain

    ds = tmp_path / "ds"
    shutil.copytree(tiny / "ds", ds)
    _poison(ds)
    with pytest.raises(DatasetError, match="non-finite"):
        pretrain([f"data={ds}", f"out={tmp_path / 'run'}", "train.steps=2", "progress=false", "eval.every=1"])
    assert not (tmp_path / "run" / "model").exists()


def test_a_nan_loss_stops_the_step_before_the_update():
    w = torch.nn.Parameter(torch.ones(3))
    opt = torch.optim.Adam([w], lr=0.1)
    with pytest.raises(NonFiniteError, match=r"pretrain step 7 \(scenes 1, 2\): the loss is nan"):
        optimizer_step((w * float("nan")).sum(), opt, [w], where="pretrain step 7 (scenes 1, 2)")
    assert torch.equal(w.detach(), torch.ones(3)) and w.grad is None
    v = torch.nn.Parameter(torch.ones(2))
    v.register_hook(lambda g: torch.full_like(g, float("inf")))  # a finite loss whose gradient overflows
    opt = torch.optim.SGD([v], lr=0.1)
    with pytest.raises(NonFiniteError, match="step 1: the gradient norm is inf; no update was made"):
        optimizer_step(v.sum(), opt, [v], where="step 1")
    assert torch.equal(v.detach(), torch.ones(2))


# -- configs: a bound per setting


@pytest.mark.parametrize(
    "override, message",
    [
        ("train.steps=-5", "train.steps=-5: must be >= 0"),
        ("train.lr=nan", "train.lr=nan: must be in (0, 10]"),
        ("model.dim=0", "model.dim=0: must be >= 1"),
        ("train.batch_size=0", "train.batch_size=0: must be >= 1"),
        ("train.device=cuda:x", "train.device='cuda:x': must be cpu, cuda, cuda:N or auto"),
        ("out=/dev/null", "out='/dev/null': must be a folder path (not an existing file)"),
    ],
)
def test_out_of_range_settings_name_the_key_and_range(override, message):
    with pytest.raises(ConfigError) as e:
        PretrainConfig.load([override])
    assert message in str(e.value)


def test_finetune_ranges():
    with pytest.raises(ConfigError, match=r"grpo.gamma=1.5: must be in \[0, 1\]"):
        FinetuneConfig.load(["grpo.gamma=1.5"])
    with pytest.raises(ConfigError, match=r"train.betas=1.0: must be in \[0, 1\)"):
        FinetuneConfig.load(["train.betas=[0.9, 1.0]"])


def test_a_cuda_index_past_the_devices_is_named():
    from trajhf_rl.device import resolve_device

    if not torch.cuda.is_available():
        with pytest.raises(RuntimeError, match="train.device=cuda:99 but CUDA is not available"):
            resolve_device("cuda:99", key="train.device")
    else:
        with pytest.raises(ValueError, match="train.device=cuda:99: this machine has CUDA devices"):
            resolve_device("cuda:99", key="train.device")


def test_resuming_with_more_steps_is_the_config_check_not_a_crash(tmp_path, tiny):
    from trajhf_rl.training.pretrain import pretrain

    run = tmp_path / "run"
    common = [f"data={tiny / 'ds'}", f"out={run}", "progress=false", "eval.every=1000", "checkpoint.every=1"]
    pretrain([*common, "train.steps=5"])
    with pytest.raises(ValueError, match=r"train.steps: 5 -> 10"):
        pretrain([*common, "train.steps=10"])
    summary = pretrain([f"data={tiny / 'ds'}", f"out={tmp_path / 'ten'}", "progress=false", "train.steps=10"])
    assert summary["steps"] == 10  # 10 steps: the one-cycle schedule's warm-up no longer divides by zero


def test_deep_json_in_a_card_or_checkpoint_names_the_file(tmp_path, tiny):
    import shutil

    from trajhf_rl.modules.checkpoint import CheckpointError
    from trajhf_rl.modules.planner import load_planner

    ds = tmp_path / "ds"
    shutil.copytree(tiny / "ds", ds)
    (ds / "card.json").write_text("[" * 10_000 + "]" * 10_000)
    with pytest.raises(DatasetError, match=r"ds/card.json: nested deeper than 64 levels"):
        SceneDataset(ds)
    ck = tmp_path / "pre"
    shutil.copytree(tiny / "pre", ck)
    (ck / "config.json").write_text('{"a": ' * 10_000 + "1" + "}" * 10_000)
    with pytest.raises(CheckpointError, match=r"pre/config.json: nested deeper than 64 levels"):
        load_planner(ck)


# -- the labeling tool


@pytest.fixture()
def study(tmp_path, highway_scenes):
    from tests.labeling.helpers import make_study

    path = tmp_path / "study"
    tokens = make_study(path, highway_scenes, n=3, annotators=["ann1"])
    return path, tokens


def test_a_killed_export_leaves_no_partial_folder(study, tmp_path, monkeypatch):
    from trajhf_rl.labeling.study import Study

    path, tokens = study
    s = Study(path)
    a = s.next_assignment(s.annotator(tokens["ann1"])[0])
    s.record_answer(tokens["ann1"], a.pair_id, "A")
    import tensordict

    def killed(self, prefix=None, **kw):  # the process dies halfway through writing the memmaps
        Path(prefix).mkdir(parents=True, exist_ok=True)
        (Path(prefix) / "future.memmap").write_bytes(b"\0" * 10)
        raise KeyboardInterrupt

    monkeypatch.setattr(tensordict.TensorDict, "memmap_", killed)
    out = tmp_path / "export"
    with pytest.raises(KeyboardInterrupt):
        s.export_pairs(out)
    assert not out.exists() and not list(tmp_path.glob(".export.tmp-*"))
    monkeypatch.undo()
    assert s.export_pairs(out) == 1 and (out / "meta.json").is_file()


def test_serving_without_the_answers_database_refuses_to_start(study):
    from trajhf_rl.labeling.server import StudyServer
    from trajhf_rl.labeling.study import Study, StudyError

    path, _ = study
    (path / "study.sqlite").unlink()
    with pytest.raises(StudyError, match="study.sqlite is missing"):
        StudyServer(("127.0.0.1", 0), Study(path))
    r = _cli("label", "serve", "--study", str(path), "--port", "0")
    assert r.returncode == 2 and "study.sqlite is missing" in r.stderr
    assert not (path / "study.sqlite").exists()


def test_dripping_clients_lock_out_no_annotator(study):
    """64+ sockets that each send a byte now and then: a fresh client still gets /healthz at once, and
    the drippers are dropped at their request's total deadline."""
    from trajhf_rl.labeling.server import StudyServer
    from trajhf_rl.labeling.study import Study

    path, _ = study
    srv = StudyServer(("127.0.0.1", 0), Study(path), timeout_s=3.0)
    th = threading.Thread(target=srv.serve_forever, daemon=True)
    th.start()
    addr = srv.server_address[:2]
    request = f"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1:{addr[1]}\r\n\r\n".encode()
    drippers = [socket.create_connection(addr) for _ in range(72)]
    stop = threading.Event()

    def drip():
        i = 0
        while not stop.is_set() and i < len(request) - 1:
            for s in drippers:
                try:
                    s.send(request[i : i + 1])
                except OSError:
                    pass
            i += 1
            stop.wait(0.5)

    dt = threading.Thread(target=drip, daemon=True)
    dt.start()
    try:
        time.sleep(1.0)
        for _ in range(3):  # every check while they drip: answered within 2 s
            t0 = time.monotonic()
            c = socket.create_connection(addr, timeout=2.0)
            c.sendall(request)
            got = c.recv(200)
            c.close()
            assert got.startswith(b"HTTP/1.1 200") and time.monotonic() - t0 < 2.0
            time.sleep(0.5)
        time.sleep(2.5)  # past the 3 s total deadline of their requests, though they still send bytes
        closed = 0
        for s in drippers:
            s.settimeout(1.0)
            try:
                closed += s.recv(10) == b""
            except (TimeoutError, OSError):
                pass
        assert closed == len(drippers)
    finally:
        stop.set()
        for s in drippers:
            s.close()
        srv.shutdown()
        srv.server_close()


def test_one_peer_cannot_hold_every_connection(study):
    from trajhf_rl.labeling.server import StudyServer
    from trajhf_rl.labeling.study import Study

    path, _ = study
    srv = StudyServer(("127.0.0.1", 0), Study(path), timeout_s=5.0, max_open=8)
    th = threading.Thread(target=srv.serve_forever, daemon=True)
    th.start()
    addr = srv.server_address[:2]
    held = [socket.create_connection(addr) for _ in range(4)]  # half the connections: the per-peer limit
    try:
        time.sleep(0.3)
        c = socket.create_connection(addr, timeout=2.0)
        c.sendall(f"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1:{addr[1]}\r\n\r\n".encode())
        assert c.recv(100).startswith(b"HTTP/1.1 503")
        c.close()
    finally:
        for s in held:
            s.close()
        srv.shutdown()
        srv.server_close()


def test_security_page_states_what_is_enforced():
    text = (Path(__file__).resolve().parents[1] / "docs" / "security.md").read_text()
    for claim in ("DOCTYPE", "total deadline", "non-finite", "atomic"):
        assert claim in text, claim
