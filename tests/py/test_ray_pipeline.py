#!/usr/bin/env python3
"""scale/ray_pipeline.py on a real Ray cluster of two nodes on loopback (a head and one more).

    python3 tests/py/test_ray_pipeline.py PIPELINE_BINARY

Checks, each against a local run of the same command on the same data:
1. the committed sample through `run forecast --until window` in 4 ingest tasks + merge: the same
   windows (every column, every row) and the same raw store rows, each (icao24, time) once;
2. a tiny tracking config, one task per dataset, then one report of both: its metric rows and
   its report text equal the local two-dataset run's (but for run ids and timings);
3. a worker node killed (kill -9 of its raylet and workers) while ingest tasks run on it: Ray
   retries them elsewhere, and the windows and store are still the local run's;
4. the driver killed mid-run and started again: it completes from what is done, same windows.
"""

from __future__ import annotations

import difflib
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from ray.cluster_utils import Cluster

REPO = Path(__file__).resolve().parents[2]
DRIVER = REPO / "scale" / "ray_pipeline.py"
SAMPLE = REPO / "data" / "opensky"


def run(cmd: list[str], **kw) -> str:
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, **kw)
    assert p.returncode == 0, f"{' '.join(map(str, cmd))} exited {p.returncode}:\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}"
    return p.stdout


def windows(work: Path) -> dict[str, pa.Table]:
    return {sp: pq.read_table(work / "window" / f"{sp}.parquet") for sp in ("train", "val", "test")}


def store_rows(store: Path) -> pa.Table:
    files = sorted((store / "states").rglob("part-*.parquet"))
    t = pa.concat_tables([pq.read_table(f, partitioning=None) for f in files])
    return t.sort_by([("icao24", "ascending"), ("time", "ascending")])


def same_windows(local: Path, other: Path, what: str) -> None:
    a, b = windows(local), windows(other)
    for sp in a:
        assert a[sp].num_rows > 0, f"{local}: no {sp} windows"
        assert a[sp].schema == b[sp].schema, f"{what}: {sp} schema differs"
        assert a[sp].equals(b[sp]), f"{what}: {sp} windows differ ({a[sp].num_rows} vs {b[sp].num_rows} rows)"
    sa, sb = store_rows(local / "store"), store_rows(other / "store")
    keys = pc.binary_join_element_wise(sb["icao24"], pc.cast(sb["time"], pa.string()), ":")
    assert len(pc.unique(keys)) == sb.num_rows, f"{what}: a key is stored twice"
    assert sa.equals(sb), f"{what}: store rows differ ({sa.num_rows} vs {sb.num_rows})"
    print(f"ok: {what}: {sum(t.num_rows for t in b.values())} windows and {sb.num_rows} store rows equal the local run's")


def shard_manifests(work: Path) -> int:
    return len(list((work / "_ray" / "ingest").glob("*/_manifest/*.json")))


def running(pid: int) -> bool:
    """Whether `pid` exists and is not a zombie (killed, waiting to be reaped)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


def tasks_under(raylet: int, binary: str) -> list[int]:
    """`pipeline` processes started by a worker of the node whose raylet is `raylet`."""
    def ppid(pid: int) -> int:
        try:
            return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            return -1
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                exe = os.readlink(d / "exe")
            except OSError:
                continue
            if exe == binary and ppid(ppid(int(d.name))) == raylet:
                out.append(int(d.name))
    return out


def driver_cmd(address: str, binary: str, work: Path, tasks: int) -> list[str]:
    return [sys.executable, str(DRIVER), "--address", address, "--pipeline", binary, "--ingest-tasks", str(tasks), "--",
            "run", "forecast", "--input", str(SAMPLE), "--workdir", str(work), "--until", "window"]


def tiny_tracking(d: Path) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    p = d / "tracking.toml"
    p.write_text(
        f'[run]\nworkdir = "{d / "work"}"\nterrain = "{REPO / "data/prisoner/forest.png"}"\ndatasets = ["low", "medium"]\n'
        "[simulate]\ntrain_seeds = [0, 12]\nval_seeds = [400, 403]\ntest_seeds = [500, 504]\n"
        "[window]\ntrain_stride = 10\neval_stride = 20\n[models]\nsampling_steps = 2\nddpm_sampling_steps = 2\n"
        "[models.unet]\ndim = 8\ndim_mults = [1, 2]\ntransition_dim = 2\nglobal_dim = 3\nhistory_dim = 6\n"
        "[models.train]\nsteps = 4\nbatch_size = 8\naccumulate = 1\nval_every = 2\nval_windows = 8\ncheckpoint_every = 2\nema_start = 1\n"
        "[evaluate]\nseeds = 2\nk = 4\neval_windows = 6\nsteps_study = [1, 3]\nsteps_study_windows = 2\nmap_windows = 1\n"
        "[evaluate.particle_filter]\nparticles = 40\n"
    )
    return p


def comparable(t: pa.Table) -> pa.Table:
    """Metric rows without wall-clock timings (they differ run to run), in a fixed order."""
    t = t.filter(pc.invert(pc.is_in(t["unit"], pa.array(["s", "ms", "windows/s", "samples/s"]))))
    cols = [c for c in t.column_names if c != "value"]
    return t.sort_by([(c, "ascending") for c in cols])


def main() -> None:
    binary = str(Path(sys.argv[1]).resolve())
    # Both nodes on this machine (Ray gives them its own address; their traffic stays local).
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    worker = cluster.add_node(num_cpus=1)
    cluster.wait_for_nodes()
    address = cluster.address
    print(f"ray cluster on {address}: {len(cluster.list_all_nodes())} nodes")
    try:
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            local = tmp / "local"
            run([binary, "--no-progress", "run", "forecast", "--input", str(SAMPLE), "--workdir", str(local), "--until", "window"])

            # 1. The same windows from 4 ingest tasks on two nodes.
            out = run(driver_cmd(address, binary, tmp / "ray", 4))
            assert "in 4 tasks" in out and "ingest merge:" in out, out
            same_windows(local, tmp / "ray", "two-node run")
            assert not (tmp / "ray" / "_ray" / "ingest").exists(), "the shards are removed once merged"

            # 2. Tracking, one task per dataset: the union of their rows is the local run's.
            cfg = tiny_tracking(tmp / "trk")
            run([binary, "--no-progress", "run", "tracking", "--config", str(cfg), "--workdir", str(tmp / "trk" / "local")])
            out = run([sys.executable, str(DRIVER), "--address", address, "--pipeline", binary, "--",
                       "run", "tracking", "--config", str(cfg), "--workdir", str(tmp / "trk" / "ray")])
            want = comparable(pq.read_table(tmp / "trk" / "local" / "evaluate" / "metrics.parquet"))
            got = comparable(pq.read_table(tmp / "trk" / "ray" / "report" / "metrics.parquet"))
            assert set(pc.unique(got["dataset"]).to_pylist()) == {"low", "medium"}, got["dataset"]
            assert want.num_rows > 0 and want.equals(got), f"tracking rows differ: {want.num_rows} local vs {got.num_rows} on the cluster"
            # One report of both, as the local run's: the same text but for its run id and timings.
            def text(work: Path) -> list[str]:
                out, timed = [], False
                for line in (work / "report" / "report.md").read_text().replace(str(work), "WORKDIR").splitlines():
                    line = re.sub(r"\d{8}T\d{6}Z-[0-9a-f]{8}", "RUN", line)
                    timed = line.startswith("|") and (timed or "ms per" in line)
                    # A table of timings: its last column is wall-clock, the rest must agree.
                    out.append(line.rsplit("|", 2)[0] if timed else line)
                return out
            want_md, got_md = text(tmp / "trk" / "local"), text(tmp / "trk" / "ray")
            assert len(want_md) > 20 and want_md == got_md, "\n".join(difflib.unified_diff(want_md, got_md, lineterm=""))
            print(f"ok: tracking on two tasks: {got.num_rows} metric rows and one report equal the local run's ({len(got_md)} lines compared)")

            # 3. kill -9 the worker node while ingest tasks run on it; Ray retries them on the head.
            work = tmp / "fault"
            drv = subprocess.Popen(driver_cmd(address, binary, work, 16), cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            raylet = worker.all_processes["raylet"][0].process.pid
            deadline = time.monotonic() + 120
            while not (on_node := tasks_under(raylet, binary)) and drv.poll() is None and time.monotonic() < deadline:
                time.sleep(0.05)
            assert drv.poll() is None and on_node, "no ingest task ran on the worker node before the driver finished"
            cluster.remove_node(worker, allow_graceful=False)
            # Dying takes a moment on a loaded machine (a CI run of 2 cores measured over 1 s),
            # and a dead process not yet reaped is a zombie, not a survivor.
            deadline = time.monotonic() + 30
            while (alive := [p for p in on_node if running(p)]) and time.monotonic() < deadline:
                time.sleep(0.1)
            assert not alive, f"a task's pipeline process outlived its killed node by 30 s: {alive}"
            print(f"killed the worker node (kill -9) while it ran ingest task(s) {on_node}; {shard_manifests(work)} shard sources stored by then")
            out, _ = drv.communicate(timeout=600)
            assert drv.returncode == 0, out
            same_windows(local, work, "run with its worker node killed")
            cluster.add_node(num_cpus=1)
            cluster.wait_for_nodes()

            # 4. kill -9 the driver mid-run, then start it again: it completes from what is done.
            work = tmp / "restart"
            drv = subprocess.Popen(driver_cmd(address, binary, work, 16), cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            deadline = time.monotonic() + 120
            while shard_manifests(work) < 2 and drv.poll() is None and time.monotonic() < deadline:
                time.sleep(0.05)
            assert drv.poll() is None, "the driver finished before the kill"
            done = shard_manifests(work)
            os.kill(drv.pid, signal.SIGKILL)
            drv.wait()
            out = run(driver_cmd(address, binary, work, 16))
            again = sum(int(n) for n in re.findall(r"^shard \d+: ingest: \d+ files \(\d+ new, (\d+) already stored", out, re.M))
            assert again >= done, f"the restarted driver re-read sources already stored ({again} of {done} found stored):\n{out}"
            same_windows(local, work, f"driver killed after {done} shard sources and started again")
    finally:
        cluster.shutdown()


if __name__ == "__main__":
    main()
