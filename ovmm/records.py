"""Run directories and episode records on disk.

Layout of a run directory::

    RUN/scenario.json        the resolved scenario (a re-run must resolve to the same one)
    RUN/versions.json        package versions and the hashes of the weights loaded (a resume must match)
    RUN/episodes/0007/       one finished episode: record.json (+ replay.npz, ego.npz, *.rrd)
    RUN/results.csv          one row per finished episode (rebuilt from the records)
    RUN/summary.json         per-task navigation and manipulation success with Wilson intervals

An episode directory appears only when the episode is complete: it is written under a temporary
name and renamed into place, so a killed run never leaves half an episode and a resumed run never
counts one twice.

An episode directory damaged afterwards (a torn or hand-edited ``record.json``, a missing or cut
``replay.npz``) is never counted as finished (:func:`damaged_episodes` says what is wrong):
``ovmm run`` moves it to ``RUN/damaged/`` and runs the episode again, ``ovmm report`` skips it
with a warning, ``ovmm replay`` refuses it naming the file. A damaged ``scenario.json`` is refused
(which scenario the run belongs to cannot be told).
"""

from __future__ import annotations

import csv
import json
import logging
import os
import shutil
import tempfile
import time
import zipfile
from importlib import metadata
from pathlib import Path

EPISODE_DIGITS = 4
_VERSIONED = ("ovmm", "torch", "numpy", "mujoco", "robosuite", "ompl", "open_clip_torch", "rerun-sdk")


log = logging.getLogger(__name__)

#: Fields every episode record has; a record without one of them is damaged.
RECORD_FIELDS = ("episode", "seed", "task", "layout", "style", "nav_success", "manip_success",
                 "first_failed_stage", "stages")


class RunDirError(RuntimeError):
    """A run directory that cannot be used for this scenario."""


class OutputError(RuntimeError):
    """The run directory cannot be written (disk full, read-only, no permission)."""


def read_scenario_json(run_dir: Path) -> dict:
    """A run's stored ``scenario.json``; a missing or damaged one is a :class:`RunDirError` naming it."""
    path = Path(run_dir) / "scenario.json"
    if not path.is_file():
        raise RunDirError(f"{run_dir}: not a run directory (no scenario.json)")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise RunDirError(f"{path} is damaged (not valid JSON: {exc}); which scenario this run belongs to "
                          "cannot be told: restore it, pass another --out, or remove the directory") from None
    if not isinstance(data, dict):
        raise RunDirError(f"{path} is damaged (not a JSON object)")
    return data


def _read_episode(episode_dir: Path) -> tuple[dict | None, str | None]:
    """(record, None) for an intact episode directory, (None, what is wrong) otherwise.

    Intact: ``record.json`` is a JSON object with :data:`RECORD_FIELDS` and its own index, and
    ``replay.npz`` is there and not cut short (its zip directory is readable).
    """
    d = Path(episode_dir)
    path = d / "record.json"
    try:
        record = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        return None, f"{path.name} is not valid JSON ({exc})"
    if not isinstance(record, dict):
        return None, f"{path.name} is not a JSON object"
    missing = [k for k in RECORD_FIELDS if k not in record]
    if missing:
        return None, f"{path.name} lacks {missing}"
    if record["episode"] != int(d.name):
        return None, f"{path.name} is episode {record['episode']!r}, not {int(d.name)}"
    replay = d / "replay.npz"
    if not replay.is_file():
        return None, "replay.npz is missing"
    if not zipfile.is_zipfile(replay):
        return None, "replay.npz is cut short or not an npz file"
    return record, None


def read_episode(episode_dir: Path) -> dict:
    """An intact episode's record; a damaged one is a ValueError saying what is wrong."""
    record, problem = _read_episode(episode_dir)
    if problem is not None:
        raise ValueError(f"{episode_dir} is damaged: {problem}")
    return record


def scan_episodes(run_dir: Path) -> tuple[dict[int, dict], dict[int, str]]:
    """One pass over a run's episode directories: (index -> intact record, index -> what is wrong).

    Directories without a ``record.json`` (still being written) are in neither.
    """
    intact, damaged = {}, {}
    for d in sorted((Path(run_dir) / "episodes").glob("[0-9]" * EPISODE_DIGITS)):
        if (d / "record.json").is_file():
            record, problem = _read_episode(d)
            if problem is None:
                intact[int(d.name)] = record
            else:
                damaged[int(d.name)] = problem
    return intact, damaged


def damaged_episodes(run_dir: Path) -> dict[int, str]:
    """Episode index -> what is wrong, for every episode directory with a record that is not intact."""
    return scan_episodes(run_dir)[1]


def warn_damaged(run_dir: Path, damaged: dict[int, str]) -> None:
    """Log one warning per damaged episode: skipped, not counted."""
    for index, problem in damaged.items():
        path = Path(run_dir) / "episodes" / episode_dir_name(index)
        log.warning("skipping %s: %s (not counted)", path, problem)


def set_damaged_aside(run_dir: Path) -> dict[int, str]:
    """Move every damaged episode directory to ``RUN/damaged/`` (nothing is deleted); returns them."""
    damaged = damaged_episodes(run_dir)
    for index, problem in damaged.items():
        src = Path(run_dir) / "episodes" / episode_dir_name(index)
        dst = Path(run_dir) / "damaged" / f"{episode_dir_name(index)}-{time.strftime('%Y%m%d-%H%M%S')}"
        dst.parent.mkdir(exist_ok=True)
        os.replace(src, dst)
        log.warning("%s: %s; moved to %s, the episode runs again", src, problem, dst)
    return damaged


def episode_dir_name(index: int) -> str:
    """Directory name of episode ``index``."""
    return f"{index:0{EPISODE_DIGITS}d}"


def prepare_run_dir(run_dir: Path, scenario_dict: dict, artifacts: dict[str, str]) -> None:
    """Create the run directory, or check that an existing one belongs to the same scenario."""
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "episodes").mkdir(exist_ok=True)
    path = run_dir / "scenario.json"
    if path.exists():
        existing = read_scenario_json(run_dir)
        if existing != scenario_dict and _normalised(existing) != scenario_dict:
            diff = sorted(k for k in set(existing) | set(scenario_dict)
                          if existing.get(k) != scenario_dict.get(k))
            raise RunDirError(f"{run_dir} holds a run of a different scenario (fields differ: {diff}); "
                              "pass another --out, or remove that directory to start over")
        _check_same_weights(run_dir, artifacts)
    else:
        _write_json_atomic(path, scenario_dict)
    versions = {name: _version(name) for name in _VERSIONED}
    _write_json_atomic(run_dir / "versions.json", {"packages": versions, "artifacts": artifacts})


def _sha(entry: str) -> str:
    """The hash of a ``versions.json`` artifact entry (``PATH sha256:HEX``); paths differ by clone."""
    return entry.rsplit("sha256:", 1)[-1]


def _check_same_weights(run_dir: Path, artifacts: dict[str, str]) -> None:
    """A resumed run must load the weights its finished episodes ran with.

    A scenario that names no checkpoint loads the shipped one, and that file can change between
    revisions (a new shipped policy): the same scenario would then finish
    the run with other weights. A run stored before the shipped policy was recorded cannot be
    checked, so it is refused once it has finished episodes.
    """
    try:
        stored = json.loads((run_dir / "versions.json").read_text()).get("artifacts", {})
    except (OSError, ValueError, AttributeError):
        stored = {}
    changed = sorted(name for name in artifacts
                     if name in stored and _sha(stored[name]) != _sha(artifacts[name]))
    unknown = sorted(name for name in artifacts if name not in stored)
    # The episode scan reads every record: only when the weights differ.
    if (changed or unknown) and finished_episodes(run_dir):
        what = "; ".join([f"{n}: stored {stored[n]}, now {artifacts[n]}" for n in changed]
                         + [f"{n}: not recorded when the run started, now {artifacts[n]}" for n in unknown])
        raise RunDirError(f"{run_dir} finished episodes with other weights than this scenario loads "
                          f"({what}); resuming would mix them: pass another --out, or remove that "
                          "directory to start over")


def _normalised(stored: dict) -> dict | None:
    """A stored scenario as the current code resolves it (older runs kept flat stage sections)."""
    from ovmm.scenario import ScenarioError, scenario_from_dict

    try:
        return scenario_from_dict(stored).to_dict()
    except (ScenarioError, TypeError, ValueError):
        return None


def _version(name: str) -> str | None:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def finished_episodes(run_dir: Path) -> set[int]:
    """Indices of episodes whose directory is intact; damaged ones are not finished."""
    return set(scan_episodes(run_dir)[0])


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


#: Record fields that measure time: they differ between runs that are otherwise identical.
TIMING_FIELDS = frozenset({"wall_s", "sim_s", "time_s", "planning_time_s", "timings_ms",
                           "wall_s_this_invocation", "started_unix_s", "finished_unix_s"})


def without_timings(value):
    """A record (or any JSON value) less its :data:`TIMING_FIELDS`, at every depth.

    The determinism contract: the same scenario and seeds give records equal under this.
    """
    if isinstance(value, dict):
        return {k: without_timings(v) for k, v in value.items() if k not in TIMING_FIELDS}
    if isinstance(value, list):
        return [without_timings(v) for v in value]
    return value


def read_records(run_dir: Path) -> list[dict]:
    """Every intact episode's record, by index; a damaged one is skipped with a warning naming it."""
    intact, damaged = scan_episodes(run_dir)
    warn_damaged(run_dir, damaged)
    return [intact[i] for i in sorted(intact)]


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
