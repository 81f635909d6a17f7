"""Episode speed: wall time against time inside MuJoCo, and episodes per hour with 1 and 2 workers.

Run: ``python benchmarks/episode.py [--episodes N]``. Uses the fast scenario (no navigator,
oracle placer, teleport, scripted expert) so the harness's own overhead is what is measured, and
the smoke scenario (semantic navigator, reachability placer, pose-tracking follower) for the
full loop. Targets: the harness adds at most 15 % over MuJoCo's own stepping and rendering time;
two workers give at least 1.8x one.
"""

from __future__ import annotations  # noqa: I001  (ovmm sets MUJOCO_GL before mujoco loads)

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

# Run as a script, this folder is first on sys.path and benchmarks/nav.py would shadow the nav package.
if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path[0] = str(Path(__file__).resolve().parents[1])

from ovmm.bootstrap import prepare_process  # noqa: E402

prepare_process()  # the rendering backend, then the text stack, before anything renders
from ovmm.records import read_records  # noqa: E402
from ovmm.runner import run_scenario  # noqa: E402
from ovmm.scenario import load_scenario  # noqa: E402

ROOT = Path(__file__).parents[1]
FAST = """
name: bench_fast
tasks: [close_drawer, turn_on_stove, turn_on_microwave, turn_on_sink_faucet]
layouts: [0, 1]
episodes: {episodes}
seed: 11
navigator: {{type: none}}
placer: {{type: oracle}}
follower: {{type: teleport}}
policy: {{type: scripted_expert}}
record: {{rerun: false}}
"""


def _measure(scenario, out: Path, workers: int) -> dict:
    t = time.perf_counter()
    run_scenario(scenario, out, workers=workers, progress=False)
    wall = time.perf_counter() - t
    records = read_records(out)
    ep_wall = sum(r["wall_s"] for r in records)
    ep_sim = sum(r["sim_s"] for r in records)
    # Steady state: from the first episode's start to the last one's end, so worker start-up
    # (imports, building the stages: ~8 s a process) is left out, as it is in an hour-long run.
    span = max(r["finished_unix_s"] for r in records) - min(r["started_unix_s"] for r in records)
    return {"episodes": len(records), "run_wall_s": wall, "episode_wall_s": ep_wall, "mujoco_s": ep_sim,
            "episodes_per_hour_with_startup": 3600 * len(records) / wall,
            "steady_span_s": span, "episodes_per_hour": 3600 * len(records) / span}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--episodes", type=int, default=4, help="episodes per (task, layout) cell")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "fast.yaml"
        path.write_text(FAST.format(episodes=args.episodes))
        scenario = load_scenario(path)
        one = _measure(scenario, Path(tmp) / "w1", 1)
        two = _measure(scenario, Path(tmp) / "w2", 2)
        smoke = _measure(load_scenario(ROOT / "scenarios" / "smoke.yaml"), Path(tmp) / "smoke", 1)
    print(json.dumps({"fast_1_worker": one, "fast_2_workers": two, "smoke": smoke}, indent=2))
    print(f"{'measure':<58}{'value':>10}{'target':>10}")
    print(f"{'fast: episode wall / MuJoCo stepping+rendering (ratio)':<58}"
          f"{one['episode_wall_s'] / one['mujoco_s']:>10.2f}{'1.15':>10}")
    print(f"{'smoke: episode wall / MuJoCo stepping+rendering (ratio)':<58}"
          f"{smoke['episode_wall_s'] / smoke['mujoco_s']:>10.2f}")
    print(f"{'episodes per hour, 1 worker (steady state)':<58}{one['episodes_per_hour']:>10.0f}")
    print(f"{'episodes per hour, 2 workers (steady state)':<58}{two['episodes_per_hour']:>10.0f}")
    print(f"{'2 workers / 1 worker, steady state (ratio)':<58}"
          f"{two['episodes_per_hour'] / one['episodes_per_hour']:>10.2f}{'1.80':>10}")
    print(f"{'2 workers / 1 worker, start-up included (ratio)':<58}"
          f"{two['episodes_per_hour_with_startup'] / one['episodes_per_hour_with_startup']:>10.2f}")


if __name__ == "__main__":
    main()
