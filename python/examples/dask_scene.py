"""Match a scene on a Dask cluster and print the report with each process's peak memory.

    python python/examples/dask_scene.py LEFT.tif RIGHT.tif OUT.tif [--score S.tif]
        [--workers 2] [--scheduler tcp://host:8786] [--tile 1024] [--scales 1]

Without --scheduler a LocalCluster of --workers single-threaded worker processes runs on this
machine; with it the graph runs on that cluster (every worker needs the package, the model
folder and both views at the same paths).
"""

from __future__ import annotations

import argparse
import json
import resource


def peak_rss_mib() -> float:
    # Linux reports ru_maxrss in KiB
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("left")
    ap.add_argument("right")
    ap.add_argument("out")
    ap.add_argument("--score")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--scheduler", help="address of a running distributed scheduler")
    ap.add_argument("--tile", type=int, default=1024)
    ap.add_argument("--scales", help="e.g. 1 or 1,2 (default: the model's auto)")
    a = ap.parse_args()

    from distributed import Client, LocalCluster

    import cbem.dask

    if a.scheduler:
        client, cluster = Client(a.scheduler), None
    else:
        cluster = LocalCluster(n_workers=a.workers, threads_per_worker=1, dashboard_address=None)
        client = Client(cluster)
    try:
        opts = {} if a.scales is None else {"scales": a.scales}
        rep = cbem.dask.match_scene(a.left, a.right, a.out, score=a.score, client=client,
                                    tile=a.tile, **opts)
        rep["worker_peak_rss_mib"] = sorted(client.run(peak_rss_mib).values())
        rep["client_peak_rss_mib"] = peak_rss_mib()
        print(json.dumps(rep, indent=2))
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


if __name__ == "__main__":
    main()
