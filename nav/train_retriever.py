"""Train the learned retriever (:mod:`nav.learned`) on rendered training scenes (:mod:`nav.retriever_data`).

Each step draws a few scenes, a random share of each scene's views and the queries those views
answer; for every query the loss is the cross-entropy of a softmax over *its own scene's* drawn
views against the label weights (normalised, squared so the best views dominate). Negatives
are thus the other views of the same kitchen (the other drawers, the closed ones, the wall),
which is exactly what a query must beat at run time. Three options are off by default (in the
shipped first stage too; the figures are in docs/experiments.md, sessions 14-15; the shipped
second stage scales its labels by facing, session 19):
``--oblique-weight`` scales the labels by how squarely a view faces its target;
``--mirror-p`` shows that share of a step's scenes mirrored left-right with the sided labels
swapped; ``--map-weight`` adds an auxiliary loss on where each fixture kind and named drawer lies
in the image tower's grid (:func:`batch_loss`); ``--rival-margin`` scales a sided drawer query's
labels by how clearly the named drawer outsizes the others (session 20).
Text embeddings of the frozen MiniLM are computed once for every training text. AdamW with a
linear warm-up and cosine decay (``torch.optim.lr_scheduler``).

Progress goes to ``OUT/train_log.jsonl``, the resumable state to ``OUT/train_state.pt`` each epoch
(a rerun with the same ``--out`` resumes), the final weights to ``OUT/learned.pt`` and the card to
``OUT/learned.json``.

    ovmm train retriever --data data/retriever --out artifacts/retriever/first_stage --epochs 20 --threads 2

A second stage (:func:`train_context`; the shipped default model is one, trained from the
first stage in ``artifacts/retriever/first_stage/``): with ``--context-steps K`` the first stage
goes to ``OUT/first_stage/`` and a context model, each view also reading the views K heading
steps to each side at its tour position, is trained from it into ``OUT`` (minutes);
``--context-from WEIGHTS`` trains the second stage alone into ``OUT``; ``--context-members N``
trains N of them (seeds SEED..SEED+N-1) into one ensemble; ``--context-own-shortlist`` then
chooses, on held-out folds of the training layouts, how many views of the highest own cosine a
query ranks (:func:`choose_shortlist`). The first stage reads the 0.75 m tours
only, the second also the dense ones (``*_dense.npz``, :data:`~nav.retriever_data.DENSE_TASKS`).
The shipped one:

    ovmm train retriever --data data/retriever --context-from artifacts/retriever/first_stage/learned.pt \
        --context-own-weight 1 --context-label-arm home --context-oblique-weight 0.75 \
        --context-members 3 --context-own-shortlist --out artifacts/retriever --threads 2

An empty ``--data`` folder is filled first (:mod:`nav.retriever_data`, ``--jobs`` processes), so
that one command reproduces the shipped weights from nothing.
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from nav.learned import (
    DualEncoder,
    RetrieverConfig,
    mirror_neighbours,
    neighbour_grids,
    save_retriever,
    to_model_size,
    views_to_tensor,
)
from nav.retriever_data import (
    DENSE_SUFFIX,
    MAP_CHANNELS,
    MIRROR_SIDE,
    facing_scale,
    layout_maps,
    load_scene,
    mirror_rows,
    resize_segmentation,
    rival_margin_scale,
)
from ovmm.safe_load import load_weights_only

log = logging.getLogger(__name__)

#: Channel order of the mirrored maps: each named side takes its mirror side's channel.
MIRROR_CHANNELS = [MAP_CHANNELS.index(MIRROR_SIDE.get(c, c)) for c in MAP_CHANNELS]


#: Label sets of the training scenes (``label_arm``): the tour's (arm stowed) or the arm at home's.
LABEL_ARMS = ("stowed", "home")


def load_scenes(data_dir: str | Path, px: int, oblique_weight: float = 0.0,
                map_cells: tuple[int, int] | None = None, label_arm: str = "stowed",
                rival_margin: float = 0.0, dense: bool = True) -> list[dict]:
    """Every scene file in ``data_dir`` (sorted by name), views at ``px``; none is an error.

    ``dense=False`` leaves out the dense-tour scenes (``*_dense.npz``,
    :data:`~nav.retriever_data.DENSE_TASKS`): the first stage is trained without them, the second
    with them.

    Each scene's ``weight`` is scaled by :func:`~nav.retriever_data.facing_scale` (with
    ``oblique_weight``; 0 keeps the stored labels), and ``weight_mirror`` holds the labels of its
    left-right mirrored views (:func:`~nav.retriever_data.mirror_rows`). With ``map_cells`` (the
    image tower's grid) each scene also gets ``maps`` and ``map_mask``
    (:func:`~nav.retriever_data.layout_maps`), the targets of the auxiliary loss. With
    ``label_arm="home"`` the labels are those rendered with the arm at home (``weight_home``: what
    the robot sees when it has arrived), else the tour's. With ``rival_margin`` > 0 the labels of
    queries naming one of several drawers are scaled by how clearly it outsizes the others
    (:func:`~nav.retriever_data.rival_margin_scale`), so a near-tie view is no longer a full answer.
    """
    if label_arm not in LABEL_ARMS:
        raise ValueError(f"label_arm {label_arm!r}; allowed: {list(LABEL_ARMS)}")
    if rival_margin < 0.0:
        raise ValueError(f"rival_margin must be 0 (off) or above, got {rival_margin}")
    paths = sorted(Path(data_dir).glob("*.npz"))
    paths = [p for p in paths if not p.name.endswith(".tmp.npz")
             and (dense or not p.stem.endswith(DENSE_SUFFIX))]
    if not paths:
        raise FileNotFoundError(f"{data_dir}: no retriever scenes (*.npz); render them with "
                                "`python -m nav.retriever_data --out {data_dir}`")
    scenes = []
    for p in paths:
        s = load_scene(p)
        s["name"] = p.stem
        if label_arm == "home":
            if "weight_home" not in s:
                raise ValueError(f"{p}: no arm-home labels (weight_home); add them with "
                                 f"`python -m nav.retriever_data --out {data_dir}`")
            s["weight"] = s["weight_home"]
        s["rgb"], s["depth"] = to_model_size(s["rgb"], s["depth"], px)
        s["seg"] = resize_segmentation(s["seg"], px)
        if oblique_weight > 0.0:
            s["weight"] = s["weight"] * facing_scale(s, oblique_weight)
        if rival_margin > 0.0:
            s["weight"] = s["weight"] * rival_margin_scale(s, rival_margin, label_arm)
        s["weight_mirror"] = s["weight"][mirror_rows(s)]
        scenes.append(s)
    if map_cells is not None:
        attach_layout_maps(scenes, map_cells)
    return scenes


def attach_layout_maps(scenes: list[dict], cells_hw: tuple[int, int]) -> None:
    """Give every scene the auxiliary loss's targets on a ``cells_hw`` grid: ``maps`` and ``map_mask``."""
    for s in scenes:
        s["maps"], s["map_mask"] = layout_maps(s, cells_hw)


def text_table(scenes: list[dict], encoder) -> tuple[dict[str, int], torch.Tensor]:
    """Every distinct training text -> row of its frozen MiniLM sentence embedding."""
    texts = sorted({t for s in scenes for t in s["texts"]})
    return {t: i for i, t in enumerate(texts)}, torch.from_numpy(encoder.encode(texts))


def augment(x: torch.Tensor, rng: np.random.Generator, seg: torch.Tensor | None = None,
            shift_px: int = 6, recolour_p: float = 0.5) -> torch.Tensor:
    """Colour jitter and a small random shift of a batch of views; no flip (:func:`batch_loss` mirrors).

    Unseen kitchen styles paint fronts, counters, handles and appliances in colours of their own,
    part by part, so a global jitter alone does not cover them. With ``seg`` (B, P, P) (the
    fixture under each pixel, -1 none; ground truth read at training time only) every region,
    the background included, is recoloured with probability ``recolour_p``: blended towards a
    random colour, which keeps its shading and texture. Then a per-channel gain and offset for
    the whole view, some views grey. Depth is left as it is (no style changes it).
    """
    b = x.shape[0]
    x = x.clone()
    if seg is not None:
        regions = seg.long() + 1  # 0 = no fixture
        r = int(regions.max()) + 1
        alpha = rng.uniform(0.15, 1.0, (b, r, 1)).astype(np.float32)
        alpha[rng.random((b, r)) >= recolour_p] = 1.0
        colour = rng.uniform(-2.0, 2.0, (b, r, 3)).astype(np.float32)  # normalised units: raw 0..1
        a = torch.from_numpy(alpha)[torch.arange(b)[:, None, None], regions].permute(0, 3, 1, 2)
        c = torch.from_numpy(colour)[torch.arange(b)[:, None, None], regions].permute(0, 3, 1, 2)
        x[:, :3] = a * x[:, :3] + (1.0 - a) * c
    gain = torch.from_numpy(rng.uniform(0.7, 1.3, (b, 3, 1, 1)).astype(np.float32))
    bias = torch.from_numpy(rng.uniform(-0.4, 0.4, (b, 3, 1, 1)).astype(np.float32))
    x[:, :3] = x[:, :3] * gain + bias
    grey = torch.from_numpy(rng.random(b) < 0.15)
    x[grey, :3] = x[grey, :3].mean(1, keepdim=True).expand(-1, 3, -1, -1)
    dx, dy = (int(v) for v in rng.integers(-shift_px, shift_px + 1, 2))
    return torch.roll(x, shifts=(dy, dx), dims=(2, 3))


def batch_loss(model: DualEncoder, scenes: list[dict], picks: list[tuple[int, np.ndarray, np.ndarray, bool]],
               text_index: dict[str, int], text_emb: torch.Tensor, rng: np.random.Generator,
               train: bool = True, map_head: torch.nn.Module | None = None,
               map_weight: float = 0.0) -> torch.Tensor:
    """Mean per-query cross-entropy over each query's own scene's drawn views.

    A pick whose ``mirror`` flag is set shows its views flipped left-right and scores them against
    the mirrored labels (``weight_mirror``): "the left drawer" then answers with the drawer that
    appears on the left, whatever the layout (meant to make sides be read from the image).

    With ``map_head`` (a 1x1 convolution over the image tower's feature grid) ``map_weight`` times
    an auxiliary loss is added: per grid cell, which fixture kinds and which named drawers cover
    it (:func:`~nav.retriever_data.layout_maps`; binary cross-entropy against the covered share,
    saturating at a quarter of the cell). It asks the grid the embedding is read from to keep
    where each drawer is and how much of the view it fills, which the sided queries need.
    """
    images, segs = [], []
    for si, views, _, mirror in picks:
        s = scenes[si]
        x = views_to_tensor(s["rgb"][views], s["depth"][views], model.config.use_depth)
        seg = torch.from_numpy(s["seg"][views])
        images.append(x.flip(3) if mirror else x)
        segs.append(seg.flip(2) if mirror else seg)
    x = torch.cat(images)
    if train:
        x = augment(x, rng, torch.cat(segs))
    grid = model.image_grid(x)
    img = model.embed_grid(grid)
    losses, start = [], 0
    for si, views, queries, mirror in picks:
        losses.append(query_losses(model, scenes[si], img[start:start + len(views)], views, queries, mirror,
                                   text_index, text_emb))
        start += len(views)
    loss = torch.cat(losses).mean()
    if map_head is not None and map_weight > 0.0:
        maps, masks = [], []
        for si, views, _, mirror in picks:
            m = torch.from_numpy(scenes[si]["maps"][views])
            if mirror:  # the grid flips, and the named sides swap
                m = m.flip(3)[:, MIRROR_CHANNELS]
            maps.append(m)
            masks.append(torch.from_numpy(scenes[si]["map_mask"]).expand(len(views), -1))
        target = (torch.cat(maps) * 4.0).clamp(max=1.0)
        mask = torch.cat(masks)[:, :, None, None].expand_as(target)
        bce = F.binary_cross_entropy_with_logits(map_head(grid), target, reduction="none")
        loss = loss + map_weight * (bce * mask).sum() / mask.sum().clamp(min=1.0)
    return loss


def query_losses(model: DualEncoder, scene: dict, img: torch.Tensor, views: np.ndarray, queries: np.ndarray,
                 mirror: bool, text_index: dict[str, int], text_emb: torch.Tensor) -> torch.Tensor:
    """(len(queries),) cross-entropies of each query's softmax over the drawn views' embeddings ``img``.

    The target is the query's label weights over those views, squared and normalised (the mirrored
    labels when the views were shown mirrored).
    """
    rows = torch.tensor([text_index[scene["texts"][q]] for q in queries])
    txt = model.embed_texts(text_emb[rows])
    logits = model.log_scale.exp().clamp(max=100.0) * txt @ img.T
    labels = scene["weight_mirror"] if mirror else scene["weight"]
    w = torch.from_numpy(labels[np.ix_(queries, views)].astype(np.float32)) ** 2
    target = w / w.sum(1, keepdim=True)
    return -(target * F.log_softmax(logits, -1)).sum(1)


def draw(scenes: list[dict], rng: np.random.Generator, n_scenes: int, n_views: int,
         n_queries: int, mirror_p: float = 0.0, answer_neighbours: int = 0
         ) -> list[tuple[int, np.ndarray, np.ndarray, bool]]:
    """(scene, drawn views, answered queries, mirrored) for a step.

    Queries with no drawn answer are left out; each scene is mirrored with probability ``mirror_p``.
    With ``answer_neighbours`` m > 0 (scenes with ``neighbours``, as :func:`train_context` gives
    them), up to m views that answer some query of the scene are drawn as well, each with its
    heading neighbours: the views a context model confuses with an answer are the ones beside it,
    and a random draw rarely puts them in the same softmax.
    """
    picks = []
    for si in rng.choice(len(scenes), size=min(n_scenes, len(scenes)), replace=False):
        s = scenes[si]
        n = len(s["rgb"])
        views = np.sort(rng.choice(n, size=min(n_views, n), replace=False))
        mirror = bool(mirror_p > 0.0 and rng.random() < mirror_p)
        labels = s["weight_mirror"] if mirror else s["weight"]
        if answer_neighbours > 0:
            answers = np.flatnonzero((labels > 0).any(0))
            if len(answers):
                chosen = rng.choice(answers, size=min(answer_neighbours, len(answers)), replace=False)
                extra = np.concatenate([chosen, s["neighbours"][chosen].ravel()])
                views = np.unique(np.concatenate([views, extra[extra >= 0]]))
        answered = np.flatnonzero((labels[:, views] > 0).any(1))
        if len(answered) == 0:
            continue
        queries = rng.choice(answered, size=min(n_queries, len(answered)), replace=False)
        picks.append((int(si), views, queries, mirror))
    return picks


@torch.inference_mode()
def top1_accuracy(model: DualEncoder, scenes: list[dict], text_index, text_emb, embed_scene=None) -> float:
    """Share of queries whose best view over the whole scene answers them.

    ``embed_scene(scene)`` gives the (N, D) view embeddings (default: the image tower over the
    scene's views, no context).
    """
    def plain(s):
        return torch.cat([model.embed_images(views_to_tensor(s["rgb"][a:a + 128], s["depth"][a:a + 128],
                                                             model.config.use_depth))
                          for a in range(0, len(s["rgb"]), 128)])

    model.eval()
    hits, total = 0, 0
    for s in scenes:
        img = (embed_scene or plain)(s)
        rows = torch.tensor([text_index[t] for t in s["texts"]])
        best = (model.embed_texts(text_emb[rows]) @ img.T).argmax(1).numpy()
        hits += int((s["weight"][np.arange(len(best)), best] > 0).sum())
        total += len(best)
    model.train()
    return hits / max(total, 1)


def warmup_cosine(opt: torch.optim.Optimizer, total_steps: int, max_warmup: int):
    """Linear warm-up (a tenth of the steps, at most ``max_warmup``) then cosine decay."""
    warm = max(1, min(max_warmup, total_steps // 10))
    return torch.optim.lr_scheduler.SequentialLR(
        opt, [torch.optim.lr_scheduler.LinearLR(opt, 0.05, 1.0, warm),
              torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(1, total_steps - warm))], [warm])


def run_epoch(opt: torch.optim.Optimizer, sched, steps: int, step_loss) -> list[float]:
    """``steps`` optimiser steps on ``step_loss()``; the losses."""
    losses = []
    for _ in range(steps):
        loss = step_loss()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        losses.append(loss.item())
    return losses


def log_epoch(log_path: Path, label: str, epoch: int, epochs: int, losses: list[float], acc: float,
              lr: float, t0: float) -> None:
    """One line of ``train_log.jsonl`` and of the log."""
    row = {"stage": label, "epoch": epoch + 1, "loss": float(np.mean(losses)), "probe_top1": acc, "lr": lr,
           "epoch_s": time.time() - t0}
    log.info("%s %d/%d loss %.4f probe top-1 %.3f (%.0f s)", label, epoch + 1, epochs, row["loss"], acc,
             row["epoch_s"])
    with log_path.open("a") as f:
        f.write(json.dumps(row) + "\n")


def scenes_summary(data_dir: str | Path, scenes: list[dict], **extra) -> dict:
    """The ``data`` entry of a card: the folder, scene and view counts (then ``extra``), layouts, styles."""
    return {"folder": str(data_dir), "scenes": len(scenes), "views": int(sum(len(s["rgb"]) for s in scenes)),
            **extra, "layouts": sorted({s["meta"]["layout"] for s in scenes}),
            "styles": sorted({s["meta"]["style"] for s in scenes})}


def train(data_dir: str | Path, out_dir: str | Path, epochs: int = 30, steps_per_epoch: int = 100,
          n_scenes: int = 4, n_views: int = 48, n_queries: int = 24, lr: float = 2e-3,
          weight_decay: float = 0.05, seed: int = 0, config: RetrieverConfig | None = None,
          eval_scenes: int = 8, encoder=None, oblique_weight: float = 0.0,
          mirror_p: float = 0.0, map_weight: float = 0.0, label_arm: str = "stowed",
          rival_margin: float = 0.0, command: str | None = None) -> dict:
    """Train (or resume) and write ``learned.pt`` and its card into ``out_dir``; returns the card.

    ``oblique_weight`` scales labels by facing, ``rival_margin`` by how clearly a named drawer
    outsizes its rivals, and ``label_arm`` picks them (:func:`load_scenes`); ``mirror_p`` is the share
    of scenes shown mirrored in a step; ``map_weight`` weighs the auxiliary layout-map loss
    (:func:`batch_loss`; its head is used in training only and not saved with the weights).
    """
    from nav.learned import shared_sentence_encoder

    config = config or RetrieverConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.time()
    scenes = load_scenes(data_dir, config.image_px, oblique_weight, label_arm=label_arm, dense=False,
                         rival_margin=rival_margin)
    text_index, text_emb = text_table(scenes, encoder or shared_sentence_encoder())
    torch.manual_seed(seed)
    model = DualEncoder(config)
    map_head = None
    if map_weight > 0.0:
        map_head = torch.nn.Conv2d(config.grid_channels, len(MAP_CHANNELS), 1)
        attach_layout_maps(scenes, model.grid_hw)  # the grid is known once the model is built
    params = list(model.parameters()) + (list(map_head.parameters()) if map_head is not None else [])
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay)
    sched = warmup_cosine(opt, epochs * steps_per_epoch, 200)
    state_path, log_path = out / "train_state.pt", out / "train_log.jsonl"
    epoch0, elapsed0 = 0, 0.0
    if state_path.is_file():
        state = load_weights_only(state_path)
        model.load_state_dict(state["model"])
        if map_head is not None:
            map_head.load_state_dict(state["map_head"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        epoch0, elapsed0 = int(state["epoch"]), float(state["elapsed_s"])
        log.info("resumed from %s at epoch %d", state_path, epoch0)
    probe = probe_scenes(scenes, eval_scenes)
    model.train()
    acc = None
    for epoch in range(epoch0, epochs):
        rng = np.random.default_rng([seed, epoch])
        t0 = time.time()

        def step_loss(rng=rng):
            picks = draw(scenes, rng, n_scenes, n_views, n_queries, mirror_p)
            return batch_loss(model, scenes, picks, text_index, text_emb, rng, map_head=map_head,
                              map_weight=map_weight)

        losses = run_epoch(opt, sched, steps_per_epoch, step_loss)
        acc = top1_accuracy(model, probe, text_index, text_emb)
        log_epoch(log_path, "epoch", epoch, epochs, losses, acc, sched.get_last_lr()[0], t0)
        torch.save({"model": model.state_dict(), "optimizer": opt.state_dict(),
                    **({"map_head": map_head.state_dict()} if map_head is not None else {}),
                    "scheduler": sched.state_dict(), "epoch": epoch + 1,
                    "elapsed_s": elapsed0 + time.time() - t_start}, state_path)
    model.eval()
    weights = out / "learned.pt"
    save_retriever(model, weights)
    n_params = sum(p.numel() for p in model.parameters())
    card = {
        "artifact": "learned retriever (nav.learned.DualEncoder)",
        "weights": weights.name, "size_bytes": weights.stat().st_size, "parameters": n_params,
        "config": model.config.__dict__,
        "data": scenes_summary(data_dir, scenes, queries=int(sum(len(s["texts"]) for s in scenes)),
                               distinct_texts=len(text_index)),
        "training": {"epochs": epochs, "steps_per_epoch": steps_per_epoch, "scenes_per_step": n_scenes,
                     "views_per_scene": n_views, "queries_per_scene": n_queries, "lr": lr,
                     "weight_decay": weight_decay, "seed": seed, "oblique_weight": oblique_weight,
                     "mirror_p": mirror_p, "map_weight": map_weight, "label_arm": label_arm,
                     "rival_margin": rival_margin,
                     "threads": torch.get_num_threads(),
                     "wall_s": round(elapsed0 + time.time() - t_start, 1), "machine": platform.processor()
                     or platform.machine(), "command": command or _command(None)},
        "probe_top1_train_scenes": acc,
    }
    (out / "learned.json").write_text(json.dumps(card, indent=2) + "\n")
    return card


@torch.inference_mode()
def frozen_grids(model: DualEncoder, scene: dict, rng: np.random.Generator, copies: int = 2,
                 batch: int = 128) -> torch.Tensor:
    """(copies, 2, N, C, h, w) the frozen image tower's grids of a scene's views.

    Copy 0 is the plain view, the others are augmented (:func:`augment`, as the first stage saw
    its views); index 1 of the second axis holds the grids of the views mirrored left-right.
    """
    out = torch.zeros((copies, 2, len(scene["rgb"]), model.config.grid_channels, *model.grid_hw))
    for a in range(0, len(scene["rgb"]), batch):
        x = views_to_tensor(scene["rgb"][a:a + batch], scene["depth"][a:a + batch], model.config.use_depth)
        seg = torch.from_numpy(scene["seg"][a:a + batch])
        for c in range(copies):
            xc = x if c == 0 else augment(x, rng, seg)
            out[c, 0, a:a + batch] = model.image_grid(xc)
            out[c, 1, a:a + batch] = model.image_grid(xc.flip(3))
    return out


def context_loss(model: DualEncoder, scenes: list[dict], picks, text_index: dict[str, int],
                 text_emb: torch.Tensor, rng: np.random.Generator, own_weight: float = 0.0,
                 score_weight: float = 0.0) -> torch.Tensor:
    """:func:`batch_loss` for a context model over precomputed grids (``scene["grids"]``).

    Each pick reads one random copy of its scene's grids; a mirrored pick reads the mirrored grids,
    and its views' left and right neighbours swap (:func:`~nav.learned.mirror_neighbours`: the
    mirror of what lay to the right now lies to the left). The loss is on the context embedding,
    plus ``own_weight`` times the same loss on the view's own embedding
    (:meth:`~nav.learned.DualEncoder.embed_parts`; for ``context_with_own`` models), plus
    ``score_weight`` times the loss on the embedding the retriever scores with
    (:meth:`~nav.learned.DualEncoder.embed_grid`: for those models the mean of the two, so a view
    whose neighbours show the target but which does not is ranked below one that shows it).
    """
    losses = []
    for si, views, queries, mirror in picks:
        s = scenes[si]
        grids = s["grids"][rng.integers(len(s["grids"])), int(mirror)]
        nbr = mirror_neighbours(s["neighbours"][views]) if mirror else s["neighbours"][views]
        own, context = model.embed_parts(grids[views], neighbour_grids(grids, nbr))
        loss = query_losses(model, s, context, views, queries, mirror, text_index, text_emb)
        if own_weight > 0.0:
            loss = loss + own_weight * query_losses(model, s, own, views, queries, mirror,
                                                    text_index, text_emb)
        if score_weight > 0.0:
            loss = loss + score_weight * query_losses(model, s, model.scored(own, context), views, queries,
                                                      mirror, text_index, text_emb)
        losses.append(loss)
    return torch.cat(losses).mean()


def probe_scenes(scenes: list[dict], n: int) -> list[dict]:
    """``n`` scenes spread evenly over ``scenes`` (all when fewer): a stage's training probe."""
    return [scenes[i] for i in np.linspace(0, len(scenes) - 1, min(n, len(scenes))).astype(int)]


def context_embeddings(model: DualEncoder):
    """``embed_scene`` for :func:`top1_accuracy` of a context model: its scenes' plain grids."""
    def embed(s):
        grids = s["grids"][0, 0]
        return model.embed_grid(grids, neighbour_grids(grids, s["neighbours"]))
    return embed


def train_context(base_weights: str | Path, data_dir: str | Path, out_dir: str | Path, epochs: int = 20,
                  steps_per_epoch: int = 100, n_scenes: int = 8, n_views: int = 64, n_queries: int = 24,
                  lr: float = 1e-3, weight_decay: float = 0.05, seed: int = 0, copies: int = 2,
                  mirror_p: float = 0.5, context_steps: int = 1, eval_scenes: int = 8,
                  own_weight: float = 0.0, label_arm: str = "stowed", oblique_weight: float = 0.0,
                  rival_margin: float = 0.0, members: int = 1, score_weight: float = 0.0,
                  answer_neighbours: int = 0, own_shortlist: bool = False, encoder=None,
                  command: str | None = None) -> dict:
    """Second stage: a context model (``RetrieverConfig.context_steps``) from a trained retriever.

    The base model's image tower (``features`` and ``grid``) is frozen and its grids of every
    training view are computed once (:func:`frozen_grids`); the context projection (zero at first,
    so training starts from the base model's embeddings), the image and text projections and the
    temperature are trained on the first stage's loss, each view reading its heading neighbours'
    grids (:func:`~nav.learned.heading_neighbours`). With ``own_weight`` > 0 the model is a
    ``context_with_own`` one and the view's own embedding is trained too (:func:`context_loss`),
    ``score_weight`` weighs a loss on the score the retriever ranks by, and ``answer_neighbours``
    puts answers' heading neighbours in each softmax (:func:`draw`).
    ``label_arm`` picks the labels, ``oblique_weight`` scales them by facing and ``rival_margin`` by
    how clearly a named drawer outsizes its rivals (:func:`load_scenes`).
    With ``members`` > 1, that many second stages are trained on the same grids, member ``i`` with
    seed ``seed + i`` (member 0 is the single model of ``seed``), and saved as one
    :class:`~nav.learned.EnsembleEncoder`.
    With ``own_shortlist`` (a ``context_with_own`` model, ``own_weight`` > 0) a query then ranks
    only the views of the highest own cosines (:class:`~nav.learned.OwnShortlist`), as many as
    give the best held-out top-1 (:func:`choose_shortlist`; none if no size beats the plain mean):
    one more second stage per training layout, trained without it, is read on it
    (:func:`context_folds`).
    Writes ``learned.pt``, ``learned.json`` and ``train_log.jsonl`` into ``out_dir`` (not
    resumable: it takes minutes).
    """
    from nav.learned import (
        EnsembleEncoder,
        OwnShortlist,
        heading_neighbours,
        load_retriever,
        shared_sentence_encoder,
    )
    from ovmm.files import file_sha256

    t_start = time.time()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    base, base_id = load_retriever(base_weights)
    if base.config.context_steps:
        raise ValueError(f"{base_weights}: already a context model; train the context from a first-stage one")
    if context_steps < 1:
        raise ValueError(f"context_steps must be at least 1, got {context_steps}")
    if own_weight < 0.0:
        raise ValueError(f"own_weight must be at least 0, got {own_weight}")
    if members < 1:
        raise ValueError(f"members must be at least 1, got {members}")
    if own_shortlist and own_weight <= 0.0:
        raise ValueError("the own-view shortlist ranks by a view's own cosine: it needs own_weight > 0 "
                         f"(a context_with_own model), got {own_weight}")
    if score_weight < 0.0 or answer_neighbours < 0:
        raise ValueError(f"score_weight and answer_neighbours must be at least 0, got {score_weight} "
                         f"and {answer_neighbours}")
    scenes = load_scenes(data_dir, base.config.image_px, oblique_weight, label_arm=label_arm,
                         rival_margin=rival_margin)
    text_index, text_emb = text_table(scenes, encoder or shared_sentence_encoder())
    rng = np.random.default_rng(seed)
    base.eval()  # the frozen tower's BatchNorm keeps its statistics
    for s in scenes:
        s["grids"] = frozen_grids(base, s, rng, copies)
        s["neighbours"] = heading_neighbours(s["poses"], int(s["meta"]["headings"]), context_steps)
    grid_s = time.time() - t_start
    log.info("frozen grids of %d views in %.0f s", sum(len(s["rgb"]) for s in scenes), grid_s)
    probe = probe_scenes(scenes, eval_scenes)
    log_path = out / "train_log.jsonl"
    log_path.unlink(missing_ok=True)
    member_kw = dict(epochs=epochs, steps_per_epoch=steps_per_epoch, n_scenes=n_scenes, n_views=n_views,
                     n_queries=n_queries, lr=lr, weight_decay=weight_decay, mirror_p=mirror_p,
                     score_weight=score_weight, answer_neighbours=answer_neighbours)
    trained, member_probe = [], []
    for i in range(members):
        model, acc = _train_context_member(
            base, scenes, probe, text_index, text_emb, log_path, seed + i, context_steps, own_weight,
            label="context epoch" if members == 1 else f"context member {i} epoch", **member_kw)
        trained.append(model)
        member_probe.append(acc)
    final = trained[0] if members == 1 else EnsembleEncoder(trained)
    acc = member_probe[0] if members == 1 else top1_accuracy(final, probe, text_index, text_emb,
                                                            embed_scene=context_embeddings(final))
    shortlist_card = None
    if own_shortlist:
        t_folds = time.time()
        records = context_folds(base, scenes, text_index, text_emb, log_path, seed, context_steps,
                                own_weight, **member_kw)
        size, table = choose_shortlist(records)
        shortlist_card = {"chosen": size, "folds": sorted({r["layout"] for r in records}), "fold_seed": seed,
                          "held_out_top1": {str(k): v for k, v in table.items()},
                          "wall_s": round(time.time() - t_folds, 1)}
        log.info("own-view shortlist %d (held-out top-1 %.4f; none %.4f)", size, table[size]["all"],
                 table[0]["all"])
        if size:
            final = OwnShortlist(final, size)
    weights = out / "learned.pt"
    save_retriever(final, weights)
    card = {
        "artifact": "learned retriever with heading context (nav.learned.DualEncoder, config.context_steps)"
                    + ("" if members == 1 else f", an ensemble of {members} (nav.learned.EnsembleEncoder)"),
        "weights": weights.name, "size_bytes": weights.stat().st_size,
        "parameters": sum(p.numel() for p in final.parameters()),  # the shared tower counted once
        "config": trained[0].config.__dict__,
        "base": {"weights": str(base_weights), "id": base_id, "sha256": file_sha256(base_weights)},
        "data": scenes_summary(data_dir, scenes),
        "training": {"stage": "context", "epochs": epochs, "steps_per_epoch": steps_per_epoch,
                     "scenes_per_step": n_scenes, "views_per_scene": n_views, "queries_per_scene": n_queries,
                     "lr": lr, "weight_decay": weight_decay, "seed": seed, "copies": copies,
                     "mirror_p": mirror_p, "context_steps": context_steps, "own_weight": own_weight,
                     "score_weight": score_weight, "answer_neighbours": answer_neighbours,
                     "label_arm": label_arm, "oblique_weight": oblique_weight,
                     "rival_margin": rival_margin, "threads": torch.get_num_threads(),
                     "grid_s": round(grid_s, 1),
                     "wall_s": round(time.time() - t_start, 1),
                     "machine": platform.processor() or platform.machine(),
                     "command": command or _command(None)},
        "probe_top1_train_scenes": acc,
    }
    if shortlist_card is not None:
        if shortlist_card["chosen"]:
            card["artifact"] += f", ranked within an own-view shortlist of {shortlist_card['chosen']} " \
                                "(nav.learned.OwnShortlist)"
        card["own_shortlist"] = shortlist_card
    if members > 1:
        card["training"].update(members=members, member_seeds=[seed + i for i in range(members)],
                                member_probe_top1_train_scenes=member_probe)
    (out / "learned.json").write_text(json.dumps(card, indent=2) + "\n")
    return card


def _train_context_member(base: DualEncoder, scenes: list[dict], probe: list[dict], text_index, text_emb,
                          log_path: Path, seed: int, context_steps: int, own_weight: float, *, epochs: int,
                          steps_per_epoch: int, n_scenes: int, n_views: int, n_queries: int, lr: float,
                          weight_decay: float, mirror_p: float, score_weight: float, answer_neighbours: int,
                          label: str) -> tuple[DualEncoder, float]:
    """One second stage of :func:`train_context` over the scenes' precomputed grids: (model, probe top-1)."""
    from nav.learned import with_context

    torch.manual_seed(seed)
    model = with_context(base, context_steps, with_own=own_weight > 0.0)
    model.features.requires_grad_(False)
    model.grid.requires_grad_(False)
    model.eval()  # the frozen tower's BatchNorm keeps its statistics
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay)
    sched = warmup_cosine(opt, epochs * steps_per_epoch, 100)
    acc = None
    for epoch in range(epochs):
        erng = np.random.default_rng([seed, epoch])
        t0 = time.time()

        def step_loss(erng=erng):
            picks = draw(scenes, erng, n_scenes, n_views, n_queries, mirror_p, answer_neighbours)
            return context_loss(model, scenes, picks, text_index, text_emb, erng, own_weight, score_weight)

        losses = run_epoch(opt, sched, steps_per_epoch, step_loss)
        acc = top1_accuracy(model, probe, text_index, text_emb, embed_scene=context_embeddings(model))
        log_epoch(log_path, label, epoch, epochs, losses, acc, sched.get_last_lr()[0], t0)
    model.eval()
    return model, acc


#: Shortlist sizes :func:`choose_shortlist` tries (0: none, the mean over every view).
SHORTLIST_SIZES = (0, 1, 2, 3, 4, 5, 8, 16)


@torch.inference_mode()
def fold_records(model: DualEncoder, scenes: list[dict], text_index: dict[str, int],
                 text_emb: torch.Tensor) -> list[dict]:
    """Per scene, every text's own and context cosines with the scene's views, and its answers.

    ``model`` is a ``context_with_own`` context model and ``scenes`` have ``grids`` and
    ``neighbours`` (:func:`train_context`); the plain grids are read (copy 0, not mirrored). Each
    record holds the (T, N) ``own`` and ``context`` cosines, the (T, N) ``answers`` (label > 0)
    and the scene's ``task`` and ``layout``.
    """
    model.eval()
    out = []
    for s in scenes:
        grids = s["grids"][0, 0]
        own, context = model.embed_parts(grids, neighbour_grids(grids, s["neighbours"]))
        txt = model.embed_texts(text_emb[torch.tensor([text_index[t] for t in s["texts"]])])
        out.append({"own": txt @ own.T, "context": txt @ context.T,
                    "answers": torch.from_numpy(s["weight"] > 0), "task": str(s["meta"]["task"]),
                    "layout": int(s["meta"]["layout"])})
    return out


def shortlist_top1(records: list[dict], shortlist: int) -> dict[str, float]:
    """Top-1 share of the answered queries per task (and ``all``) over ``records``.

    A query ranks by the mean of the own and context cosines among the ``shortlist`` views of the
    highest own cosine (0: among every view).
    """
    from nav.learned import own_shortlist_mask

    hits: dict[str, list[int]] = {}
    for r in records:
        score = (r["own"] + r["context"]) / 2
        if shortlist:
            keep = torch.from_numpy(own_shortlist_mask(r["own"].numpy(), shortlist))
            score = torch.where(keep, score, torch.full_like(score, -torch.inf))
        answered = r["answers"].any(1)
        best = score.argmax(1)
        h = r["answers"][torch.arange(len(best)), best][answered]
        for key in (r["task"], "all"):
            hits.setdefault(key, [0, 0])
            hits[key][0] += int(h.sum())
            hits[key][1] += int(answered.sum())
    return {k: round(a / max(n, 1), 4) for k, (a, n) in sorted(hits.items())}


def choose_shortlist(records: list[dict], sizes: tuple[int, ...] = SHORTLIST_SIZES) -> tuple[int, dict]:
    """The own-view shortlist size of the best held-out top-1 over all queries, and every size's.

    ``records`` (:func:`fold_records`) come from second stages that did not see their layouts.
    Ties go to no shortlist, then to the larger size (the nearer to the plain mean).
    """
    table = {k: shortlist_top1(records, k) for k in sizes}
    best = max(sizes, key=lambda k: (table[k]["all"], k == 0, k))
    return best, table


def context_folds(base: DualEncoder, scenes: list[dict], text_index: dict[str, int],
                  text_emb: torch.Tensor, log_path: Path, seed: int, context_steps: int,
                  own_weight: float, **member_kw) -> list[dict]:
    """Held-out cosines of every training layout: a second stage trained without it, read on it.

    One member per layout (seed ``seed``, :func:`_train_context_member`'s settings ``member_kw``)
    on the other layouts' scenes, and its :func:`fold_records` on that layout's scenes.
    """
    layouts = sorted({int(s["meta"]["layout"]) for s in scenes})
    if len(layouts) < 2:
        raise ValueError(f"held-out folds need scenes of two layouts or more, got layouts {layouts}")
    records = []
    for held in layouts:
        train_s = [s for s in scenes if int(s["meta"]["layout"]) != held]
        val_s = [s for s in scenes if int(s["meta"]["layout"]) == held]
        model, _ = _train_context_member(base, train_s, probe_scenes(train_s, 8), text_index, text_emb,
                                         log_path, seed, context_steps, own_weight,
                                         label=f"context fold {held} epoch", **member_kw)
        records += fold_records(model, val_s, text_index, text_emb)
    return records


def _command(argv: list[str] | None) -> str:
    """The command line that ran the training, as the card records it."""
    return " ".join(["ovmm train retriever", *(sys.argv[1:] if argv is None else argv)])


def main(argv: list[str] | None = None) -> int:
    """``ovmm train retriever``: train (or resume) and write the weights and card."""
    p = argparse.ArgumentParser(description="train the learned retriever (nav.learned)")
    p.add_argument("--data", default="data/retriever", help="scenes from python -m nav.retriever_data")
    p.add_argument("--out", default="artifacts/retriever")
    p.add_argument("--epochs", type=int, default=30)
    p.add_argument("--steps-per-epoch", type=int, default=100)
    p.add_argument("--scenes-per-step", type=int, default=4)
    p.add_argument("--views-per-scene", type=int, default=48)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--oblique-weight", type=float, default=0.0,
                   help="label scale 1 - w (1 - cos) of a view by how squarely it faces the target "
                        "(0: off, the shipped first stage; 0.75 tried in session 14)")
    p.add_argument("--mirror-p", type=float, default=0.0,
                   help="share of scenes shown mirrored left-right (sided labels swapped)")
    p.add_argument("--map-weight", type=float, default=0.0,
                   help="weight of the auxiliary loss on where each fixture kind and named drawer lies "
                        "in the image tower's grid (0: off)")
    p.add_argument("--context-steps", type=int, default=0,
                   help="a second stage: a view also reads the views this many heading steps to each side "
                        "(the first stage then goes to OUT/first_stage); 0: the first stage only, into OUT")
    p.add_argument("--context-from", default=None, metavar="WEIGHTS",
                   help="train only the second stage (1 step unless --context-steps says), from these "
                        "first-stage weights")
    p.add_argument("--context-epochs", type=int, default=20)
    p.add_argument("--context-lr", type=float, default=1e-3)
    p.add_argument("--context-views-per-scene", type=int, default=64,
                   help="views of a scene in each query's softmax in the second stage (its grids are "
                        "precomputed, so every view costs little; more than a scene has: all of them)")
    p.add_argument("--context-mirror-p", type=float, default=0.5,
                   help="share of the second stage's scenes shown mirrored left-right")
    p.add_argument("--context-own-weight", type=float, default=0.0,
                   help="weight of the loss on a view's own embedding; > 0 makes a model that scores the "
                        "mean of its own and its context cosines (config.context_with_own); 0: off")
    p.add_argument("--context-members", type=int, default=1,
                   help="second stages trained on the same grids with seeds SEED, SEED+1, ... and shipped as "
                        "one ensemble whose score is their mean (nav.learned.EnsembleEncoder); 1: one model")
    p.add_argument("--context-score-weight", type=float, default=0.0,
                   help="weight of a loss on the score the retriever ranks by (with --context-own-weight: "
                        "the mean of the view's own and context cosines); 0: off")
    p.add_argument("--context-answer-neighbours", type=int, default=0,
                   help="views answering a query drawn into each softmax with their heading neighbours, "
                        "per scene and step (hard negatives for the context); 0: off")
    p.add_argument("--context-own-shortlist", action="store_true",
                   help="rank only the views of the highest own cosines (nav.learned.OwnShortlist), as many "
                        "as give the best top-1 on held-out training layouts (one more second stage per "
                        "layout, trained without it); needs --context-own-weight > 0")
    p.add_argument("--label-arm", choices=LABEL_ARMS, default="stowed",
                   help="labels from the tour's views (arm stowed) or from the same poses with the arm at "
                        "home, as the robot sees the kitchen when it has arrived")
    p.add_argument("--context-label-arm", choices=LABEL_ARMS, default=None,
                   help="the second stage's labels (default: --label-arm's)")
    p.add_argument("--context-oblique-weight", type=float, default=0.0,
                   help="the second stage's --oblique-weight (0: off; the shipped model: 0.75)")
    p.add_argument("--rival-margin", type=float, default=0.0,
                   help="scale a sided drawer query's label by min(1, d / M), d the named drawer's lead over "
                        "its largest rival as a share of its own pixels (0: off, the shipped first stage)")
    p.add_argument("--context-rival-margin", type=float, default=0.0,
                   help="the second stage's --rival-margin (0: off)")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--jobs", type=int, default=2, help="rendering processes when --data is empty")
    p.add_argument("--arch", default=RetrieverConfig.arch)
    p.add_argument("--image-px", type=int, default=RetrieverConfig.image_px)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    if args.threads:
        torch.set_num_threads(args.threads)
    steps = args.context_steps or (1 if args.context_from else 0)
    data = Path(args.data)
    if not any(data.glob("*.npz")):  # one command reproduces the weights: render first
        from nav import retriever_data

        log.info("no scenes in %s: rendering them first", args.data)
        retriever_data.main(["--out", args.data, "--jobs", str(args.jobs)])
    elif steps and not any(data.glob(f"*{DENSE_SUFFIX}.npz")):
        log.warning("%s has no dense tours (*%s.npz): the second stage trains without them; "
                    "`ovmm data retriever --out %s` adds them (the shipped model had them)",
                    args.data, DENSE_SUFFIX, args.data)
    first_out = Path(args.out) / "first_stage" if steps and not args.context_from else Path(args.out)
    if not args.context_from:
        card = train(args.data, first_out, epochs=args.epochs, steps_per_epoch=args.steps_per_epoch,
                     n_scenes=args.scenes_per_step, n_views=args.views_per_scene, lr=args.lr, seed=args.seed,
                     oblique_weight=args.oblique_weight, mirror_p=args.mirror_p,
                     map_weight=args.map_weight, label_arm=args.label_arm,
                     rival_margin=args.rival_margin, command=_command(argv),
                     config=RetrieverConfig(arch=args.arch, image_px=args.image_px))
        log.info("wrote %s (probe top-1 %.3f)", first_out / "learned.pt", card["probe_top1_train_scenes"])
        if not steps:
            return 0
    card = train_context(args.context_from or first_out / "learned.pt", args.data, args.out,
                         epochs=args.context_epochs, lr=args.context_lr, seed=args.seed,
                         n_views=args.context_views_per_scene,
                         mirror_p=args.context_mirror_p, context_steps=steps,
                         own_weight=args.context_own_weight, oblique_weight=args.context_oblique_weight,
                         label_arm=args.context_label_arm or args.label_arm,
                         rival_margin=args.context_rival_margin, members=args.context_members,
                         score_weight=args.context_score_weight,
                         answer_neighbours=args.context_answer_neighbours,
                         own_shortlist=args.context_own_shortlist, command=_command(argv))
    log.info("wrote %s (probe top-1 %.3f)", Path(args.out) / "learned.pt", card["probe_top1_train_scenes"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
