"""PyTorch side of benches/backbones.rs: the backbones of fixtures/reference/gen_model.py at the
paper preset, float32, on the pyramid the Rust bench wrote. Prints `best_ms peak_rss_mib`.

Usage: backbones_torch.py image|point:eval|train INPUTS.npz RUNS THREADS
"""
import json
import os
import resource
import sys
import time

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "fixtures", "reference"))
import gen_model as gm  # noqa: E402

spec, inputs, runs, threads = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
part, mode = spec.split(":")
torch.set_num_threads(threads)
torch.manual_seed(0)
name = os.environ.get("MATR_BENCH_PRESET", "paper-7scenes")
text = open(os.path.join(HERE, "..", "presets", f"{name}.json")).read()
preset = json.loads("\n".join("" if l.strip().startswith("//") else l for l in text.splitlines()))

if part == "image":
    net = gm.ImageBackbone(preset["image"])
    x = torch.rand(1, 1, preset["image"]["height"], preset["image"]["width"]) - 0.5
    run = lambda: sum(t.sum() for t in net(x, lambda n, t: t))
else:
    net = gm.PointBackbone(preset["point"])
    d = np.load(inputs)
    pts = [torch.tensor(d[f"points_{l}"]) for l in range(4)]
    tab = {k: torch.tensor(d[k]) for k in d.files if not k.startswith("points")}

    def run():
        stages, f = net(pts, tab, lambda n, t: t)
        return stages[3].sum() + f.sum()


def once():
    start = time.perf_counter()
    if mode == "train":
        net.zero_grad(set_to_none=True)
        run().backward()
    else:
        with torch.no_grad():
            run()
    return (time.perf_counter() - start) * 1e3


once()
best = min(once() for _ in range(runs))
print(f"{best:.1f} {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f}")
