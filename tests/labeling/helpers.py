import json
import re
import subprocess
import sys
import time
import urllib.error
import urllib.parse
import urllib.request

import pytest
import torch

from trajhf_rl.data.dataset import stack_scenes
from trajhf_rl.data.schema import SceneSchema
from trajhf_rl.keys import SCENE
from trajhf_rl.labeling.study import create_study

N_SCENES = 6
ANNOTATORS = ["ann1", "ann2", "ann3", "ann4", "ann5"]


def make_study(path, highway_scenes, n=N_SCENES, annotators=ANNOTATORS):
    scenes = stack_scenes(highway_scenes[0][:n], SceneSchema())
    fut = scenes.get(SCENE.future)
    plans_1 = fut.clone()
    plans_2 = fut.clone()
    plans_2[..., 0] *= 0.8  # model 2 drives slower
    tokens = create_study(
        path,
        scenes,
        plans_1,
        plans_2,
        models=({"name": "model-alpha", "checkpoint": "runs/alpha"}, {"name": "model-beta", "checkpoint": "runs/beta"}),
        style="aggressive",
        instruction="Which plan is sportier?",
        annotators=annotators,
        seed=0,
    )
    return tokens


@pytest.fixture()
def study(tmp_path, highway_scenes):
    path = tmp_path / "study"
    return path, make_study(path, highway_scenes)


class Server:
    """A `trajhf-rl label serve` subprocess on a free port."""

    def __init__(self, study_dir):
        self.study_dir = study_dir
        self.proc = None
        self.url = None

    def start(self):
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "trajhf_rl.cli", "label", "serve", "--study", str(self.study_dir), "--port", "0"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        line = self.proc.stdout.readline()
        m = re.search(r"on (http://[0-9.]+:\d+)", line)
        if not m:
            raise RuntimeError(f"server did not start: {line!r} {self.proc.stderr.read()}")
        self.url = m.group(1)
        return self

    def kill(self):
        if self.proc and self.proc.poll() is None:
            self.proc.kill()  # SIGKILL: no chance to flush anything
            self.proc.wait(10)

    def request(self, method, path, data=None, json_=True, headers=None):
        body = None
        h = {"Accept": "application/json"} if json_ else {}
        h.update(headers or {})
        if data is not None:
            body = data if isinstance(data, bytes) else urllib.parse.urlencode(data).encode()
            h.setdefault("Content-Type", "application/x-www-form-urlencoded")
        req = urllib.request.Request(self.url + path, data=body, method=method, headers=h)
        try:
            with urllib.request.urlopen(req, timeout=30) as r:
                raw = r.read()
                return r.status, raw
        except urllib.error.HTTPError as e:
            return e.code, e.read()

    def page_pair_id(self, token):
        status, raw = self.request("GET", f"/a/{token}", json_=False)
        assert status == 200, raw
        m = re.search(rb"name='pair_id' value='([0-9a-f]{24})'", raw)
        return m.group(1).decode() if m else None

    def answer(self, token, pair_id, choice):
        status, raw = self.request("POST", f"/a/{token}/answer", {"pair_id": pair_id, "choice": choice})
        return status, json.loads(raw)


@pytest.fixture()
def server(study):
    s = Server(study[0]).start()
    yield s
    s.kill()


def wait_ready(server, timeout=30.0):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if server.request("GET", "/healthz", json_=False)[0] == 200:
            return
        time.sleep(0.1)
    raise RuntimeError("server not ready")


@pytest.fixture()
def torch_threads():
    torch.set_num_threads(1)
