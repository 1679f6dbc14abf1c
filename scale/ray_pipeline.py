#!/usr/bin/env python3
"""Run a `pipeline` command on a Ray cluster, with the `pipeline` binary as the unit of work.

    scale/ray_pipeline.py [--address ADDR] [--pipeline PATH] [--ingest-tasks N] -- <pipeline arguments>

for example

    scale/ray_pipeline.py --address 10.0.0.5:6379 -- run forecast --input /shared/opensky --workdir /shared/work --until window
    scale/ray_pipeline.py -- ingest dump /shared/opensky/2022-06 --store /shared/store
    scale/ray_pipeline.py -- run tracking --config pipelines/tracking.toml --workdir /shared/tracking

What becomes tasks (each one `pipeline` process; see ARCHITECTURE.md, "Past one machine"):

* ingest (`ingest dump`, or `run forecast --input`): the input files, sorted by name (OpenSky's
  hourly dumps sort by hour), in N contiguous ranges; task i ingests its range into its own
  shard store, then one task runs `pipeline ingest merge` into the target store. The merge keeps
  each (icao24, time) once, from the first shard that holds it, as one ingest of all the files
  keeps it from the first batch; a source two tasks both read is stored once (the manifest is
  keyed by content hash).
* `run forecast` after ingest: one task (clean chains its carry from hour to hour, so the ETL is
  one process, partition-wise and incremental inside; training and evaluation follow in it). It
  asks for a GPU when the config's `models.device` is one.
* `run tracking` / `run planning`: one task per dataset (maze), each in `<workdir>/<name>/`, then
  one `pipeline report` task: one report from the union of their rows in `<workdir>/report/`.
* anything else: one task.

Every task is idempotent and writes atomically (the store's content-hash parts and manifest, the
stages' fingerprints and ledgers), so a task Ray retries after its node died, or a driver run
again after it was killed, redoes only what is missing. A task's `pipeline` process dies with the
Ray worker that started it (PR_SET_PDEATHSIG), so a retry never races an orphan.

Paths are resolved against the driver's working directory and must be readable by every node (a
shared or object file system mounted at the same path); the binary must be at the same path on
every node (`--pipeline`, default: `pipeline` on PATH).

Exit status: 0 done, 2 done but some input files were skipped (as `pipeline`), 1 error.
"""

from __future__ import annotations

import argparse
import ctypes
import os
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import ray

def die_with_parent() -> None:
    """In the child, before exec: SIGKILL when the Ray worker that started us dies."""
    ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG


@ray.remote(max_retries=3)
def run_pipeline(binary: str, argv: list[str], cwd: str) -> tuple[int, str]:
    """One `pipeline` process; exit status 0 or 2 (some inputs skipped) is success."""
    p = subprocess.run([binary, "--no-progress", *argv], cwd=cwd, capture_output=True, text=True, preexec_fn=die_with_parent)
    out = p.stdout + p.stderr
    if p.returncode not in (0, 2):
        raise RuntimeError(f"pipeline {' '.join(argv)} exited {p.returncode}:\n{out[-4000:]}")
    return p.returncode, out


def ranges(files: list[str], n: int) -> list[list[str]]:
    """n contiguous, nearly equal ranges (fewer when there are fewer files)."""
    n = max(1, min(n, len(files)))
    q, r = divmod(len(files), n)
    out, start = [], 0
    for i in range(n):
        end = start + q + (i < r)
        out.append(files[start:end])
        start = end
    return out


def take(argv: list[str], flag: str, many: bool = False) -> tuple[list[str], list[str] | str | None]:
    """Removes `flag` and its value(s) from argv; returns (rest, value)."""
    if flag not in argv:
        return argv, None
    i = argv.index(flag)
    j = i + 1
    while j < len(argv) and not argv[j].startswith("--") and (many or j == i + 1):
        j += 1
    values = argv[i + 1 : j]
    return argv[:i] + argv[j:], (values if many else (values[0] if values else None))


class Driver:
    def __init__(self, binary: str, ingest_tasks: int, task_cpus: float):
        self.binary, self.ingest_tasks, self.task_cpus = binary, ingest_tasks, task_cpus
        self.cwd = os.getcwd()
        self.skipped = False

    def wait(self, refs: list) -> list[str]:
        outs = []
        for rc, out in ray.get(refs):
            self.skipped |= rc == 2
            outs.append(out)
        return outs

    def submit(self, argv: list[str], gpus: float = 0):
        return run_pipeline.options(num_cpus=self.task_cpus, num_gpus=gpus).remote(self.binary, argv, self.cwd)

    def task(self, argv: list[str], gpus: float = 0) -> str:
        out = self.wait([self.submit(argv, gpus)])[0]
        sys.stdout.write(out)
        return out

    def input_files(self, inputs: list[str]) -> list[str]:
        """The files `pipeline ingest dump` would read (its own walk; those it skips it names)."""
        p = subprocess.run([self.binary, "ingest", "list", *inputs], capture_output=True, text=True)
        sys.stderr.write(p.stderr)
        if p.returncode not in (0, 2):
            raise SystemExit(p.returncode)
        self.skipped |= p.returncode == 2
        return p.stdout.splitlines()

    def ingest(self, inputs: list[str], store: Path, shards: Path) -> None:
        files = self.input_files(inputs)
        if not files:
            raise SystemExit(f"error: no OpenSky files found under {inputs}")
        parts = ranges(files, self.ingest_tasks)
        dirs = [shards / f"{i:04d}" for i in range(len(parts))]
        refs = [self.submit(["ingest", "dump", *fs, "--store", str(d)]) for fs, d in zip(parts, dirs)]
        t0 = time.monotonic()
        for d, out in zip(dirs, self.wait(refs)):
            line = next((l for l in out.splitlines() if l.startswith("ingest:")), out.strip()[-200:])
            print(f"shard {d.name}: {line}")
        print(f"ingest: {len(files)} files in {len(parts)} tasks, {time.monotonic() - t0:.1f} s")
        self.task(["ingest", "merge", *map(str, dirs), "--store", str(store)])
        # The shards served their purpose once merged (a re-run re-ingests, and the merge adds nothing).
        shutil.rmtree(shards, ignore_errors=True)

    def run(self, argv: list[str]) -> None:
        if argv[:2] == ["ingest", "dump"]:
            rest, store = take(argv[2:], "--store")
            if store is None:
                raise SystemExit("error: ingest dump needs --store")
            self.ingest(rest, Path(store), Path(f"{store}.shards"))
        elif argv[:1] == ["run"] and len(argv) > 1 and argv[1] == "forecast":
            self.forecast(argv)
        elif argv[:1] == ["run"] and len(argv) > 1 and argv[1] in ("tracking", "planning"):
            self.per_dataset(argv)
        else:
            self.task(argv, gpus=self.gpus(self.config(argv)))

    def config(self, argv: list[str]) -> dict:
        path = None
        if "--config" in argv:
            path = Path(argv[argv.index("--config") + 1])
        elif len(argv) > 1 and Path(f"pipelines/{argv[1]}.toml").is_file():
            path = Path(f"pipelines/{argv[1]}.toml")
        return tomllib.loads(path.read_text()) if path else {}

    @staticmethod
    def gpus(cfg: dict) -> float:
        return 1.0 if cfg.get("models", {}).get("device", "flex") in ("wgpu", "cuda") else 0.0

    @staticmethod
    def workdir(argv: list[str], cfg: dict, domain: str) -> Path:
        if "--workdir" in argv:
            return Path(argv[argv.index("--workdir") + 1])
        return Path(cfg.get("run", {}).get("workdir", f"work/{domain}"))

    def forecast(self, argv: list[str]) -> None:
        cfg = self.config(argv)
        work = self.workdir(argv, cfg, "forecast")
        rest, inputs = take(argv, "--input", many=True)
        if inputs is None and "--store" not in argv and not cfg.get("run", {}).get("store"):
            inputs = cfg.get("run", {}).get("input")
        if inputs:
            store = work / "store"
            self.ingest(inputs, store, work / "_ray" / "ingest")
            rest = [*rest, "--store", str(store)]
        self.task(rest, gpus=self.gpus(cfg))

    def per_dataset(self, argv: list[str]) -> None:
        domain = argv[1]
        flag, key, every = ("--dataset", "datasets", ["low", "medium", "high"]) if domain == "tracking" else ("--maze", "mazes", ["umaze", "medium", "large"])
        cfg = self.config(argv)
        rest, chosen = take(argv, flag)
        names = every if chosen == "all" else [chosen] if chosen else cfg.get("run", {}).get(key, every)
        work = self.workdir(argv, cfg, domain)
        rest, _ = take(rest, "--workdir")
        refs = [self.submit([*rest, flag, n, "--workdir", str(work / n)], self.gpus(cfg)) for n in names]
        for n, out in zip(names, self.wait(refs)):
            print(f"--- {domain} {n} ({work / n})\n{out.rstrip()}")
        # One report from the union of the parts' rows, in <workdir>/report/.
        self.task(["report", *rest[1:], "--workdir", str(work), "--parts", *(str(work / n) for n in names)])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], usage="%(prog)s [options] -- <pipeline arguments>")
    ap.add_argument("--address", help="the Ray cluster (default: RAY_ADDRESS, else a local one-node Ray)")
    ap.add_argument("--pipeline", help="the pipeline binary, at this path on every node (default: `pipeline` on PATH)")
    ap.add_argument("--ingest-tasks", type=int, default=0, help="ingest tasks (default: the cluster's CPUs)")
    ap.add_argument("--task-cpus", type=float, default=1.0, help="CPUs Ray reserves per task (pipeline uses what the node has)")
    ap.add_argument("argv", nargs=argparse.REMAINDER, help="the pipeline command and its arguments")
    a = ap.parse_args()
    argv = a.argv[1:] if a.argv[:1] == ["--"] else a.argv
    if not argv:
        ap.error("name the pipeline command, e.g. -- run forecast --until window")
    binary = a.pipeline or shutil.which("pipeline")
    if not binary or not Path(binary).is_file():
        ap.error(f"no pipeline binary at {a.pipeline!r}" if a.pipeline else "no `pipeline` on PATH: pass --pipeline PATH")
    ray.init(address=a.address, logging_level="WARNING", log_to_driver=False)
    tasks = a.ingest_tasks or max(1, int(ray.cluster_resources().get("CPU", 1)))
    driver = Driver(str(Path(binary).resolve()), tasks, a.task_cpus)
    try:
        driver.run(argv)
    except ray.exceptions.RayTaskError as e:
        print(f"error: {e.cause if hasattr(e, 'cause') else e}", file=sys.stderr)
        return 1
    return 2 if driver.skipped else 0


if __name__ == "__main__":
    sys.exit(main())
