"""Load test of the labeling server: N concurrent annotators answering as fast as they can.

    python benchmarks/label_load.py [--annotators 5] [--pairs 200] [--data data/highway-aggressive]

Each annotator is a thread with its own keep-alive HTTP connection that loops: GET its queue page
(the BEV SVG of the next pair), read the pair id, POST an answer. Prints answers per second
sustained over the run and checks the stored count against the submitted count.
"""

from __future__ import annotations

import argparse
import http.client
import json
import re
import subprocess
import sys
import tempfile
import threading
import time
import urllib.parse
from pathlib import Path

import torch

from trajhf_rl.data.dataset import SceneDataset
from trajhf_rl.data.schema import empty_scenes
from trajhf_rl.keys import SCENE
from trajhf_rl.labeling.study import Study, create_study


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--annotators", type=int, default=5)
    ap.add_argument("--pairs", type=int, default=200, help="pairs per annotator")
    ap.add_argument("--data", default=None, help="a dataset for realistic scenes (default: empty scenes)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    if args.data:
        split = SceneDataset(args.data).split("test")
        scenes = split[torch.arange(args.pairs) % split.batch_size[0]].clone()
    else:
        scenes = empty_scenes(args.pairs)
    fut = scenes.get(SCENE.future)
    tmp = Path(tempfile.mkdtemp(prefix="label-load-"))
    names = [f"ann{i + 1}" for i in range(args.annotators)]
    tokens = create_study(
        tmp / "study",
        scenes,
        fut,
        fut * torch.tensor([0.8, 1.0, 1.0]),
        models=({"name": "m1"}, {"name": "m2"}),
        style="aggressive",
        instruction="load test",
        annotators=names,
    )
    proc = subprocess.Popen(
        [sys.executable, "-m", "trajhf_rl.cli", "label", "serve", "--study", str(tmp / "study"), "--port", "0"],
        stdout=subprocess.PIPE,
        text=True,
    )
    m = re.search(r"http://([0-9.]+):(\d+)", proc.stdout.readline())
    host, port = m.group(1), int(m.group(2))
    submitted = {n: 0 for n in names}
    errors: list[str] = []
    pair_re = re.compile(rb"name='pair_id' value='([0-9a-f]{24})'")

    def annotate(name: str) -> None:
        con = http.client.HTTPConnection(host, port, timeout=60)
        tok = tokens[name]
        while True:
            con.request("GET", f"/a/{tok}")
            page = con.getresponse().read()
            mm = pair_re.search(page)
            if mm is None:
                break
            body = urllib.parse.urlencode({"pair_id": mm.group(1).decode(), "choice": "A"})
            con.request(
                "POST",
                f"/a/{tok}/answer",
                body,
                {"Content-Type": "application/x-www-form-urlencoded", "Accept": "application/json"},
            )
            r = con.getresponse()
            r.read()
            if r.status == 200:
                submitted[name] += 1
            else:
                errors.append(f"{name}: HTTP {r.status}")
        con.close()

    threads = [threading.Thread(target=annotate, args=(n,)) for n in names]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    proc.kill()
    proc.wait()
    stored = Study(tmp / "study").answer_count()
    total = sum(submitted.values())
    res = {
        "annotators": args.annotators,
        "pairs_per_annotator": args.pairs,
        "submitted": total,
        "stored": stored,
        "errors": len(errors),
        "seconds": wall,
        "answers_per_s": total / wall,
        "scenes": "dataset" if args.data else "empty",
    }
    if args.json:
        print(json.dumps(res))
    else:
        print(
            f"{args.annotators} annotators x {args.pairs} pairs: {total} answers in {wall:.1f} s = "
            f"{total / wall:.1f} answers/s (each a page load + an answer); stored {stored} "
            f"({'equal' if stored == total else 'DIFFERENT'}), {len(errors)} errors"
        )
    if stored != total or errors:
        sys.exit(1)


if __name__ == "__main__":
    main()
