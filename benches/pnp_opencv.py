"""OpenCV side of benches/pnp.rs: runs cv2.solvePnPRansac with the reference settings of
docs/method/11-evaluation.md §11.2 (P3P, 50 000 iterations, 8 px, confidence 0.99) on every problem
the Rust bench wrote.

usage: pnp_opencv.py DIR   (DIR holds NAME.npy arrays (M, 5): row, col, x, y, z, and
                             intrinsics.txt "fx fy cx cy"); prints one JSON object per problem.
"""
import json
import pathlib
import sys
import time

import cv2
import numpy as np


def main():
    folder = pathlib.Path(sys.argv[1])
    fx, fy, cx, cy = map(float, (folder / "intrinsics.txt").read_text().split())
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)
    for path in sorted(folder.glob("*.npy")):
        corr = np.load(path).astype(np.float64)
        pts3d = np.ascontiguousarray(corr[:, 2:5])
        pts2d = np.ascontiguousarray(corr[:, [1, 0]])  # (row, col) -> (x, y)
        start = time.perf_counter()
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            pts3d, pts2d, K, np.zeros(4), iterationsCount=50000, reprojectionError=8.0,
            confidence=0.99, flags=cv2.SOLVEPNP_P3P)
        seconds = time.perf_counter() - start
        transform = None
        if rvec is not None and tvec is not None:
            T = np.eye(4)
            T[:3, :3] = cv2.Rodrigues(rvec)[0]
            T[:3, 3] = tvec.ravel()
            transform = T.tolist()
        n_inliers = 0 if inliers is None else int(len(inliers))
        print(json.dumps({"name": path.stem, "seconds": seconds, "transform": transform,
                          "inliers": n_inliers}), flush=True)


if __name__ == "__main__":
    main()
