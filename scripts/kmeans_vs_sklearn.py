"""scikit-learn's k-means on an exported .npy: one k-means++ init, Lloyd, random_state 0.

Usage: kmeans_vs_sklearn.py POINTS.npy K
Prints one JSON line like benches/kmeans.rs: seconds of `fit` alone, inertia, iterations.
"""
import json
import sys
import time

import numpy as np
import sklearn
from sklearn.cluster import KMeans
from threadpoolctl import threadpool_info

points = np.load(sys.argv[1])
k = int(sys.argv[2])
km = KMeans(n_clusters=k, init="k-means++", n_init=1, random_state=0, algorithm="lloyd")
t = time.perf_counter()
km.fit(points)
secs = time.perf_counter() - t
threads = max((p.get("num_threads", 1) for p in threadpool_info()), default=1)
print(json.dumps({
    "impl": f"scikit-learn {sklearn.__version__} k-means++ n_init=1",
    "n": int(points.shape[0]), "k": k, "restarts": 1,
    "seconds": round(secs, 3), "inertia": round(float(km.inertia_), 6),
    "iterations": int(km.n_iter_), "threads": threads,
}))
