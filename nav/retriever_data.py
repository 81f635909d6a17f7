"""Training data for the learned retriever: rendered training kitchens and what each view answers.

Labels come from ground truth at build time only.

One *scene* is a kitchen (layout, style) with one task's fixture states applied (which drawer or
door stands open). For every scene a view memory is toured (:func:`nav.memory.build_memory`) and
saved as one ``.npz`` holding, per view:

* ``rgb`` (N, P, P, 3) uint8 and ``depth`` (N, P, P) float16 metres (0 where nothing), resized to
  the retriever's input size ``P`` (what the model sees at run time, nothing else);
* ``seg`` (N, P, P) int16: the fixture each pixel shows (index into ``fixture_names``, -1 none),
  read only by the training augmentation, which recolours fixtures one by one so that the model
  does not learn the training styles' colours (never by the model or at run time);
* ``weight`` (Q, N) float32: how well view ``n`` answers query ``q`` (0 = not at all), and the
  query ``texts`` (Q,);
* ``seg_home`` and ``weight_home``: the same from the same poses with the arm at home, as the
  robot sees the kitchen when it has arrived and the placer looks (the gripper hides part of the
  image's lower middle; the tour's views are rendered with the arm stowed out of view).
  ``ovmm train retriever --label-arm home`` trains on these labels; scenes rendered before they
  existed get them added in place by rerunning the command below (one segmentation pass a view).

Labels come from the segmentation: a view answers a query when its target covers at least
:data:`~ovmm.world.camera.MIN_VISIBLE_PIXEL_SHARE` of the image and, where the query names one of
several drawers by side, the target is the largest of them in the view; the weight grows with the
target's pixel share (saturating at ``SHARE_SATURATION``) and its centring, so the model learns to
prefer views that show the target well. Training may further scale the weight by how squarely
the view faces the target's front (:func:`facing_scale`); :func:`mirror_rows` says which labels
a left-right mirrored view answers.

Queries of a scene: the training paraphrases of its own task for each of its targets (every side
of the disambiguation tasks), the training paraphrases of the tasks whose target is the kitchen's
single microwave, sink or stove, and descriptions phrased many ways ("the open drawer on the
left", "a view of the microwave oven"). No held-out paraphrase is ever a training text
(:func:`heldout_texts`; checked).

Every kitchen's three-drawer scenes are toured a second time at the navigator's 0.5 m spacing
(:data:`DENSE_TASKS`, ``*_dense.npz``), for the second training stage.

    python -m nav.retriever_data --out data/retriever --jobs 2
"""

from __future__ import annotations

import argparse
import itertools
import json
import logging
import time
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import cv2
import numpy as np

from ovmm.world.camera import MIN_VISIBLE_PIXEL_SHARE
from ovmm.world.layouts import TRAIN_LAYOUTS

log = logging.getLogger(__name__)

#: Data layout version written into every scene file.
DATA_FORMAT = "ovmm-retriever-data/2"
#: Side length in pixels the views are stored (and the model reads them) at.
IMAGE_PX = 128
#: Depth is clipped to this range (metres) before storing.
MAX_DEPTH_M = 6.0
#: Pixel share at which a view counts as showing its target fully.
SHARE_SATURATION = 0.06
TRAIN_STYLES = (0, 1, 2)
#: Tasks toured per kitchen, and extra seeds, toured in every training style: other open drawers /
#: doors for the single-target tasks; other opening amounts for the disambiguation tasks, whose
#: sided queries need the named drawer to be the largest in view (it is their scarcest label:
#: "middle" has only the three-drawer scenes).
SCENE_TASKS = ("turn_on_microwave", "close_drawer", "close_single_door", "turn_on_sink_faucet",
               "turn_on_stove", "close_drawer_disambig", "close_drawer_disambig_three")
EXTRA_SEEDS = {"close_drawer": (1, 2), "close_single_door": (1, 2, 3), "close_drawer_disambig": (1, 2),
               "close_drawer_disambig_three": (1, 2, 3)}
#: Tour grid spacing (metres) of the training scenes: denser than a run's memory, for more views.
TRAIN_SPACING_M = 0.75
#: Tasks toured a second time in every training style at the navigator's own memory spacing
#: (``DENSE_SPACING_M``, with the same seeds): files ``<scene>_dense.npz``, read by the second
#: training stage only (:func:`nav.train_retriever.load_scenes`). Why: which of three drawers is the
#: largest in view is judged on the views a run's memory holds, and the 0.75 m tours hold few of
#: those. The door's dense tours were measured too and made its retrieval worse
#: (docs/experiments.md, session 22).
DENSE_TASKS = ("close_drawer_disambig_three",)
DENSE_SPACING_M = 0.5
#: File-stem suffix of a dense-tour scene.
DENSE_SUFFIX = "_dense"
#: Tasks whose single target is also queried in every other scene of the kitchen.
KITCHEN_WIDE = ("turn_on_microwave", "turn_on_sink_faucet", "turn_on_stove")

# Descriptions per target kind, made from ground truth: "{n}" a noun, "{s}" a side word.
_NOUNS = {
    "microwave": ("microwave", "microwave oven"),
    "sink": ("sink", "faucet", "kitchen sink", "water tap"),
    "stove": ("stove", "cooktop", "stove top", "range"),
    "drawer": ("drawer", "open drawer"),
    "door": ("cabinet door", "open cabinet door", "open cabinet"),
}
_PLAIN = ("the {n}", "a view of the {n}", "go to the {n}", "find the {n}", "look at the {n}",
          "the {n} in the kitchen", "walk over to the {n}")
_VERBS = {
    "microwave": ("use the {n}", "open the {n}", "operate the {n}"),
    "sink": ("wash up at the {n}", "use the {n}", "fill a glass at the {n}"),
    "stove": ("cook on the {n}", "use the {n}", "heat a pan on the {n}"),
    "drawer": ("close the drawer that is open", "push in the open drawer", "shut the open drawer"),
    "door": ("shut the open cabinet", "close the cabinet that is open", "push the open door shut"),
}
_SIDE_WORDS = {"left": ("left", "leftmost", "left-hand"), "middle": ("middle", "centre", "center"),
               "right": ("right", "rightmost", "right-hand")}
_SIDED = ("close the {s} drawer", "the {s} drawer", "shut the {s} drawer", "the {s} open drawer",
          "go to the {s} drawer", "push the {s} drawer in", "the {s} one of the open drawers",
          "the open drawer on the {p}", "close the open drawer on the {p}", "find the {s} drawer")
_PLACE = {"left": "left", "middle": "middle", "right": "right"}


@dataclass(frozen=True)
class Query:
    """A text and the target it names: a fixture, and the rival fixtures it must beat in size."""

    text: str
    target: str
    rivals: tuple[str, ...] = ()


def heldout_texts() -> set[str]:
    """Every held-out paraphrase of every task, with every slot value (never a training text)."""
    from ovmm.world.tasks import BURNERS, TASKS

    out = set()
    for cls in TASKS.values():
        sides = getattr(cls, "side_phrases", {})
        for template in cls.heldout_instructions:
            for burner, side in itertools.product(BURNERS, list(sides) or [""]):
                text = template.format(burner=burner.replace("_", " "), side=side,
                                       side_phrase=sides.get(side, ""))
                out.add(text)
                out.add(f"{cls.grounding.format()} {text}".strip() if "{" not in cls.grounding else text)
    return out


def _task_texts(task, target: str, rng: np.random.Generator, draws: int = 60) -> list[str]:
    """The task's training paraphrases for ``target`` (full instructions, slots drawn)."""
    return sorted({task.sample(np.random.default_rng(int(rng.integers(1 << 31))), "train",
                               target=target).full_instruction for _ in range(draws)})


def _descriptions(kind: str, side: str | None = None) -> list[str]:
    if side is not None:
        return [t.format(s=s, p=_PLACE[side]) for t in _SIDED for s in _SIDE_WORDS[side]]
    nouns = _NOUNS[kind]
    return [t.format(n=n) for t in (*_PLAIN, *_VERBS[kind]) for n in nouns]


def scene_queries(kitchen, task, instance, rng: np.random.Generator) -> list[Query]:
    """The queries of one scene (see the module docstring)."""
    from ovmm.world.tasks import get_task

    queries: list[Query] = []
    named = task.named()
    if named:  # every side of the disambiguation tasks
        rivals = tuple(f.name for f in named.values())
        for side, fixture in named.items():
            others = tuple(r for r in rivals if r != fixture.name)
            texts = _task_texts(task, fixture.name, rng) + _descriptions("drawer", side)
            queries += [Query(t, fixture.name, others) for t in texts]
    elif task.fixture_type in ("drawer", "door"):
        texts = _task_texts(task, instance.target, rng) + _descriptions(task.fixture_type)
        queries += [Query(t, instance.target) for t in texts]
    for name in KITCHEN_WIDE:
        other = get_task(name, kitchen)
        if len(other.candidates()) != 1:
            continue
        target = other.candidates()[0]
        texts = _task_texts(other, target.name, rng) + _descriptions(target.type)
        queries += [Query(t, target.name) for t in texts]
    held = heldout_texts()
    leaked = sorted({q.text for q in queries} & held)
    if leaked:
        raise AssertionError(f"held-out paraphrases among the training texts: {leaked}")
    return queries


def fixture_pixel_counts(segmentation: np.ndarray, n_fixtures: int,
                         weights: np.ndarray | None = None) -> np.ndarray:
    """(N, n_fixtures) pixel count of each fixture in each view of an (N, H, W) segmentation.

    Pixels hold fixture indices, -1 where none; with ``weights`` (H * W,) each cell is the sum of
    the weights over that fixture's pixels instead.
    """
    n = len(segmentation)
    bins = n_fixtures + 1  # bin 0: no fixture
    # One bincount over every view: view i's pixels go to bins i * bins ... (no loop over views).
    pixels = int(np.prod(segmentation.shape[1:]))
    seg = segmentation.reshape(n, pixels).astype(np.int64) + 1 + bins * np.arange(n)[:, None]
    w = None if weights is None else np.tile(weights, n)
    return np.bincount(seg.ravel(), weights=w, minlength=n * bins).reshape(n, bins)[:, 1:]


def view_weights(segmentation: np.ndarray, fixture_names: tuple[str, ...],
                 queries: list[Query]) -> np.ndarray:
    """(Q, N) weight of every view for every query (0 where the view does not answer it)."""
    n, h, w = segmentation.shape
    f = len(fixture_names)
    counts = fixture_pixel_counts(segmentation, f)
    col_sum = fixture_pixel_counts(segmentation, f, np.tile(np.arange(w, dtype=np.float64), h))
    share = counts / (h * w)
    u = np.where(counts > 0, (col_sum / np.maximum(counts, 1) + 0.5) / w, 0.5)
    centre = 1.0 - 2.0 * np.abs(u - 0.5)
    index = {name: j for j, name in enumerate(fixture_names)}
    out = np.zeros((len(queries), n), dtype=np.float32)
    for q, query in enumerate(queries):
        j = index[query.target]
        ok = share[:, j] >= MIN_VISIBLE_PIXEL_SHARE
        for rival in query.rivals:
            ok &= share[:, j] >= share[:, index[rival]]
        quality = np.minimum(share[:, j] / SHARE_SATURATION, 1.0) + 0.5 * centre[:, j]
        out[q] = np.where(ok, quality, 0.0)
    return out


#: Label scales of :func:`facing_scale` (``ovmm train retriever --oblique-weight`` sets the first):
#: the semantic backend's defaults, as the placer starts from the retrieved pose and from the side
#: it sees little of the front. Applied at training time if asked, so stored scenes keep their labels.
OBLIQUE_WEIGHT = 0.75
BACK_WEIGHT = 0.25
#: The side a named drawer takes in a mirrored view.
MIRROR_SIDE = {"left": "right", "middle": "middle", "right": "left"}


def facing_scale(scene: dict, oblique_weight: float = OBLIQUE_WEIGHT,
                 back_weight: float = BACK_WEIGHT) -> np.ndarray:
    """(Q, N) scale of every view's label for every query by how squarely it faces the target.

    The semantic backend's rule (:func:`nav.retrieval.oblique_scale`). Reads the scene's view
    poses and its kitchen's fixture fronts (ground truth, training only).
    """
    from nav.retrieval import oblique_scale
    from ovmm.world.kitchen import build_kitchen

    kitchen = build_kitchen(scene["meta"]["layout"], scene["meta"]["style"])
    facing = {t: kitchen.fixture(t).facing_heading_rad for t in sorted(set(scene["targets"]))}
    heading = np.asarray(scene["poses"], dtype=np.float64)[:, 2]
    cos = np.stack([np.cos(heading - facing[t]) for t in scene["targets"]])
    return oblique_scale(cos, oblique_weight, back_weight).astype(np.float32)


def rival_margin_scale(scene: dict, margin: float, label_arm: str = "home") -> np.ndarray:
    """(Q, N) scale of every view's label by how clearly the named drawer outsizes its rivals.

    For a query that names one of several drawers by side, ``d = (share - largest rival's share)
    / share`` of the view's pixels (0 at a tie, 1 with no rival in view) and the scale is
    ``min(1, d / margin)``; queries without rivals keep 1. Why: the "largest in view" rule counts
    a near-tie view (two drawers at 3.4 % each) as a full answer, and such a view is the one
    a retriever then returns for "the middle drawer" while the other drawer is as big. Reads the
    stored segmentation of ``label_arm`` (``seg_home`` or the tour's ``seg``; training only).
    """
    if margin <= 0.0:
        raise ValueError(f"margin must be above 0, got {margin}")
    names = [str(f) for f in scene["fixture_names"]]
    counts = fixture_pixel_counts(scene["seg_home" if label_arm == "home" else "seg"], len(names))
    index = {name: j for j, name in enumerate(names)}
    out = np.ones((len(scene["texts"]), len(counts)), dtype=np.float32)
    for q, query in enumerate(stored_queries(scene)):
        if not query.rivals:
            continue
        own = counts[:, index[query.target]]
        rival = counts[:, [index[r] for r in query.rivals]].max(1)
        d = np.where(own > 0, (own - rival) / np.maximum(own, 1.0), 0.0)
        out[q] = np.clip(d / margin, 0.0, 1.0)
    return out


def _named_drawers(scene: dict, kitchen=None) -> dict[str, str]:
    """Side -> fixture name of the drawers the scene's task names by side (empty when none).

    ``kitchen``: the scene's kitchen where the caller has it (built from the scene's meta if not).
    """
    from ovmm.world.kitchen import build_kitchen
    from ovmm.world.tasks import get_task

    kitchen = kitchen or build_kitchen(scene["meta"]["layout"], scene["meta"]["style"])
    return {side: f.name for side, f in get_task(scene["meta"]["task"], kitchen).named().items()}


def mirror_rows(scene: dict) -> np.ndarray:
    """(Q,) for every query, the label row that answers it in the scene's mirrored views.

    A left-right flip puts the drawer named "left" where the right one was: a sided query's labels
    are then those of the drawer on the mirror side (any query naming it; every query of one
    target has the same labels). Other queries keep their own row (one microwave is still the
    microwave).
    """
    targets = [str(t) for t in scene["targets"]]
    rows = np.arange(len(targets))
    named = _named_drawers(scene)
    if not named:
        return rows
    side_of = {name: side for side, name in named.items()}
    first = {}
    for q, t in enumerate(targets):
        first.setdefault(t, q)
    for q, t in enumerate(targets):
        if t in side_of:
            rows[q] = first[named[MIRROR_SIDE[side_of[t]]]]
    return rows


#: Channels of :func:`layout_maps`: fixture kinds (a drawer among the scene's targets is an open
#: one; doors open or closed alike), then the drawers a disambiguation task names by side.
MAP_KINDS = ("open drawer", "closed drawer", "door", "microwave", "sink", "stove")
MAP_CHANNELS = MAP_KINDS + tuple(MIRROR_SIDE)  # the sides: left, middle, right


def layout_maps(scene: dict, cells_hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Where each :data:`MAP_CHANNELS` channel lies in every view, on an ``cells_hw`` grid.

    Returns the (N, C, h, w) share of each grid cell covered by each channel and the (C,) mask of
    the channels this scene defines (the sides only where its task names drawers by side). Read
    from the segmentation: ground truth, training only.
    """
    seg = np.asarray(scene["seg"])
    n, px_h, px_w = seg.shape
    h, w = cells_hw
    if px_h % h or px_w % w:
        raise ValueError(f"views of {px_h}x{px_w} px do not split into a {h}x{w} grid")
    names = [str(f) for f in scene["fixture_names"]]
    targets = {str(t) for t in scene["targets"]}
    side_of = {name: side for side, name in _named_drawers(scene).items()}
    channel_of = np.full(len(names) + 1, -1, np.int64)  # fixture index + 1 -> kind channel
    side_channel = np.full(len(names) + 1, -1, np.int64)
    for i, name in enumerate(names):
        kind = name.split("_")[0]
        if kind == "drawer":
            kind = "open drawer" if name in targets else "closed drawer"
        if kind in MAP_KINDS:
            channel_of[i + 1] = MAP_KINDS.index(kind)
        if name in side_of:
            side_channel[i + 1] = MAP_CHANNELS.index(side_of[name])
    maps = np.zeros((n, len(MAP_CHANNELS), px_h, px_w), bool)
    idx = seg.astype(np.int64) + 1
    for table in (channel_of, side_channel):
        ch = table[idx]
        v, y, x = np.nonzero(ch >= 0)
        maps[v, ch[v, y, x], y, x] = True
    maps = maps.reshape(n, len(MAP_CHANNELS), h, px_h // h, w, px_w // w).mean((3, 5), dtype=np.float32)
    mask = np.ones(len(MAP_CHANNELS), np.float32)
    if not side_of:
        mask[len(MAP_KINDS):] = 0.0
    return maps, mask


def resize_segmentation(segmentation: np.ndarray, px: int = IMAGE_PX) -> np.ndarray:
    """(N, H, W) fixture indices at (N, px, px) int16, nearest neighbour (labels never blend)."""
    seg = np.asarray(segmentation, dtype=np.int16)
    if seg.shape[1] == px and seg.shape[2] == px:
        return seg
    return np.stack([cv2.resize(s, (px, px), interpolation=cv2.INTER_NEAREST) for s in seg])


def resize_views(rgb: np.ndarray, depth_m: np.ndarray, px: int = IMAGE_PX) -> tuple[np.ndarray, np.ndarray]:
    """Views at the retriever's input size: (N, px, px, 3) uint8 and (N, px, px) float16 metres."""
    depth = np.where(np.isfinite(depth_m), np.clip(depth_m, 0.0, MAX_DEPTH_M), 0.0).astype(np.float32)
    small_rgb = np.stack([cv2.resize(im, (px, px), interpolation=cv2.INTER_AREA) for im in rgb])
    small_d = np.stack([cv2.resize(d, (px, px), interpolation=cv2.INTER_NEAREST) for d in depth])
    return small_rgb.astype(np.uint8), small_d.astype(np.float16)


def scene_name(layout: int, style: int, task: str, seed: int, dense: bool = False) -> str:
    """File stem of one scene (``dense``: its tour at :data:`DENSE_SPACING_M`)."""
    return f"l{layout}_s{style}_{task}_seed{seed}" + (DENSE_SUFFIX if dense else "")


def stored_queries(scene: dict, kitchen=None) -> list[Query]:
    """The :class:`Query` list of a stored scene (its texts and targets; the named drawers' rivals)."""
    rivals = tuple(_named_drawers(scene, kitchen).values())
    return [Query(text, target, tuple(r for r in rivals if r != target) if target in rivals else ())
            for text, target in zip(scene["texts"], (str(t) for t in scene["targets"]), strict=True)]


def home_segmentation(env, poses: np.ndarray) -> np.ndarray:
    """(N, H, W) int16 segmentation from ``poses`` with the arm as it is now (at home after a reset)."""
    from ovmm.world.geometry import BasePose

    segs = []
    for start in range(0, len(poses), 64):  # the state restores once a chunk
        segs += env.segment_ego_at([BasePose(*map(float, p)) for p in poses[start:start + 64]])
    return np.stack(segs).astype(np.int16)


def add_home_labels(path: Path, env) -> None:
    """Add ``seg_home`` and ``weight_home`` to a scene file rendered without them (in place, atomically)."""
    from nav.memory import reset_to_task

    scene = load_scene(path)
    meta = scene["meta"]
    reset_to_task(env, meta["task"], int(meta["seed"]))
    if tuple(env.fixture_names) != tuple(str(f) for f in scene["fixture_names"]):
        raise ValueError(f"{path}: the kitchen's fixtures differ from the scene's; render it again")
    seg = home_segmentation(env, np.asarray(scene["poses"]))
    arrays = {k: v for k, v in scene.items() if k not in ("meta", "texts")}
    arrays["texts"] = np.array(scene["texts"])
    arrays["weight_home"] = view_weights(seg, tuple(env.fixture_names), stored_queries(scene, env.kitchen))
    arrays["seg_home"] = resize_segmentation(seg)
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, meta=np.array(json.dumps(meta)), **arrays)
    tmp.replace(path)


def _has_home_labels(path: Path) -> bool:
    with np.load(path, allow_pickle=False) as z:
        return "weight_home" in z.files


def build_kitchen_scenes(job) -> list[str]:
    """Tour the scenes of one kitchen into ``out``; existing files are kept (arm-home labels added).

    ``job`` is ``(layout, style, out, spacing_m, headings[, tasks[, dense_tasks[, dense_spacing_m]]])``,
    tasks default :data:`SCENE_TASKS` (each with its :data:`EXTRA_SEEDS`); then ``dense_tasks``
    (default: :data:`DENSE_TASKS` when the job gives no ``tasks``, else none) toured again at
    ``dense_spacing_m`` (default :data:`DENSE_SPACING_M`) into ``*_dense.npz``. Returns the file
    names written.
    """
    layout, style, out, spacing_m, headings = job[:5]
    tasks = job[5] if len(job) > 5 else SCENE_TASKS
    dense_tasks = job[6] if len(job) > 6 else (DENSE_TASKS if len(job) <= 5 else ())
    dense_spacing_m = job[7] if len(job) > 7 else DENSE_SPACING_M
    tours = [(t, spacing_m, False) for t in tasks] + [(t, dense_spacing_m, True) for t in dense_tasks]
    from nav.memory import build_memory
    from ovmm.bootstrap import prepare_process
    from ovmm.world.env import make_env
    from ovmm.world.tasks import get_task

    prepare_process()  # a fresh worker process

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    env = make_env(layout, style)
    try:
        for task_name, tour_spacing_m, dense in tours:
            for seed in (0, *EXTRA_SEEDS.get(task_name, ())):
                path = out / f"{scene_name(layout, style, task_name, seed, dense)}.npz"
                if path.is_file():
                    if not _has_home_labels(path):
                        t0 = time.perf_counter()
                        add_home_labels(path, env)
                        log.info("%s: arm-home labels added, %.0f s", path.name, time.perf_counter() - t0)
                        written.append(path.name)
                    continue
                try:
                    task = get_task(task_name, env.kitchen)
                except ValueError as err:  # the kitchen has no fixture for the task
                    log.info("skip %s: %s", path.name, err)
                    continue
                t0 = time.perf_counter()
                memory = build_memory(layout, style, task=task_name, seed=seed, spacing_m=tour_spacing_m,
                                      n_headings=headings, progress=False, env=env)
                instance = task.sample(np.random.default_rng(seed))
                rng = np.random.default_rng([layout, style, seed, SCENE_TASKS.index(task_name)])
                queries = scene_queries(env.kitchen, task, instance, rng)
                weight = view_weights(memory.segmentation, memory.fixture_names, queries)
                seg_home = home_segmentation(env, memory.poses)  # the env is in the tour's state
                weight_home = view_weights(seg_home, memory.fixture_names, queries)
                rgb, depth = resize_views(memory.rgb, memory.depth_m)
                meta = {"format": DATA_FORMAT, "layout": layout, "style": style, "task": task_name,
                        "seed": seed, "spacing_m": tour_spacing_m, "headings": headings,
                        "n_views": len(memory), "targets": sorted({q.target for q in queries})}
                tmp = path.with_suffix(".tmp.npz")
                seg = resize_segmentation(memory.segmentation)
                np.savez_compressed(tmp, rgb=rgb, depth=depth, seg=seg, weight=weight, poses=memory.poses,
                                    seg_home=resize_segmentation(seg_home), weight_home=weight_home,
                                    texts=np.array([q.text for q in queries]),
                                    targets=np.array([q.target for q in queries]),
                                    fixture_names=np.array(memory.fixture_names),
                                    meta=np.array(json.dumps(meta)))
                tmp.replace(path)  # a half-written scene is never mistaken for a whole one
                log.info("%s: %d views, %d queries, %.0f s", path.name, len(memory), len(queries),
                         time.perf_counter() - t0)
                written.append(path.name)
    finally:
        env.close()
    return written


def load_scene(path: str | Path) -> dict:
    """One scene file as arrays plus its ``meta`` dict; a wrong format is an error naming the file."""
    with np.load(path, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    meta = json.loads(str(data.pop("meta")))
    if meta.get("format") != DATA_FORMAT:
        raise ValueError(f"{path}: retriever data format {meta.get('format')!r}, expected {DATA_FORMAT!r}")
    data["meta"] = meta
    data["texts"] = [str(t) for t in data["texts"]]
    return data


def main(argv: list[str] | None = None) -> int:
    """``python -m nav.retriever_data``: render every training kitchen's scenes (resumable)."""
    p = argparse.ArgumentParser(description="render the learned retriever's training scenes")
    p.add_argument("--out", default="data/retriever")
    p.add_argument("--layouts", type=int, nargs="*", default=list(TRAIN_LAYOUTS))
    p.add_argument("--styles", type=int, nargs="*", default=list(TRAIN_STYLES))
    p.add_argument("--spacing", type=float, default=TRAIN_SPACING_M, help="tour grid spacing, metres")
    p.add_argument("--headings", type=int, default=8)
    p.add_argument("--dense-spacing", type=float, default=DENSE_SPACING_M,
                   help=f"spacing in metres of the second tours of {', '.join(DENSE_TASKS)} "
                        "(*_dense.npz, for the second training stage); 0: none")
    p.add_argument("--jobs", type=int, default=1)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.dense_spacing < 0:
        p.error(f"--dense-spacing must be 0 (no dense tours) or a spacing in metres, "
                f"got {args.dense_spacing}")
    dense = DENSE_TASKS if args.dense_spacing > 0 else ()
    jobs = [(lay, sty, str(out), args.spacing, args.headings, SCENE_TASKS, dense, args.dense_spacing)
            for sty in args.styles for lay in args.layouts]
    if args.jobs > 1:
        with get_context("spawn").Pool(args.jobs) as pool:
            done = pool.map(build_kitchen_scenes, jobs, chunksize=1)
    else:
        done = [build_kitchen_scenes(j) for j in jobs]
    log.info("%d scenes written to %s", sum(len(d) for d in done), out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
