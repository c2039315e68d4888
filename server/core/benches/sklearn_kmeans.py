#!/usr/bin/env python3
"""scikit-learn's KMeans on the data the `kmeans` criterion bench dumps.

    KMEANS_DUMP_DIR=/tmp/km cargo bench -p lidarspace-core --bench kmeans
    python3 server/core/benches/sklearn_kmeans.py /tmp/km

Times, for each data set (walls_100k_k30, intel_k300), the median of 5 runs of:
- KMeans(init="k-means++", n_init=1, tol=0): greedy k-means++ (as ours) + Lloyd to convergence;
- KMeans(init=<our seeds>, n_init=1, tol=0): the Lloyd phase alone, from exactly our seeds,
  with algorithm "lloyd" and "elkan";
each with all cores (default) and single-threaded (threadpoolctl). Not run in CI.
"""
import sys
import time

import numpy as np
from sklearn.cluster import KMeans
from threadpoolctl import threadpool_limits


def best_time(make, x, runs=5):
    times = []
    model = None
    for _ in range(runs):
        model = make()
        t = time.perf_counter()
        model.fit(x)
        times.append(time.perf_counter() - t)
    return float(np.median(times)), model


def main():
    d = sys.argv[1] if len(sys.argv) > 1 else "/tmp/km"
    for name, k in (("walls_100k_k30", 30), ("intel_k300", 300)):
        x = np.loadtxt(f"{d}/{name}.csv", delimiter=",")
        seeds = np.loadtxt(f"{d}/{name}_seeds.csv", delimiter=",")
        for threads in (None, 1):
            with threadpool_limits(limits=threads):
                label = "all cores" if threads is None else "1 thread"
                t, m = best_time(lambda: KMeans(k, init="k-means++", n_init=1, tol=0.0, max_iter=300, random_state=1), x)
                print(f"{name} n={len(x)} k={k} [{label}] k-means++ + lloyd: {t*1e3:.1f} ms, {m.n_iter_} iterations, inertia {m.inertia_:.6e}")
                for algo in ("lloyd", "elkan"):
                    t, m = best_time(lambda: KMeans(k, init=seeds, n_init=1, tol=0.0, max_iter=300, algorithm=algo), x)
                    print(f"{name} n={len(x)} k={k} [{label}] from our seeds, {algo}: {t*1e3:.1f} ms, {m.n_iter_} iterations, inertia {m.inertia_:.6e}")


if __name__ == "__main__":
    main()
