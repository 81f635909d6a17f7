"""The placement corpus file: its arrays, metadata and the operations on a saved corpus.

A corpus (rendered by :mod:`moflo.data`) is one compressed ``.npz`` per split holding the arrays
of :class:`PlacementData` and a JSON ``meta`` record. Weights ``w`` are 1 where the fixed policy
succeeds from the target ``x1`` and 0.3 otherwise (:func:`join_rollout_weights`); corpora are
written with ``w = 1`` (``weights_source``: :data:`NO_ROLLOUTS`) and :mod:`moflo.train` joins the
policy rollouts when it loads one, so new rollouts need no re-rendering.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from moflo.pose import ORIGIN, encode_relative
from ovmm.files import file_sha256
from ovmm.world.geometry import BasePose
from ovmm.world.kitchen import build_kitchen
from ovmm.world.tasks import get_task

SUCCESS_WEIGHT = 1.0
FAILURE_WEIGHT = 0.3
NO_ROLLOUTS = "none in the corpus: moflo.train joins policy rollouts on load (TrainSettings.rollouts)"
FORMAT = "moflo-placement-data/1"
#: Arrays indexed by observation besides the ``obs_*`` ones.
OBSERVATION_ARRAYS = ("points", "points_extra")


def select_observations(arrays: Mapping[str, np.ndarray], keep_obs: np.ndarray) -> dict[str, np.ndarray]:
    """The sub-corpus of the observations flagged in ``keep_obs`` (bool per observation) and their tuples."""
    keep_obs = np.asarray(keep_obs, dtype=bool)
    new_index = np.cumsum(keep_obs) - 1
    keep_t = keep_obs[arrays["tuple_obs"]]
    out = {k: (v[keep_obs] if k.startswith("obs_") or k in OBSERVATION_ARRAYS else v)
           for k, v in arrays.items()}
    for k in ("tuple_obs", "tuple_text", "tuple_target", "tuple_x1_xyh", "tuple_weight"):
        out[k] = arrays[k][keep_t]
    out["tuple_obs"] = new_index[out["tuple_obs"]].astype(np.int32)
    return out


def split_by_scene(
    arrays: Mapping[str, np.ndarray], val_share: float, rng: np.random.Generator
) -> tuple[dict, dict, list[str]]:
    """(train, val, val scene names): a random ``val_share`` of scenes (at least one per task) to val."""
    scenes = np.unique(arrays["obs_scene"])
    val: list[str] = []
    for task in np.unique(arrays["obs_task"]):
        own = sorted(s for s in scenes if s.startswith(f"{task}/"))
        k = max(1, int(round(val_share * len(own)))) if len(own) > 1 else 0
        val += [str(s) for s in rng.choice(own, k, replace=False)]
    is_val = np.isin(arrays["obs_scene"], val)
    return select_observations(arrays, ~is_val), select_observations(arrays, is_val), sorted(val)


def join_rollout_weights(
    arrays: Mapping[str, np.ndarray], outcomes: Mapping[tuple[str, int, str], bool], source: str
) -> tuple[dict[str, np.ndarray], dict]:
    """Per-sample weights from policy rollouts: 1 where the policy succeeds from the target's x1, else 0.3.

    Args:
        arrays: A corpus's arrays.
        outcomes: ``(task, layout, target fixture) -> success`` of the fixed policy from that
            target's oracle pose (e.g. the majority over its rollouts).
        source: What the outcomes came from (stored as ``weights_source``).

    Returns:
        (arrays with ``tuple_weight`` replaced, ``{"weights_source": source, "unmatched": n}``);
        tuples whose key has no outcome keep their weight and are counted as unmatched.
    """
    out = dict(arrays)
    w = np.array(arrays["tuple_weight"], dtype=np.float32)
    obs = arrays["tuple_obs"]
    unmatched = 0
    for i in range(len(w)):
        key = (
            str(arrays["obs_task"][obs[i]]),
            int(arrays["obs_layout"][obs[i]]),
            str(arrays["tuple_target"][i]),
        )
        if key in outcomes:
            w[i] = SUCCESS_WEIGHT if outcomes[key] else FAILURE_WEIGHT
        else:
            unmatched += 1
    out["tuple_weight"] = w
    return out, {"weights_source": source, "unmatched": unmatched}


def refresh_oracle_targets(arrays: Mapping[str, np.ndarray]) -> tuple[dict[str, np.ndarray], int]:
    """Recompute every tuple's ``x1`` from the tasks' current oracle definitions.

    Oracle poses depend only on (task, layout, target) (and the door's hinge side), so when the
    expert's stand-offs change the observations stay valid and only the targets move. Returns
    (arrays with ``tuple_x1_xyh`` replaced, number of tuples whose target moved by over 1 mm).
    """
    out = dict(arrays)
    x1 = np.array(arrays["tuple_x1_xyh"], dtype=np.float64)
    obs = arrays["tuple_obs"]
    oracles: dict[tuple[str, int, int, str], np.ndarray] = {}
    for i in range(len(x1)):
        o = obs[i]
        key = (
            str(arrays["obs_task"][o]),
            int(arrays["obs_layout"][o]),
            int(arrays["obs_style"][o]),
            str(arrays["tuple_target"][i]),
        )
        if key not in oracles:
            kitchen = build_kitchen(key[1], key[2])
            task = get_task(key[0], kitchen)
            oracles[key] = task.oracle_pose(kitchen.fixture(key[3]), task.default_role).as_array()
        x1[i] = oracles[key]
    moved = int((np.hypot(*(x1[:, :2] - arrays["tuple_x1_xyh"][:, :2]).T) > 1e-3).sum())
    out["tuple_x1_xyh"] = x1
    return out, moved


def refresh_corpus_file(path: str | Path, note: str) -> dict:
    """:func:`refresh_oracle_targets` on a saved corpus, in place; the metadata records ``note``."""
    data = PlacementData.load(path)
    arrays, moved = refresh_oracle_targets(data.arrays)
    meta = {k: v for k, v in data.meta.items() if k != "counts"}
    meta.setdefault("x1_refreshes", []).append({"note": note, "tuples_moved": moved})
    return {"sha256": save_corpus(path, arrays, meta), "tuples_moved": moved}


def merge_corpora(paths: list[str | Path], out: str | Path,
                  exclude_scenes_of: list[str | Path] = ()) -> dict:
    """Concatenate saved corpora of one encoder config into one file at ``out``; returns its record.

    Observations and tuples are appended in the order given; the paraphrase tables are united
    (``tuple_text`` re-indexed) and ``meta.merged_from`` keeps every source's path, sha256 and
    metadata. Observations of a scene that a corpus in ``exclude_scenes_of`` holds are dropped
    (``meta.excluded``): a later rendering splits its scenes by its own seed, so without this
    the merged training split could hold scenes of the shipped validation split. Why merge: a
    corpus rendered later with other query-pose settings (for example more navigator-handover
    draws) joins the shipped one without re-rendering it.

    Raises:
        ValueError: Fewer than two sources, sources of different point counts, or only some
            with extra point subsets; ``out`` being one of the sources.
    """
    paths = [Path(p) for p in paths]
    out = Path(out)
    if len(paths) < 2:
        raise ValueError(f"merging needs at least two corpora, got {len(paths)}")
    if out.resolve() in {p.resolve() for p in paths}:
        raise ValueError(f"{out}: the merged corpus may not overwrite one of its sources")
    parts = [PlacementData.load(p) for p in paths]
    banned: set[str] = set()
    for p in exclude_scenes_of:
        with np.load(p, allow_pickle=False) as z:
            banned |= {str(x) for x in np.unique(z["obs_scene"])}
    dropped = {}
    if banned:
        banned_list = sorted(banned)
        for d in parts:
            keep = ~np.isin(d.arrays["obs_scene"], banned_list)
            dropped[str(d.path)] = int((~keep).sum())
            d.arrays = select_observations(d.arrays, keep)
    shapes = {d.arrays["points"].shape[1:] for d in parts}
    if len(shapes) != 1:
        raise ValueError("corpora of different point shapes cannot merge: "
                         + ", ".join(f"{d.path}: {d.arrays['points'].shape[1:]}" for d in parts))
    extra = {d.point_subsets for d in parts}
    if len(extra) != 1:
        raise ValueError("corpora with different point subsets per observation cannot merge: "
                         + ", ".join(f"{d.path}: {d.point_subsets}" for d in parts))
    keys = set(parts[0].arrays)
    if any(set(d.arrays) != keys for d in parts):
        raise ValueError("corpora with different arrays cannot merge: "
                         + ", ".join(f"{d.path}: {sorted(d.arrays)}" for d in parts))
    text_index: dict[str, int] = {}
    merged: dict[str, list[np.ndarray]] = {}
    n_obs = 0
    for d in parts:
        a = d.arrays
        remap = np.array([text_index.setdefault(str(t), len(text_index)) for t in a["texts"]], dtype=np.int32)
        for k, v in a.items():
            if k == "texts":
                continue
            if k == "tuple_obs":
                v = (v + n_obs).astype(np.int32)
            elif k == "tuple_text":
                v = remap[v]
            merged.setdefault(k, []).append(v)
        n_obs += d.num_observations
    arrays = {k: np.concatenate(v) for k, v in merged.items()}
    arrays["texts"] = np.array(list(text_index))
    first = {k: v for k, v in parts[0].meta.items() if k != "counts"}
    meta = {**first, "merged_from": [{"path": str(d.path), "sha256": file_sha256(d.path),
                                      "arrays_sha256": arrays_sha256(d.path), "meta": d.meta} for d in parts]}
    if banned:
        meta["excluded"] = {"scenes_of": [str(p) for p in exclude_scenes_of], "scenes": len(banned),
                            "observations_dropped": dropped}
    return {"path": str(out), "sha256": save_corpus(out, arrays, meta), "counts": counts(arrays)}


def main(argv: list[str] | None = None) -> int:
    """``ovmm data merge OUT IN IN ...``: one corpus file from several (:func:`merge_corpora`)."""
    import argparse

    p = argparse.ArgumentParser(prog="moflo.corpus", description=merge_corpora.__doc__.splitlines()[0])
    p.add_argument("out", help="merged corpus (.npz)")
    p.add_argument("sources", nargs="+", help="corpora to merge, in order")
    p.add_argument("--exclude-scenes-of", nargs="+", default=[], metavar="CORPUS",
                   help="drop observations of the scenes these corpora hold (e.g. the validation split)")
    args = p.parse_args(argv)
    try:
        record = merge_corpora(args.sources, args.out, args.exclude_scenes_of)
    except (ValueError, FileNotFoundError) as err:
        p.error(str(err))
    print(json.dumps(record, indent=2))
    return 0


def has_extra_subsets(path: str | Path) -> bool:
    """Whether a saved corpus holds more than one point subset per observation (reads no array)."""
    with np.load(path, allow_pickle=False) as z:
        return "points_extra" in z.files


def counts(arrays: Mapping[str, np.ndarray]) -> dict:
    """Observation and tuple counts, overall and per task."""
    per_task = {}
    for task in np.unique(arrays["obs_task"]):
        mask = arrays["obs_task"] == task
        per_task[str(task)] = {
            "observations": int(mask.sum()),
            "tuples": int(mask[arrays["tuple_obs"]].sum()),
            "scenes": int(len(np.unique(arrays["obs_scene"][mask]))),
        }
    return {
        "observations": int(len(arrays["obs_task"])),
        "tuples": int(len(arrays["tuple_obs"])),
        "texts": int(len(arrays["texts"])),
        "per_task": per_task,
    }


def arrays_sha256(path: str | Path) -> str:
    """sha256 of a saved corpus's arrays alone: every array but ``meta``, by name, dtype, shape, bytes.

    Why: a file's sha256 covers its metadata too, which records the command line (``--out``
    included), so the same rendering written to another folder has another file sha256; this
    hash is equal exactly where the data are.
    """
    digest = hashlib.sha256()
    with np.load(path, allow_pickle=False) as z:
        for name in sorted(n for n in z.files if n != "meta"):
            a = np.ascontiguousarray(z[name])
            digest.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
            digest.update(a.tobytes())
    return digest.hexdigest()


def save_corpus(path: str | Path, arrays: Mapping[str, np.ndarray], meta: dict) -> str:
    """Write a corpus as a compressed npz with its JSON metadata; returns the file's sha256."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {"format": FORMAT, **meta, "counts": counts(arrays)}
    meta.setdefault("weights_source", NO_ROLLOUTS)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, meta=np.array(json.dumps(meta)), **arrays)
    tmp.replace(path)
    return file_sha256(path)


@dataclass
class PlacementData:
    """A loaded corpus. Observations are indexed ``obs``, tuples ``i``.

    Attributes:
        arrays: ``points`` (n_obs, P, 6) float16 base-frame xyz (m) + rgb in [0, 1]; optionally
            ``points_extra`` (n_obs, K - 1, P, 6), more independent subsets of the same clouds;
            ``obs_task`` / ``obs_layout`` / ``obs_style`` / ``obs_scene`` / ``obs_centre`` (which
            x0 distribution it came from); ``obs_x0_xyh`` (n_obs, 3) world ``[x_m, y_m,
            heading_rad]``; ``obs_bounds_m`` (n_obs, 4) kitchen floor bounds; ``texts`` (n_text,);
            ``tuple_obs`` / ``tuple_text`` indices; ``tuple_target`` fixture names;
            ``tuple_x1_xyh`` (n, 3); ``tuple_weight`` (n,).
        meta: The JSON metadata.
        path: Where it was loaded from.
    """

    arrays: dict[str, np.ndarray]
    meta: dict
    path: Path | None = None

    @classmethod
    def load(cls, path: str | Path) -> PlacementData:
        """Load a :func:`save_corpus` file."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no placement corpus at {path} (make one with `python -m moflo.data`)")
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files if k != "meta"}
            meta = json.loads(str(z["meta"]))
        if meta.get("format") != FORMAT:
            raise ValueError(f"{path} is not a placement corpus (format {FORMAT!r})")
        return cls(arrays, meta, path)

    def __len__(self) -> int:
        return len(self.arrays["tuple_obs"])

    @property
    def point_subsets(self) -> int:
        """Point subsets per observation (1 + those of ``points_extra``)."""
        extra = self.arrays.get("points_extra")
        return 1 if extra is None else 1 + extra.shape[1]

    def subset_points(self, k: int) -> np.ndarray:
        """(n_obs, P, 6) float16 clouds of point subset ``k`` (0: ``points``)."""
        if not 0 <= k < self.point_subsets:
            raise ValueError(f"{self.path}: point subset {k} out of range; "
                             f"the corpus has {self.point_subsets}")
        return self.arrays["points"] if k == 0 else self.arrays["points_extra"][:, k - 1]

    @property
    def num_observations(self) -> int:
        """Rendered observations."""
        return len(self.arrays["obs_task"])

    def tuple(self, i: int) -> dict:
        """Tuple ``i``: ``o`` (P, 6) float32, ``instruction``, ``x0``/``x1`` BasePoses, ``w``, ids."""
        a = self.arrays
        obs = int(a["tuple_obs"][i])
        return {
            "o": a["points"][obs].astype(np.float32),
            "instruction": str(a["texts"][a["tuple_text"][i]]),
            "x0": BasePose.from_array(a["obs_x0_xyh"][obs]),
            "x1": BasePose.from_array(a["tuple_x1_xyh"][i]),
            "w": float(a["tuple_weight"][i]),
            "task": str(a["obs_task"][obs]),
            "layout": int(a["obs_layout"][obs]),
            "style": int(a["obs_style"][obs]),
            "target": str(a["tuple_target"][i]),
            "obs": obs,
        }

    def encoded_poses(self, scale_m: float) -> tuple[np.ndarray, np.ndarray]:
        """(x0, x1) per tuple in the model's 4-vector encoding, relative to each tuple's capture pose.

        The corpus stores world-frame ``x0`` / ``x1`` and base-frame clouds (taken at ``x0``), so
        the robot-centric encoding of :mod:`moflo.pose` is computed here at load time: ``x0`` is
        the origin ``(0, 0, 1, 0)`` for every tuple and ``x1`` is ``x0^-1 o x1`` with positions
        divided by ``scale_m``. Nothing needs re-rendering.
        """
        a = self.arrays
        x0_world = a["obs_x0_xyh"][a["tuple_obs"]]
        x1 = encode_relative(x0_world, a["tuple_x1_xyh"], scale_m)
        return np.tile(ORIGIN, (len(x1), 1)), x1
