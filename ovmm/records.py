"""Run directories and episode records on disk.

Layout of a run directory::

    RUN/scenario.json        the resolved scenario (a re-run must resolve to the same one)
    RUN/versions.json        package versions and artifact hashes used
    RUN/episodes/0007/       one finished episode: record.json (+ replay.npz, ego.npz, *.rrd)
    RUN/results.csv          one row per finished episode (rebuilt from the records)
    RUN/summary.json         per-task navigation and manipulation success with Wilson intervals

An episode directory appears only when the episode is complete: it is written under a temporary
name and renamed into place, so a killed run never leaves half an episode and a resumed run never
counts one twice.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import tempfile
from importlib import metadata
from pathlib import Path

EPISODE_DIGITS = 4
_VERSIONED = ("ovmm", "torch", "numpy", "mujoco", "robosuite", "ompl", "open_clip_torch", "rerun-sdk")


class RunDirError(RuntimeError):
    """A run directory that cannot be used for this scenario."""


def episode_dir_name(index: int) -> str:
    """Directory name of episode ``index``."""
    return f"{index:0{EPISODE_DIGITS}d}"


def prepare_run_dir(run_dir: Path, scenario_dict: dict, artifacts: dict[str, str]) -> None:
    """Create the run directory, or check that an existing one belongs to the same scenario."""
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "episodes").mkdir(exist_ok=True)
    path = run_dir / "scenario.json"
    if path.exists():
        existing = json.loads(path.read_text())
        if existing != scenario_dict:
            diff = sorted(k for k in set(existing) | set(scenario_dict)
                          if existing.get(k) != scenario_dict.get(k))
            raise RunDirError(f"{run_dir} holds a run of a different scenario (fields differ: {diff}); "
                              "pass another --out, or remove that directory to start over")
    else:
        _write_json_atomic(path, scenario_dict)
    versions = {name: _version(name) for name in _VERSIONED}
    _write_json_atomic(run_dir / "versions.json", {"packages": versions, "artifacts": artifacts})


def _version(name: str) -> str | None:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def finished_episodes(run_dir: Path) -> set[int]:
    """Indices of episodes whose record is complete."""
    out = set()
    for d in (run_dir / "episodes").glob("[0-9]" * EPISODE_DIGITS):
        if (d / "record.json").is_file():
            out.add(int(d.name))
    return out


def write_episode(run_dir: Path, index: int, record: dict, files: dict[str, bytes | Path]) -> Path:
    """Write one finished episode atomically: a temporary directory renamed into place."""
    episodes = run_dir / "episodes"
    final = episodes / episode_dir_name(index)
    tmp = Path(tempfile.mkdtemp(prefix=f".{episode_dir_name(index)}.", dir=episodes))
    try:
        for name, content in files.items():
            if isinstance(content, Path):
                shutil.move(str(content), tmp / name)
            else:
                (tmp / name).write_bytes(content)
        (tmp / "record.json").write_text(json.dumps(record, indent=2))
        if final.exists():  # an earlier attempt crashed after rename? never keep two copies
            shutil.rmtree(final)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def read_records(run_dir: Path) -> list[dict]:
    """Every finished episode's record, by index."""
    return [json.loads((run_dir / "episodes" / episode_dir_name(i) / "record.json").read_text())
            for i in sorted(finished_episodes(run_dir))]


def clean_partial(run_dir: Path) -> int:
    """Remove temporary directories left by a killed run; returns how many were removed."""
    n = 0
    for d in (run_dir / "episodes").glob(".*"):
        if d.is_dir():
            shutil.rmtree(d, ignore_errors=True)
            n += 1
    return n


RESULT_COLUMNS = ("episode", "seed", "task", "layout", "style", "target", "instruction",
                  "nav_success", "manip_success", "first_failed_stage", "placer", "wall_s", "sim_s")


def write_results(run_dir: Path, records: list[dict]) -> None:
    """results.csv, one row per episode, rebuilt from the records so nothing is counted twice."""
    tmp = run_dir / ".results.csv.tmp"
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=RESULT_COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in records:
            w.writerow({k: r.get(k) for k in RESULT_COLUMNS})
    os.replace(tmp, run_dir / "results.csv")


def _write_json_atomic(path: Path, data) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=2))
    os.replace(tmp, path)


def write_summary(run_dir: Path, summary: dict) -> None:
    """summary.json, atomically."""
    _write_json_atomic(run_dir / "summary.json", summary)
