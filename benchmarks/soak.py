"""Soak benchmark: hundreds of episodes on local workers, each worker's memory and descriptors sampled.

Run: ``python benchmarks/soak.py [--episodes 500] [--workers 2] [--out DIR] [--policy bc_transformer]``.
A fast scenario (no navigator, the oracle placer, teleport follower, the shipped policy by default)
runs ``--episodes`` episodes through ``ovmm.runner.run_scenario`` with local workers; a sampler
thread reads every worker's resident memory (``VmRSS``), open file descriptors and threads from
``/proc`` every ``--interval-s`` seconds, with the count of finished episodes. The table gives,
per worker, the values after warm-up (``--warmup`` episodes: every kitchen's environment is
built by then) and at the end, and the growth per 100 episodes from a least-squares line over
the samples after warm-up, relative to the value just after warm-up. Target: RSS and descriptors
within 5 % per 100 episodes, and every episode finished (none lost); threads are shown only.
"""

from __future__ import annotations  # noqa: I001  (ovmm sets MUJOCO_GL before mujoco loads)

import argparse
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

# Run as a script, this folder is first on sys.path; the repository root must be importable.
if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path[0] = str(Path(__file__).resolve().parents[1])

import numpy as np  # noqa: E402

from ovmm.bootstrap import prepare_process  # noqa: E402

prepare_process()  # the rendering backend, then the text stack, before anything renders
from ovmm.records import finished_episodes  # noqa: E402
from ovmm.runner import run_scenario  # noqa: E402
from ovmm.scenario import scenario_from_dict  # noqa: E402

GROWTH_TARGET = 0.05
TASKS = ["close_drawer", "turn_on_microwave", "close_single_door", "turn_on_sink_faucet", "turn_on_stove"]


def worker_pids(parent: int) -> list[int]:
    """Live child processes of ``parent`` that are episode workers (spawned Python processes)."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmdline = (entry / "cmdline").read_bytes()
        except OSError:
            continue
        ppid = int(stat[stat.rindex(")") + 2:].split()[1])
        if ppid == parent and b"multiprocessing" in cmdline and b"resource_tracker" not in cmdline:
            out.append(int(entry.name))
    return sorted(out)


def sample(pid: int) -> dict | None:
    """RSS (MiB), open descriptors and threads of one process, or None if it is gone."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
        fds = len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return None
    fields = dict(line.split(":", 1) for line in status.splitlines() if ":" in line)
    return {"rss_mib": int(fields["VmRSS"].split()[0]) / 1024, "fds": fds, "threads": int(fields["Threads"])}


def growth_per_100(episodes: np.ndarray, values: np.ndarray) -> float:
    """Slope of a least-squares line through (episodes, values), per 100 episodes."""
    if len(episodes) < 3 or np.ptp(episodes) == 0:
        return float("nan")
    return float(np.polyfit(episodes, values, 1)[0] * 100)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=500)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--warmup", type=int, default=50, help="episodes before growth is measured")
    p.add_argument("--interval-s", type=float, default=2.0)
    p.add_argument("--policy", default="bc_transformer", choices=["bc_transformer", "scripted_expert"])
    p.add_argument("--out", default=None, help="run directory (default: a temporary one)")
    args = p.parse_args(argv)
    cells = len(TASKS) * 5
    scenario = scenario_from_dict({
        "name": "soak", "tasks": TASKS, "layouts": [0, 1, 2, 3, 4], "episodes": -(-args.episodes // cells),
        "seed": 9000, "navigator": {"type": "none"}, "placer": {"type": "oracle"},
        "follower": {"type": "teleport"}, "policy": {"type": args.policy}, "record": {"rerun": False},
    }, source="benchmarks/soak.py")
    out = Path(args.out or tempfile.mkdtemp(prefix="ovmm_soak_"))
    samples: list[tuple[float, int, int, dict]] = []  # time, episodes done, pid, sample
    stop = threading.Event()

    def sampler():
        while not stop.is_set():
            done = len(list((out / "episodes").glob("[0-9]" * 4))) if (out / "episodes").is_dir() else 0
            for pid in worker_pids(os.getpid()):
                s = sample(pid)
                if s is not None:
                    samples.append((time.perf_counter(), done, pid, s))
            stop.wait(args.interval_s)

    thread = threading.Thread(target=sampler, daemon=True)
    t0 = time.perf_counter()
    thread.start()
    try:
        run_scenario(scenario, out, workers=args.workers, progress=False)
    finally:
        stop.set()
        thread.join()
    wall_s = time.perf_counter() - t0
    total = scenario.episodes * cells
    finished = len(finished_episodes(out))
    print(f"soak: {finished} of {total} episodes finished in {wall_s / 60:.1f} min on {args.workers} workers "
          f"(policy {args.policy}; run directory {out})")
    print(f"{'worker pid':>10} {'metric':>8} {'after warm-up':>14} {'end':>10} "
          f"{'growth / 100 ep':>16}  target")
    ok = finished == total
    for pid in sorted({s[2] for s in samples}):
        rows = [(done, s) for _, done, q, s in samples if q == pid]
        late = [(done, s) for done, s in rows if done >= args.warmup]
        if len(late) < 3:
            print(f"{pid:>10}  too few samples after warm-up ({len(late)})")
            continue
        eps = np.array([d for d, _ in late], dtype=float)
        for key, unit in (("rss_mib", "MiB"), ("fds", ""), ("threads", "")):
            vals = np.array([s[key] for _, s in late], dtype=float)
            g = growth_per_100(eps, vals)
            base = float(np.median(vals[: max(3, len(vals) // 10)]))  # just after warm-up
            rel = g / base if base else float("nan")
            # Threads come and go with the work (no target); memory and descriptors must stay flat.
            met = abs(rel) <= GROWTH_TARGET if key != "threads" and np.isfinite(rel) else None
            ok &= bool(met) if met is not None else True
            verdict = "-" if met is None else "met" if met else "MISSED"
            print(f"{pid:>10} {key:>8} {base:>11.1f}{unit:>3} {vals[-1]:>7.1f}{unit:>3} "
                  f"{g:>+10.2f} ({100 * rel:+.1f} %)  {verdict}")
    print(f"target (every episode finished, growth within {100 * GROWTH_TARGET:.0f} % per 100 episodes): "
          f"{'met' if ok else 'MISSED'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
