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


# (key, x shape, out channels, kernel, stride, padding): the same list as CASES in conv.rs.
CONV_CASES = [
    ("e2_3x3_128_240x320", (1, 128, 240, 320), 128, 3, 1, 1),
    ("e1_7x7s2_1_480x640", (1, 1, 480, 640), 128, 7, 2, 3),
    ("e3a_3x3s2_128_240x320", (1, 128, 240, 320), 256, 3, 2, 1),
    ("e3b_3x3_256_120x160", (1, 256, 120, 160), 256, 3, 1, 1),
    ("e4b_3x3_512_60x80", (1, 512, 60, 80), 512, 3, 1, 1),
    ("d4_1x1_512_60x80", (1, 512, 60, 80), 512, 1, 1, 0),
    ("d1_3x3_128_480x640", (1, 128, 480, 640), 128, 3, 1, 1),
    ("cpu_e2_3x3_32_120x160", (1, 32, 120, 160), 32, 3, 1, 1),
    ("cpu_e3b_3x3_64_60x80", (1, 64, 60, 80), 64, 3, 1, 1),
    ("cpu_e4b_3x3_128_30x40", (1, 128, 30, 40), 128, 3, 1, 1),
    ("cpu_d2_3x3_64_120x160", (1, 64, 120, 160), 64, 3, 1, 1),
    ("cpu_d1_3x3_32_240x320", (1, 32, 240, 320), 32, 3, 1, 1),
    ("cpu_pyr_3x3s2_128_24x32", (1, 128, 24, 32), 128, 3, 2, 1),
    ("cpu_pyr_3x3_128_12x16", (1, 128, 12, 16), 128, 3, 1, 1),
    ("cpu_pyr_1x1s2_128_24x32", (1, 128, 24, 32), 128, 1, 2, 0),
]


def conv(runs):
    for key, x_shape, o, k, stride, pad in CONV_CASES:
        c = x_shape[1]
        x = torch.randn(*x_shape, requires_grad=True)
        w = (torch.randn(o, c, k, k) / (c * k * k) ** 0.5).requires_grad_()
        b = torch.zeros(o, requires_grad=True)
        with torch.no_grad():
            ms = best_ms(lambda: torch.conv2d(x, w, b, stride=stride, padding=pad), runs)
            print(f"{key}_forward {ms:.4f}", flush=True)

        def forward_backward():
            y = torch.conv2d(x, w, b, stride=stride, padding=pad)
            torch.autograd.grad(y, [x, w, b], torch.ones_like(y))

        print(f"{key}_forward_backward {best_ms(forward_backward, runs):.4f}", flush=True)


if __name__ == "__main__":
    {"gemm": gemm, "conv": conv}[sys.argv[1]](int(sys.argv[2]))
