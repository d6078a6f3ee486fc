"""PyTorch side of benches/model.rs: the network of fixtures/reference/gen_model.py at a preset
(MATR_BENCH_PRESET, default paper-7scenes), float32, on the pair the Rust bench wrote. Prints
`best_ms peak_rss_mib`.

Parts: image / point backbone (sum of outputs), the whole model's training step (the four
networks, the coarse loss on the given overlaps, the fine loss on the given ground-truth pairs,
backward) and evaluation (the four networks, then coarse and fine matching with torch as
gen_matching.py does; point patches and image patches are built before the clock starts).

Usage: model_torch.py image|point|model:eval|train INPUTS.npz RUNS THREADS
"""
import json
import os
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "fixtures", "reference"))
import gen_loss as gl  # noqa: E402
import gen_matching as gmt  # noqa: E402
import gen_model as gm  # noqa: E402

spec, inputs, runs, threads = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
part, mode = spec.split(":")
torch.set_num_threads(threads)
torch.manual_seed(0)
name = os.environ.get("MATR_BENCH_PRESET", "paper-7scenes")
path = name if name.endswith(".json") else os.path.join(HERE, "..", "presets", f"{name}.json")
text = open(path).read()
P = json.loads("\n".join("" if l.strip().startswith("//") else l for l in text.splitlines()))
d = np.load(inputs)
h, w = P["image"]["height"], P["image"]["width"]
img = torch.tensor(d["image"]).reshape(1, 1, h, w)
pts = [torch.tensor(d[f"points_{l}"]) for l in range(4)]
tab = {k: torch.tensor(d[k]) for k in d.files if k.split("_")[0] in ("neighbors", "subsampling", "upsampling")}
rec = lambda n, t: t

if part == "image":
    net = gm.ImageBackbone(P["image"])
    run = lambda: sum(t.sum() for t in net(img, rec))
elif part == "point":
    net = gm.PointBackbone(P["point"])

    def run():
        stages, f = net(pts, tab, rec)
        return stages[3].sum() + f.sum()
else:
    net = gm.Model(P)
    cfg, m = P["loss"], P["matching"]
    samples = d["samples"]
    pixel_ids, point_ids = torch.tensor(samples[:, 0]), torch.tensor(samples[:, 1])
    n_img = sum((P["image"]["coarse_grid"][0] >> l) * (P["image"]["coarse_grid"][1] >> l) for l in range(3))
    ov = d["overlaps"]
    mn = torch.zeros(n_img, len(d["points_3"]))
    mn[torch.tensor(ov[:, 0]).long(), torch.tensor(ov[:, 1]).long()] = torch.tensor(np.minimum(ov[:, 2], ov[:, 3]))
    # Geometry of the fine loss's pairs (identity transform: the cloud is in the camera frame).
    gmt.H, gmt.W, gmt.GRID, gmt.K = h, w, tuple(P["image"]["coarse_grid"]), d["intrinsics"]
    img_pts, img_valid = gmt.back_project(d["depth"])
    cam, pix = gmt.project(d["points_0"], np.eye(4, dtype=np.float32))
    rc = np.stack([samples[:, 0] // w, samples[:, 0] % w], 1).astype(np.float32)
    d3 = np.linalg.norm(img_pts[samples[:, 0]][:, None] - cam[samples[:, 1]][None], axis=-1)
    d2 = np.linalg.norm(rc[:, None] - pix[samples[:, 1]][None], axis=-1)
    pos = torch.tensor((d3 < cfg["matching_radius_3d"]) & (d2 < cfg["matching_radius_2d"]))
    neg = torch.tensor((d3 > cfg["fine_negative_radius_3d"]) | (d2 > cfg["fine_negative_radius_2d"]))
    table, sizes, _ = gm.gp.partition(d["points_0"], d["points_3"])
    table = table[:, : P["point"]["patch_points"]]
    mask, node_valid = table < len(d["points_0"]), sizes > 5
    levels = gmt.image_patches()
    image_valid = np.array([img_valid[f].any() for _, flat in levels for f in flat])

    def networks():
        l4, f_img = net.img_backbone(img, rec)
        stages, f_pcd = net.pcd_backbone(pts, tab, rec)
        ti, tp = net.transformer(l4, stages[3], pts[3], rec)
        return net.img_pyramid(ti, rec), F.normalize(tp, p=2, dim=1), f_img, f_pcd

    def run():
        nodes, pnodes, f_img, f_pcd = networks()
        if mode == "train":
            dist = torch.sqrt(torch.clamp(2 - 2 * nodes @ pnodes.t(), min=0) + 1e-8)
            coarse = gl.circle(dist, mn > 0.3, mn < 0.2, torch.sqrt(mn), cfg["coarse_log_scale"])
            fi = F.normalize(f_img[0].flatten(1).t()[pixel_ids], p=2, dim=1)
            fp = F.normalize(f_pcd[point_ids], p=2, dim=1)
            fd = torch.clamp((fi * fi).sum(1, keepdim=True) - 2 * fi @ fp.t() + (fp * fp).sum(1)[None], min=0)
            return coarse + gl.circle(fd, pos, neg, None, cfg["fine_log_scale"])
        rows, cols, _ = gmt.coarse(nodes.numpy(), pnodes.numpy(), image_valid, node_valid,
                                   m["coarse_topk"], m["coarse_threshold"], m["min_coarse_pairs"], torch.float32)
        fine_img = F.normalize(f_img[0].flatten(1).t(), p=2, dim=1).numpy()
        fine_pcd = F.normalize(f_pcd, p=2, dim=1).numpy()
        gmt.fine(list(zip(rows.tolist(), cols.tolist())), levels, table, mask, fine_img, fine_pcd,
                 m["fine_topk"], m["fine_score_threshold"], torch.float32)
        return None


def once():
    start = time.perf_counter()
    if mode == "train":
        net.zero_grad(set_to_none=True)
        run().backward()
    else:
        with torch.no_grad():
            run()
    return (time.perf_counter() - start) * 1e3


def peak_mib():
    """VmHWM of this process (getrusage's ru_maxrss survives exec, so it would report the
    parent bench's peak)."""
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


once()
best = min(once() for _ in range(runs))
print(f"{best:.1f} {peak_mib():.0f}")
