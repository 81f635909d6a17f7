"""Offline evaluation of a placer on a rendered corpus: pose errors, disambiguation, Euler-step agreement.

:func:`evaluate_placer` runs a registered placer (:mod:`moflo.placer`) on every tuple of a split
(``train``: the validation scenes of the training layouts, main and two-drawer corpora;
``heldout``: the held-out layouts 5-9, the five tasks and both disambiguation tasks) and reports
per task:

* position error (cm) and heading error (deg) of the placed pose against the task's oracle ``x1``;
* for the disambiguation tasks, the share of placements nearer (in position) the named drawer's
  oracle than any other drawer's oracle, from the midpoint view pose itself
  (``from_midpoint``) and from every query pose (``from_any``);
* for the flow heads, the mean difference between the 1-step and the 10-step Euler endpoints.

Learned placers see the stored (already back-projected, fixed-size) cloud: the tokens are built
with :func:`moflo.model.encode_observation` and handed to the placer's own ``decide``, so the
decision rule (e.g. N2M's likelihood ranking with collision checks) is the placer's. With
``corpus_subsets`` K (a corpus rendered with ``--point-subsets``), the first K stored draws of
each cloud are predicted as one batch, as ``point_subsets: K`` does at run time, and the spread
of their endpoints (``subset_sd_cm_mean``) is reported too.

The share of placements inside the fixed policy's success basin needs that basin measured by
rollouts, which do not exist yet: pass ``success_basin`` (a callable ``(task, layout, target,
pose) -> bool``) to fill ``share_in_policy_basin``; without it the field is None and
``basin_source`` says why.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from manip.basin_share import in_basin, load_basins, oracle_frame_offset
from moflo.corpus import PlacementData
from moflo.model import ObservationTokens, encode_observation
from moflo.placer import LearnedPlacer, PlacementContext, make_placer
from moflo.pose import ORIGIN, RelativePoseCodec
from moflo.settings import DISAMBIG_TASKS, PLACER_SETTINGS, LearnedSettings
from ovmm.files import file_sha256
from ovmm.world.geometry import BasePose, wrap_angles
from ovmm.world.kitchen import build_kitchen
from ovmm.world.tasks import TASKS, get_task

SPLIT_FILES = {"train": ("main_val.npz", "disambig_val.npz"), "heldout": ("heldout.npz",)}
NO_BASIN = "none: no measured success basin was given (ovmm eval placer --basin DIR)"
SuccessBasin = Callable[[str, int, str, BasePose], bool]
DEFAULT_BASIN_DIR = Path(__file__).resolve().parents[1] / "artifacts" / "policy" / "basin"
#: Tasks whose basin is another task's: the disambiguation tasks close one drawer, as close_drawer does.
_BASIN_OF = {t: "close_drawer" for t in DISAMBIG_TASKS}


class MeasuredBasin:
    """The fixed policy's success basins (``ovmm basin``), read in each target's oracle frame.

    ``pose`` is judged with :func:`manip.basin_share.in_basin` (the nearest measured heading
    within 7.5 deg, then the nearest cell within half the grid spacing) against the basin of
    ``task`` on ``layout``; a layout without one (the held-out layouts) uses the task's lowest
    measured layout, and a task without one its ``_BASIN_OF`` task's.
    """

    def __init__(self, basin_dir: str | Path = DEFAULT_BASIN_DIR):
        self.dir = Path(basin_dir)
        self.basins = load_basins(self.dir)
        self.layouts: dict[str, list[int]] = {}
        for task, layout in sorted(self.basins):
            self.layouts.setdefault(task, []).append(layout)
        self._oracles: dict[tuple[str, int, str], BasePose] = {}

    @property
    def source(self) -> str:
        """What the numbers rest on (stored with each evaluation)."""
        where = ", ".join(f"{t} layouts {','.join(map(str, lay))}" for t, lay in sorted(self.layouts.items()))
        return (f"measured basins ({self.dir}: {where}) applied in each target's oracle frame; a layout "
                f"without its own uses the task's lowest measured one; {', '.join(sorted(_BASIN_OF))} "
                "without their own use close_drawer's")

    def __call__(self, task: str, layout: int, target: str, pose: BasePose) -> bool:
        """Whether ``pose`` lies in the basin of ``task``'s ``target`` on ``layout``."""
        measured = task if task in self.layouts else _BASIN_OF.get(task, task)
        if measured not in self.layouts:
            raise KeyError(f"no measured basin for task {task!r}; measured: {sorted(self.layouts)}")
        on = layout if layout in self.layouts[measured] else self.layouts[measured][0]
        key = (task, layout, target)
        if key not in self._oracles:
            kitchen = build_kitchen(layout, 0)
            fixture = kitchen.fixture(target)
            self._oracles[key] = get_task(task, kitchen).oracle_pose(fixture, TASKS[task].default_role)
        offset = oracle_frame_offset(pose.to_dict(), self._oracles[key].to_dict())
        return in_basin(self.basins[(measured, on)], *offset)


def _heading_error_deg(a_rad: float, b_rad: float) -> float:
    return abs(math.degrees(wrap_angles(a_rad - b_rad)))


def shipped_checkpoint(placer_type: str) -> str | dict | None:
    """The checkpoint setting the harness would use for a placer left unset.

    The shipped file, or ``{task: file}`` for a per-task placer (``n2m``: every registered task
    with one); None for a placer without weights or with nothing shipped.
    """
    cls = PLACER_SETTINGS.get(placer_type)
    if cls is None or not issubclass(cls, LearnedSettings):
        return None
    settings = cls()
    per_task = {t: settings.default_checkpoint(t) for t in sorted(TASKS)}
    per_task = {t: c for t, c in per_task.items() if c is not None}
    if len(set(per_task.values())) <= 1:
        return next(iter(per_task.values()), None)
    return per_task


def _checkpoint_setting(checkpoint: str | Path | dict | None):
    """A checkpoint setting from the command line: a path, or ``task=path`` pairs for per-task placers."""
    if isinstance(checkpoint, list | tuple):
        if len(checkpoint) == 1 and "=" not in str(checkpoint[0]):
            return checkpoint[0]
        return dict(str(c).split("=", 1) for c in checkpoint)
    return checkpoint


def evaluate_placer(
    placer_type: str,
    checkpoint: str | Path | dict | None,
    split: str,
    data_dir: str | Path = "runs/moflo_data",
    out_path: str | Path | None = None,
    max_tuples_per_task: int | None = None,
    seed: int = 0,
    success_basin: SuccessBasin | None = None,
    text_encoder=None,
    corpus_subsets: int | None = None,
) -> dict:
    """Evaluate one placer on a split and optionally write the JSON result.

    Args:
        placer_type: Registered placer name (``moflo``, ``regression``, ``n2m``, ``random``, ...).
        checkpoint: Its ``checkpoint`` setting (path, or task -> path for ``n2m``); None: the
            shipped weights, as the harness uses them (:func:`shipped_checkpoint`; none for the
            analytic placers).
        split: ``train`` (validation scenes of the training layouts) or ``heldout``.
        data_dir: Folder of the corpora (``python -m moflo.data``).
        out_path: Where to write the JSON result (not written when None).
        max_tuples_per_task: Evaluate at most this many tuples per task (evenly spaced), besides
            every query from the disambiguation midpoint, which are always evaluated.
        seed: Placer seed (each tuple is its own episode seed).
        success_basin: The policy's measured success basin, when one exists.
        text_encoder: A text encoder to share (otherwise the placer loads its own).
        corpus_subsets: For a learned placer, predict from the corpus's first K stored point
            subsets of each observation as one batch (independent draws of the cloud, as
            ``point_subsets: K`` draws at run time; an endpoint placer averages them), K = 1 being
            the stored subset itself. None: the placer's own draw from the stored subset.

    Returns:
        ``{"placer", "split", "per_task": {task: metrics}, "overall", ...}``.
    """
    if split not in SPLIT_FILES:
        raise ValueError(f"unknown split {split!r}; valid: {sorted(SPLIT_FILES)}")
    settings = {"seed": seed}
    if checkpoint is None:
        checkpoint = shipped_checkpoint(placer_type)
    if checkpoint is not None:
        settings["checkpoint"] = checkpoint
    if text_encoder is not None:
        settings["text_encoder"] = text_encoder
    placer = make_placer(placer_type, **settings)
    files = [Path(data_dir) / f for f in SPLIT_FILES[split] if (Path(data_dir) / f).is_file()]
    if not files:
        raise FileNotFoundError(f"no {split} corpus in {data_dir} (expected {SPLIT_FILES[split]})")
    rows: list[dict] = []
    t0 = time.perf_counter()
    for path in files:
        rows += _evaluate_file(placer, PlacementData.load(path), max_tuples_per_task, success_basin,
                               corpus_subsets)
    result = {
        "placer": placer_type,
        "corpus_subsets": corpus_subsets,
        "checkpoint": _jsonable_setting(checkpoint),
        "split": split,
        "data": {p.name: file_sha256(p) for p in files},
        "seconds": round(time.perf_counter() - t0, 1),
        "basin_source": (getattr(success_basin, "source", "success_basin callable") if success_basin
                         else NO_BASIN),
        "per_task": _summarise(rows),
        "overall": _summarise(rows, by_task=False),
    }
    if out_path is not None:
        Path(out_path).parent.mkdir(parents=True, exist_ok=True)
        Path(out_path).write_text(json.dumps(result, indent=2))
    return result


def _jsonable_setting(checkpoint):
    if isinstance(checkpoint, dict):
        return {k: str(v) for k, v in checkpoint.items()}
    return None if checkpoint is None else str(checkpoint)


def _evaluate_file(
    placer, data: PlacementData, max_per_task: int | None, success_basin: SuccessBasin | None,
    corpus_subsets: int | None = None,
) -> list[dict]:
    a = data.arrays
    if corpus_subsets is not None and not 1 <= corpus_subsets <= data.point_subsets:
        raise ValueError(f"corpus_subsets {corpus_subsets}: {data.path} holds {data.point_subsets} point "
                         "subsets per observation (render more with `ovmm data placement --point-subsets K`)")
    task_of = a["obs_task"][a["tuple_obs"]]
    midpoint = a["obs_centre"][a["tuple_obs"]] == "view_exact"
    chosen: set[int] = set(np.flatnonzero(midpoint).tolist())  # the disambiguation metric's queries, always
    for task in np.unique(task_of):
        idx = np.flatnonzero((task_of == task) & ~midpoint)
        if max_per_task is not None and len(idx) > max_per_task:
            idx = idx[np.linspace(0, len(idx) - 1, max_per_task).round().astype(int)]
        chosen.update(idx.tolist())
    learned = isinstance(placer, LearnedPlacer)
    visual_cache: dict[tuple[int, int], torch.Tensor] = {}
    rows = []
    for i in sorted(chosen):
        tup = data.tuple(i)
        kitchen = build_kitchen(tup["layout"], tup["style"])
        task = get_task(tup["task"], kitchen)
        context = PlacementContext(
            kitchen=kitchen,
            task_name=tup["task"],
            target_fixture=tup["target"],
            target_role=TASKS[tup["task"]].default_role,
            episode_seed=i,
        )
        row = {"task": tup["task"], "centre": str(a["obs_centre"][tup["obs"]])}
        if learned:
            model = placer.model_for(context)
            key = (id(model), tup["obs"])
            text_enc = placer.text_encoder(model) if model.config.head.use_language else None
            if corpus_subsets is None:
                tokens = encode_observation(
                    model, tup["o"], tup["instruction"], text_enc, placer.rng(context), cache_visual=False
                )
            else:
                pts = np.stack([data.subset_points(k)[tup["obs"]] for k in range(corpus_subsets)])
                tokens = encode_observation(model, pts.astype(np.float32), tup["instruction"], text_enc,
                                            cache_visual=False, points_prepared=True)
            if key not in visual_cache:
                with torch.no_grad():
                    visual_cache[key] = model.visual.encode_with_centres(tokens.points)
            vis, centres = visual_cache[key]
            tokens = ObservationTokens(visual=vis, text=tokens.text, text_mask=tokens.text_mask,
                                       centres=centres)
            # The stored cloud is in the base frame at x0: the codec of that frame, x0 the origin.
            codec = RelativePoseCodec(tup["x0"], model.config.head.pose_scale_m)
            x0 = torch.from_numpy(ORIGIN)[None].expand(vis.shape[0], -1)
            placement = placer.decide(model, tokens, x0, codec, context)
            pose = placement.pose
            if "subset_position_sd_m" in placement.info:
                row["subset_sd_cm"] = 100 * placement.info["subset_position_sd_m"]
            if model.config.head.time_conditioned:
                p1 = codec.decode(model.predict(tokens, x0, 1).numpy().mean(0))
                p10 = codec.decode(model.predict(tokens, x0, 10).numpy().mean(0))
                row["euler_1_vs_10_cm"] = 100 * math.hypot(p1.x_m - p10.x_m, p1.y_m - p10.y_m)
                row["euler_1_vs_10_deg"] = _heading_error_deg(p1.heading_rad, p10.heading_rad)
        else:
            pose = placer.place(None, tup["instruction"], tup["x0"], context).pose
        x1 = tup["x1"]
        row["position_cm"] = 100 * math.hypot(pose.x_m - x1.x_m, pose.y_m - x1.y_m)
        row["heading_deg"] = _heading_error_deg(pose.heading_rad, x1.heading_rad)
        if tup["task"] in DISAMBIG_TASKS:
            dist = {
                f.name: math.hypot(pose.x_m - o.x_m, pose.y_m - o.y_m)
                for f in task.candidates()
                for o in [task.oracle_pose(f, "slide")]
            }
            named = dist.pop(tup["target"])
            row["nearer_named"] = bool(named < min(dist.values()))
        if success_basin is not None:
            row["in_basin"] = bool(success_basin(tup["task"], tup["layout"], tup["target"], pose))
        rows.append(row)
    return rows


def _summarise(rows: list[dict], by_task: bool = True) -> dict:
    if by_task:
        return {
            t: _summarise([r for r in rows if r["task"] == t], by_task=False)
            for t in sorted({r["task"] for r in rows})
        }
    pos = np.array([r["position_cm"] for r in rows])
    head = np.array([r["heading_deg"] for r in rows])
    out = {
        "n": len(rows),
        "position_cm_mean": float(pos.mean()),
        "position_cm_median": float(np.median(pos)),
        "heading_deg_mean": float(head.mean()),
        "heading_deg_median": float(np.median(head)),
        "within_5cm_5deg": float(np.mean((pos <= 5) & (head <= 5))),
        "share_in_policy_basin": (
            float(np.mean([r["in_basin"] for r in rows])) if rows and "in_basin" in rows[0] else None
        ),
    }
    if rows and all("subset_sd_cm" in r for r in rows):
        out["subset_sd_cm_mean"] = float(np.mean([r["subset_sd_cm"] for r in rows]))
    if any("euler_1_vs_10_cm" in r for r in rows):
        out["euler_1_vs_10_cm_mean"] = float(np.mean([r["euler_1_vs_10_cm"] for r in rows]))
        out["euler_1_vs_10_deg_mean"] = float(np.mean([r["euler_1_vs_10_deg"] for r in rows]))
    dis = [r for r in rows if "nearer_named" in r]
    if dis:
        mid = [r["nearer_named"] for r in dis if r["centre"] == "view_exact"]
        out["nearer_named_from_midpoint"] = float(np.mean(mid)) if mid else None
        out["nearer_named_from_midpoint_n"] = len(mid)
        out["nearer_named_from_any"] = float(np.mean([r["nearer_named"] for r in dis]))
    return out


def attach_to_card(card_path: str | Path, result: dict, label: str | None = None) -> None:
    """Record an evaluation's per-task and overall numbers in an artifact card (under ``evaluation``)."""
    card_path = Path(card_path)
    card = json.loads(card_path.read_text())
    keep = {
        "placer": result["placer"],
        "split": result["split"],
        "data": result["data"],
        "basin_source": result["basin_source"],
        "overall": result["overall"],
        "per_task": result["per_task"],
    }
    card.setdefault("evaluation", {})[label or f"{result['placer']}_{result['split']}"] = keep
    card_path.write_text(json.dumps(card, indent=2))


def main(argv: list[str] | None = None) -> int:
    """``ovmm eval placer --type NAME --split train|heldout``: evaluate a placer and write JSON."""
    from ovmm.bootstrap import prepare_process

    prepare_process()
    p = argparse.ArgumentParser(prog="moflo.evaluate", description=__doc__.splitlines()[0])
    p.add_argument("--type", required=True, help="registered placer name")
    p.add_argument(
        "--checkpoint",
        nargs="*",
        default=None,
        help="checkpoint path, or task=path pairs for a per-task placer (n2m); default: the shipped weights",
    )
    p.add_argument("--split", default="heldout", choices=sorted(SPLIT_FILES))
    p.add_argument("--data", default="runs/moflo_data")
    p.add_argument("--out", default=None, help="JSON result (default runs/moflo_eval/<type>_<split>.json)")
    p.add_argument("--max-per-task", type=int, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--card", default=None, help="artifact JSON card to record the numbers in")
    p.add_argument("--corpus-subsets", type=int, default=None,
                   help="learned placers: predict from the corpus's first K stored point subsets as one "
                        "batch (a corpus rendered with --point-subsets K or more)")
    p.add_argument("--basin", default=str(DEFAULT_BASIN_DIR),
                   help="folder of measured policy basins (ovmm basin); 'none' to skip the basin share")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    out = args.out or f"runs/moflo_eval/{args.type}_{args.split}.json"
    result = evaluate_placer(
        args.type,
        _checkpoint_setting(args.checkpoint),
        args.split,
        args.data,
        out,
        args.max_per_task,
        args.seed,
        success_basin=None if args.basin == "none" else MeasuredBasin(args.basin),
        corpus_subsets=args.corpus_subsets,
    )
    if args.card:
        attach_to_card(args.card, result)
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
