"""scipy cKDTree radius search on the same cloud as benches/geometry.rs (called by it)."""
import sys
import time

import numpy as np
from scipy.spatial import cKDTree

points = np.load(sys.argv[1]).astype(np.float64)
radius = float(sys.argv[2])
results = []  # median ms of build + query, 1 thread then all threads
for workers in (1, -1):
    times = []
    for _ in range(3):
        start = time.perf_counter()
        tree = cKDTree(points)
        tree.query_ball_point(points, radius, workers=workers, return_sorted=False)
        times.append((time.perf_counter() - start) * 1e3)
    results.append(sorted(times)[1])
print(" ".join(f"{t:.3f}" for t in results))
