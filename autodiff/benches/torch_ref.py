"""PyTorch companion of the autodiff benches: same shapes, 2 threads, best wall time of RUNS
(see best_ms in common/mod.rs for why the best).

Usage: torch_ref.py gemm|conv RUNS. Prints one `key milliseconds` line per measurement; the Rust
benches (gemm.rs, conv.rs) run this and print both figures side by side.
"""

import sys
import time

import torch

torch.set_num_threads(2)
torch.manual_seed(0)


def best_ms(fn, runs):
    fn()  # warm-up
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        fn()
        times.append((time.perf_counter() - start) * 1e3)
    return min(times)


def gemm(runs):
    for m, k, n in [(256, 256, 256), (1024, 1024, 1024), (2048, 2048, 2048), (16384, 1152, 128)]:
        for variant in ("nn", "tn", "nt"):
            a = torch.randn((k, m) if variant[0] == "t" else (m, k))
            b = torch.randn((n, k) if variant[1] == "t" else (k, n))
            op_a = a.t() if variant[0] == "t" else a
            op_b = b.t() if variant[1] == "t" else b
            print(f"gemm_{m}x{k}x{n}_{variant} {best_ms(lambda: op_a @ op_b, runs):.4f}", flush=True)


def conv(runs):
    x = torch.randn(1, 128, 240, 320, requires_grad=True)
    w = (torch.randn(128, 128, 3, 3) / 34.0).requires_grad_()
    b = torch.zeros(128, requires_grad=True)
    upstream = torch.randn(1, 128, 240, 320)
    with torch.no_grad():
        print(f"conv_forward {best_ms(lambda: torch.conv2d(x, w, b, padding=1), runs):.4f}", flush=True)

    def forward_backward():
        y = torch.conv2d(x, w, b, padding=1)
        torch.autograd.grad(y, [x, w, b], upstream)

    print(f"conv_forward_backward {best_ms(forward_backward, runs):.4f}", flush=True)


if __name__ == "__main__":
    {"gemm": gemm, "conv": conv}[sys.argv[1]](int(sys.argv[2]))
