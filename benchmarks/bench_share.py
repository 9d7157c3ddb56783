"""Sharing figures on a loopback S3 endpoint (moto's server): push, pull and verify
throughput (MB/s), local verify speed, and direct remote reads (starts/s).

    python benchmarks/bench_share.py [--voxel-size-m 0.05] [--repeats 3] [--workers 16] [--in-process]

Builds a demo-size store first (synth 2 scenes x 3 episodes -> import -> build-esdf ->
sample-goals -> publish) in a temp folder. moto runs in its own process by default (as
s3fs's test suite runs it), so the server does not compete with the client for one
interpreter; --in-process uses ThreadedMotoServer instead. moto is a Python server:
the figures bound what the client side costs, not what a real S3 endpoint gives.
"""

from __future__ import annotations

import argparse
import os
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

warnings.filterwarnings("ignore", message="Consolidated metadata")


def start_moto(in_process: bool):
    """(endpoint, stop): moto's S3 server on a free loopback port."""
    if in_process:
        import logging

        from moto.server import ThreadedMotoServer

        logging.getLogger("werkzeug").setLevel(logging.ERROR)
        server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
        server.start()
        host, port = server.get_host_and_port()
        return f"http://{host}:{port}", server.stop
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    endpoint = f"http://127.0.0.1:{port}"
    deadline = time.time() + 30
    while True:
        try:
            urllib.request.urlopen(f"{endpoint}/moto-api/", timeout=1)
            break
        except OSError:
            if time.time() > deadline or proc.poll() is not None:
                proc.kill()
                raise SystemExit("moto server did not start (pip install 'moto[server]')")
            time.sleep(0.1)

    def stop():
        proc.terminate()
        proc.wait(timeout=10)

    return endpoint, stop


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--voxel-size-m", type=float, default=0.05)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--workers", type=int, default=16)
    ap.add_argument("--reads", type=int, default=40, help="random starts read directly from S3")
    ap.add_argument("--in-process", action="store_true", help="ThreadedMotoServer in this process")
    args = ap.parse_args()
    for k, v in {"AWS_ACCESS_KEY_ID": "bench", "AWS_SECRET_ACCESS_KEY": "bench", "AWS_DEFAULT_REGION": "us-east-1"}.items():
        os.environ.setdefault(k, v)

    import numpy as np
    import s3fs

    from sidp_data import share
    from sidp_data.goals import GoalConfig, sample_goals
    from sidp_data.ingest import ImportConfig, import_episodes
    from sidp_data.maps import MapsConfig, build_esdf
    from sidp_data.store import Store
    from sidp_data.synth import SynthConfig, synthesize

    work = Path(tempfile.mkdtemp(prefix="bench_share_"))
    t = time.perf_counter()
    synthesize(work / "src", SynthConfig(scenes=2, episodes_per_scene=3, seed=0))
    import_episodes(work / "src", work / "store", ImportConfig(start_every=5))
    build_esdf(work / "store", MapsConfig(voxel_size_m=args.voxel_size_m))
    sample_goals(work / "store", GoalConfig(seed=0))
    pub = share.publish(work / "store")
    mb = pub.n_bytes / 1e6
    print(f"store: {pub.n_files} files, {mb:.1f} MB (built in {time.perf_counter() - t:.0f} s; voxel {args.voxel_size_m} m)")

    local = [share.verify(work / "store") for _ in range(args.repeats)]
    assert all(r.ok for r in local), local[0].problems

    endpoint, stop = start_moto(args.in_process)
    opts = {"client_kwargs": {"endpoint_url": endpoint}}
    try:
        s3fs.S3FileSystem(**opts).mkdir("bench")
        url = "s3://bench/store"
        push, pull, verify = [], [], []
        for i in range(args.repeats):
            push.append(share.push(work / "store", url, overwrite=i > 0, storage_options=opts, workers=args.workers))
            dest = work / f"pulled{i}"
            pull.append(share.pull(url, dest, storage_options=opts, workers=args.workers))
            shutil.rmtree(dest)
            rep = share.verify(url, storage_options=opts, workers=args.workers)
            assert rep.ok, rep.problems
            verify.append(rep)
        # The server's own ceiling: plain concurrent GETs of the same objects, no hashing, no disk.
        fs = s3fs.S3FileSystem(**opts)
        keys = [k for k in fs.find("bench/store")]
        raw = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            with ThreadPoolExecutor(args.workers) as pool:
                n = sum(map(len, pool.map(fs.cat_file, keys)))
            raw.append(n / 1e6 / (time.perf_counter() - t))
        store = Store.open(url, storage_options=opts)
        rng = np.random.default_rng(0)
        picks = [(sid, int(rng.integers(len(store.starts(sid))))) for sid in rng.choice(store.scenes, args.reads)]
        t = time.perf_counter()
        for sid, i in picks:
            store.start(sid, i)
        reads_s = time.perf_counter() - t
        t = time.perf_counter()
        for sid in store.scenes:
            store.esdf(sid).esdf_m
        esdf_s = time.perf_counter() - t
    finally:
        stop()

    def line(name, reps, attr="mb_per_s"):
        vals = [getattr(r, attr) for r in reps]
        return f"{name:<28} best {max(vals):7.1f} MB/s   median {statistics.median(vals):7.1f} MB/s   ({len(vals)} runs)"

    where = "in-process" if args.in_process else "own process"
    print(f"loopback S3: moto server ({where}) at {endpoint}, {args.workers} concurrent requests, {os.cpu_count()} CPUs")
    print(line("push (hash + upload)", push))
    print(line("pull (download + hash)", pull))
    print(line("verify s3:// (read + hash)", verify))
    print(line("verify local disk", local))
    print(f"{'plain GETs (server ceiling)':<28} best {max(raw):7.1f} MB/s   median {statistics.median(raw):7.1f} MB/s")
    print(f"{'remote read, random starts':<28} {args.reads / reads_s:7.1f} starts/s "
          f"({reads_s / args.reads * 1e3:.0f} ms each: 8 RGB frames + depth, sha256-checked)")
    print(f"{'remote read, whole ESDFs':<28} {len(store.scenes) / esdf_s:7.2f} scenes/s")
    shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
