"""Policy-rollout outcomes as the placers' success signal (files of ``ovmm data rollouts``).

One :class:`RolloutPools` holds, per (task, layout, target fixture), every start pose the fixed
policy was run from and whether it succeeded. Three trainings read it:

* MoFlo's per-sample weight ``w``: 1 where the policy succeeds from the tuple's target ``x1``
  (the oracle pose; majority over its oracle rollouts), 0.3 otherwise
  (:func:`moflo.corpus.join_rollout_weights`).
* N2M's mixture is fitted to the successful start poses of the tuple's scene.
* The score-only scorer's BCE labels are the outcomes themselves.

Rollouts are run in style 0 of each layout; a layout's geometry (and so a pose's outcome) is the
same in every style, so the pools are keyed by layout only.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

Key = tuple[str, int, str]


@dataclass(frozen=True)
class RolloutPools:
    """Start poses (world frame, ``[x_m, y_m, heading_rad]``) and outcomes per (task, layout, target)."""

    poses: Mapping[Key, np.ndarray]
    success: Mapping[Key, np.ndarray]
    oracle: Mapping[Key, bool]
    sources: dict[str, str] = field(default_factory=dict)

    @classmethod
    def load(cls, paths) -> RolloutPools:
        """Pools of one or more rollout files; a missing file is an error that names the command."""
        from ovmm.files import file_sha256
        from ovmm.rollout_file import oracle_outcomes, read_rollouts

        rows, sources = [], {}
        for p in paths:
            p = Path(p)
            if not p.is_file():
                raise FileNotFoundError(f"rollouts file {p} not found; write it with "
                                        f"`ovmm data rollouts --out {p}`")
            rows += read_rollouts(p)
            sources[str(p)] = file_sha256(p)
        if not rows:
            raise ValueError(f"no rollouts in {list(sources)}")
        poses: dict[Key, list] = {}
        success: dict[Key, list] = {}
        for r in rows:
            k = (r["task"], int(r["layout"]), r["target"])
            poses.setdefault(k, []).append([r["pose"]["x_m"], r["pose"]["y_m"], r["pose"]["heading_rad"]])
            success.setdefault(k, []).append(bool(r["success"]))
        return cls({k: np.asarray(v, np.float64) for k, v in poses.items()},
                   {k: np.asarray(v, bool) for k, v in success.items()}, oracle_outcomes(rows), sources)

    def summary(self) -> dict:
        """Per task: rollouts, successes, and targets whose oracle rollouts fail."""
        out: dict[str, dict] = {}
        for k, s in self.success.items():
            t = out.setdefault(k[0], {"rollouts": 0, "successes": 0, "targets": 0, "oracle_failures": 0})
            t["rollouts"] += len(s)
            t["successes"] += int(s.sum())
        for k, ok in self.oracle.items():
            out.setdefault(k[0], {"rollouts": 0, "successes": 0, "targets": 0, "oracle_failures": 0})
            out[k[0]]["targets"] += 1
            out[k[0]]["oracle_failures"] += int(not ok)
        return {"files": self.sources, "per_task": dict(sorted(out.items()))}


def tuple_keys(arrays: Mapping[str, np.ndarray], sel: np.ndarray) -> list[Key]:
    """The (task, layout, target) key of each selected tuple of a corpus."""
    obs = arrays["tuple_obs"][sel]
    return [(str(arrays["obs_task"][o]), int(arrays["obs_layout"][o]), str(t))
            for o, t in zip(obs, arrays["tuple_target"][sel], strict=True)]


def pool_arrays(pools: RolloutPools, keys: list[Key],
                successes_only: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per tuple, its scene's rollouts padded to one width.

    Returns (poses (n, P, 3) world frame, success (n, P) bool, valid (n, P) bool); a tuple whose
    key has no (successful, with ``successes_only``) rollout has no valid entry.
    """
    chosen = {}
    for k in set(keys):
        if k not in pools.poses:
            continue
        keep = pools.success[k] if successes_only else np.ones(len(pools.success[k]), bool)
        chosen[k] = (pools.poses[k][keep], pools.success[k][keep])
    width = max([len(p) for p, _ in chosen.values()] + [1])
    poses = np.zeros((len(keys), width, 3))
    success = np.zeros((len(keys), width), bool)
    valid = np.zeros((len(keys), width), bool)
    for i, k in enumerate(keys):
        if k in chosen:
            p, s = chosen[k]
            poses[i, : len(p)], success[i, : len(p)], valid[i, : len(p)] = p, s, True
    return poses, success, valid
