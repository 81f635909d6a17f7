"""Retrieval navigator: rank a view memory's views against an instruction and return the best pose.

Backends are registered by name (:data:`RETRIEVERS`, :func:`register_retriever`,
:func:`make_retriever`):

``learned`` (:mod:`nav.learned`, the default) reads only the views' pixels and the instruction.

``semantic`` is **ground-truth-perception retrieval**, in the spirit of
habitat's and HomeRobot's ground-truth-semantics modes: it reads the simulator's segmentation (and
depth) instead of running a detector, so its accuracy is an upper bound for a perception stack,
not a measurement of one. Each view is described from its segmentation (which fixtures and
objects are visible, their pixel share, where in the image: left / middle / right, and whether a
drawer or door is open, judged from depth by how far its pixels stand out of its counter front on
the kitchen map). The instruction is embedded with the shipped all-MiniLM-L6-v2 encoder and
matched (cosine) against those descriptions and against the names of each fixture kind, which
gives a distribution over the target kind; the score of a view is

* a structured term: for the likely target kinds, how well the view shows the referred-to
  instance (pixel share, saturating, plus centring). A closing instruction refers to the open
  instances of the kind; "left" / "middle" / "right" picks that instance in the kitchen's
  left-to-right order along its counter and rewards views in which it is also the leftmost /
  middle / rightmost of the visible candidates and that show the other candidates too; a
  landmark phrase ("next to the pot") rewards views that show the landmark as well;
* plus a small weight times the text similarity of instruction and view description.

``clip`` ranks views by the cosine between open_clip image embeddings of the RGB frames and the
text embedding of the instruction. It only runs with the user's own CLIP checkpoint file
(``weights_path``); no weights are ever downloaded.

Every result also carries the parsed instruction: the manipulation part handed to the placer is
the instruction without its grounding phrase ("at the stove next to the pot, turn on the front
left burner" -> "turn on the front left burner").
"""

from __future__ import annotations

import math
import re
import weakref
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np

from nav.memory import ViewMemory
from nav.settings import NAVIGATOR_SETTINGS, SIDE_RULES, MemoryNavigatorSettings
from ovmm.safe_load import refuse_unpickling
from ovmm.text import shared_encoder
from ovmm.world.camera import MIN_VISIBLE_PIXEL_SHARE
from ovmm.world.geometry import BasePose

SIDES = ("left", "middle", "right")
#: Share of its score a view keeps when it fails the sided instruction's rule (``side_rule``):
#: it still shows the named instance, so it stays above views that do not.
_OFF_SIDE_SCALE = 0.4
DEFAULT_TOP_K = 5


def oblique_scale(facing_cos: np.ndarray, oblique_weight: float, back_weight: float) -> np.ndarray:
    """Scale of a view by how squarely it faces a fixture's front (``SemanticRetriever``'s rule).

    ``facing_cos`` is cos(view heading - heading that faces the fixture): a front view (> 0)
    keeps ``1 - oblique_weight * (1 - cos)``, at least ``back_weight``; a view from behind keeps
    ``back_weight``.
    """
    front = np.maximum(1.0 - oblique_weight * (1.0 - facing_cos), back_weight)
    return np.where(facing_cos > 0.0, front, back_weight)

#: Image rows (top to bottom) and columns (left to right), as shares of the frame, whose depth
#: gives the point a view looks at (:func:`look_at_facing_headings`): the lower middle, where a
#: counter front, an open drawer or a door sits when the view shows it.
LOOK_AT_ROWS = (0.35, 0.75)
LOOK_AT_COLS = (0.4, 0.6)
#: Half-width, in map cells, of the window the surface normal is averaged over.
NORMAL_WINDOW_CELLS = 3


def look_at_facing_headings(memory: ViewMemory, occupancy) -> np.ndarray:
    """(N,) heading (rad, world) that squarely faces the surface each view looks at; NaN if unknown.

    Reads only depth, the camera poses and the static occupancy map (the map the planner plans
    on): the point a view looks at is the median of its lower-middle pixels back-projected
    (:data:`LOOK_AT_ROWS`, :data:`LOOK_AT_COLS`, depth 0.1-4 m); the surface normal there is
    the gradient of the map's signed distance, averaged over a few cells, and the facing heading
    points against it. An open door's leaf is not on the static map, so a view of the leaf gets
    the heading that faces its cabinet, as the semantic backend's rule does from ground truth.
    """
    n, h, w = memory.depth_m.shape
    window = np.zeros((h, w), dtype=bool)
    window[int(LOOK_AT_ROWS[0] * h):int(LOOK_AT_ROWS[1] * h):4,
           int(LOOK_AT_COLS[0] * w):int(LOOK_AT_COLS[1] * w):4] = True
    gy, gx = np.gradient(occupancy.signed_distance_m)  # rows are y, columns x
    rows, cols = gx.shape
    r = NORMAL_WINDOW_CELLS
    out = np.full(n, np.nan)
    for i in range(n):
        mask = window & (memory.depth_m[i] > 0.1) & (memory.depth_m[i] < 4.0)
        if mask.sum() < 5:
            continue
        row, col = occupancy.world_to_cell(np.median(_world_xy(memory, i, mask), axis=0)[None])[0]
        if not (0 <= row < rows and 0 <= col < cols):
            continue
        win = (slice(max(row - r, 0), row + r + 1), slice(max(col - r, 0), col + r + 1))
        nx, ny = gx[win].mean(), gy[win].mean()
        if nx * nx + ny * ny > 1e-18:
            out[i] = math.atan2(-ny, -nx)
    return out


# -- instruction parsing ------------------------------------------------------------------------
_GROUNDING_RE = re.compile(
    r"^\s*((?:at|by|near|next to|beside|in front of|go to|over by)\b[^,]*),\s*(.+?)\s*$", re.I)
_LANDMARK_RE = re.compile(r"\b(?:next to|beside|near|by)\s+(?:the|a|an)\s+([a-z]+)", re.I)
# "front left burner" names a burner, not a side of the image.
_BURNER_RE = re.compile(r"\b(?:front|back|rear)[\s-]+(?:left|right)\b", re.I)
_SIDE_RE = re.compile(r"\b(leftmost|left|middle|centre|center|rightmost|right)\b", re.I)
_SIDE_WORDS = {"leftmost": "left", "left": "left", "middle": "middle", "centre": "middle",
               "center": "middle", "rightmost": "right", "right": "right"}
_CLOSING_RE = re.compile(r"\b(?:close[sd]?|closing|shut|slide\b.*\bin|back in)\b", re.I)


@dataclass(frozen=True)
class ParsedInstruction:
    """What the navigator reads out of an instruction.

    Attributes:
        text: The instruction as given.
        task_instruction: The manipulation part handed to the placer (grounding phrase removed).
        grounding: The grounding phrase ("" when there is none).
        target_text: The instruction without its landmark phrase (what names the target).
        side: "left", "middle" or "right" when the instruction picks one of several instances.
        landmark: The landmark noun of a "next to the X" phrase, or None.
        closing: Whether the instruction asks to close something (it then refers to an open one).
    """

    text: str
    task_instruction: str
    grounding: str
    target_text: str
    side: str | None
    landmark: str | None
    closing: bool


def parse_instruction(text: str) -> ParsedInstruction:
    """Split an instruction into grounding and manipulation parts and read its spatial cues."""
    m = _GROUNDING_RE.match(text)
    grounding, task_instruction = (m.group(1).strip(), m.group(2)) if m else ("", text.strip())
    lm = _LANDMARK_RE.search(text)
    target_text = (text[:lm.start()] + text[lm.end():]) if lm else text
    target_text = re.sub(r"\s+,", ",", re.sub(r"\s{2,}", " ", target_text)).strip()
    side = _SIDE_RE.search(_BURNER_RE.sub(" ", text))
    return ParsedInstruction(text=text, task_instruction=task_instruction, grounding=grounding,
                             target_text=target_text,
                             side=_SIDE_WORDS[side.group(1).lower()] if side else None,
                             landmark=lm.group(1).lower() if lm else None,
                             closing=bool(_CLOSING_RE.search(task_instruction)))


# -- results and registry -----------------------------------------------------------------------
@dataclass(frozen=True)
class RetrievalResult:
    """The chosen view and the ranking it came from.

    Attributes:
        view_index: Index of the best view in the memory.
        pose: Its base pose: the navigation query pose.
        score: Its score (backend-specific scale; higher is better).
        ranking: The top-k ``(view_index, score)`` pairs, best first.
        instruction: The task instruction handed to the placer (grounding phrase stripped).
        parsed: The full parse of the instruction.
        backend: Name of the retriever that produced it.
    """

    view_index: int
    pose: BasePose
    score: float
    ranking: tuple[tuple[int, float], ...]
    instruction: str
    parsed: ParsedInstruction
    backend: str


class Retriever(ABC):
    """Base class: scores every view of a memory for an instruction.

    A backend reads its own fields of a scenario's ``navigator`` section (:meth:`from_navigator`),
    so a new one is one class and its registration.
    """

    name: ClassVar[str]

    @classmethod
    def from_navigator(cls, navigator) -> Retriever:
        """Build this backend from a scenario's ``navigator`` section (its own fields only)."""
        return cls()

    def prepare_memory(self, memory: ViewMemory) -> bool:
        """Index a memory before its first query; True when that added ``memory.embeddings``.

        The caller then saves them with the memory (:meth:`ViewMemory.save_embeddings`).
        """
        return False

    def retrieve(self, memory: ViewMemory, instruction: str,
                 top_k: int = DEFAULT_TOP_K) -> RetrievalResult:
        """Rank the memory's views for ``instruction`` and return the best one."""
        if len(memory) == 0:
            raise ValueError("cannot retrieve from an empty view memory")
        parsed = parse_instruction(instruction)
        scores = np.asarray(self.score_views(memory, parsed), dtype=np.float64)
        order = np.argsort(-scores, kind="stable")[:max(1, top_k)]
        best = int(order[0])
        return RetrievalResult(view_index=best, pose=memory.pose(best), score=float(scores[best]),
                               ranking=tuple((int(i), float(scores[i])) for i in order),
                               instruction=parsed.task_instruction, parsed=parsed,
                               backend=self.name)

    @abstractmethod
    def score_views(self, memory: ViewMemory, parsed: ParsedInstruction) -> np.ndarray:
        """One score per view (higher is better)."""


RETRIEVERS: dict[str, type[Retriever]] = {}


def register_retriever(name: str, settings: type[MemoryNavigatorSettings] | None = None):
    """Class decorator adding a retriever backend to :data:`RETRIEVERS` under ``name``.

    ``settings`` (a :class:`~nav.settings.MemoryNavigatorSettings` subclass) is what a
    scenario's ``navigator: {type: name, ...}`` loads and what :meth:`Retriever.from_navigator`
    gets; without one the backend has the memory's fields only.
    """

    def wrap(cls):
        if name in RETRIEVERS:
            raise ValueError(f"retriever {name!r} registered twice")
        NAVIGATOR_SETTINGS.register_component(name, cls, settings, base=MemoryNavigatorSettings)
        cls.name = name
        RETRIEVERS[name] = cls
        return cls

    return wrap


def retriever_class(name: str) -> type[Retriever]:
    """A registered retriever class; an unknown name lists the valid ones."""
    if name not in RETRIEVERS:
        raise ValueError(f"unknown retriever {name!r}; valid retrievers: {sorted(RETRIEVERS)}")
    return RETRIEVERS[name]


def make_retriever(name: str = "semantic", **cfg) -> Retriever:
    """Build a registered retriever from its settings; an unknown name lists the valid ones."""
    return retriever_class(name)(**cfg)


# -- semantic (ground-truth segmentation) backend -----------------------------------------------
#: Names each fixture kind goes by; the target kind is read from MiniLM similarity to these.
KIND_NAMES: dict[str, tuple[str, ...]] = {
    "drawer": ("a drawer",),
    "door": ("a cabinet door", "a cupboard"),
    "microwave": ("a microwave oven",),
    "stove": ("a stove", "a burner"),
    "sink": ("a sink", "a faucet", "a water tap", "running water"),
    "pot": ("a pot",), "kettle": ("a kettle",), "mug": ("a mug",),
}
#: A drawer or door is open when the 90th percentile of its pixels stands this far out of its front.
OPEN_OUT_M = 0.15
_OPENABLE = ("drawer", "door")


@dataclass(frozen=True)
class _SemanticIndex:
    kinds: tuple[str, ...]  # per fixture index
    share: np.ndarray  # (N, F) pixel share
    centroid_u: np.ndarray  # (N, F) mean column / width, in [0, 1]
    is_open: np.ndarray  # (F,) bool
    along_m: np.ndarray  # (F,) position along its counter, to the right of a viewer facing it
    facing_cos: np.ndarray  # (N, F) cos(view heading - heading facing the fixture); > 0: its front
    descriptions: tuple[str, ...]
    description_emb: np.ndarray  # (N, D)


@register_retriever("semantic")
class SemanticRetriever(Retriever):
    """Ground-truth-segmentation view descriptions matched with MiniLM plus a structured score.

    Args:
        device: Torch device of the text encoder.
        text_weight: Weight of the instruction-description cosine in the score.
        share_saturation: Pixel share at which a view counts as showing an instance fully.
        centre_weight: Bonus for an instance at the image centre (0 at the image edge).
        landmark_weight: Weight of the landmark's visibility.
        coverage_weight: Weight, for a left / middle / right instruction under the ``rank`` rule,
            of the share of the candidate instances the view also shows.
        kind_temperature: Softmax temperature over the instruction's similarity to kind names.
        back_weight: Scale of an instance's visibility in a view that sees it from behind its
            front (the view's heading more than 90 deg from the heading that faces the fixture:
            across an island, say), where the robot would arrive at its back.
        oblique_weight: For a view of the front, the scale is ``1 - oblique_weight * (1 - cos a)``
            (``a``: that angle), at least ``back_weight``: the placer starts from the view's pose,
            and from the side it sees little of the fixture's front. 0: every front view alike.
        side_rule: For an instruction naming one of several instances by side, ``largest``: a
            view scores in full only where the named instance covers more of the image than each
            other candidate; ``rank``: where it holds its place among the candidates the view
            shows (plus ``coverage_weight`` times the share of candidates in view).
        encoder: A loaded :class:`~ovmm.text.TextEncoder` to use (the process-wide one otherwise).
    """

    @classmethod
    def from_navigator(cls, navigator) -> SemanticRetriever:
        """``navigator.oblique_weight`` and ``navigator.side_rule``."""
        return cls(oblique_weight=navigator.oblique_weight, side_rule=navigator.side_rule)

    def __init__(self, device: str = "cpu", text_weight: float = 0.3,
                 share_saturation: float = 0.06, centre_weight: float = 0.5,
                 landmark_weight: float = 0.5, coverage_weight: float = 0.15,
                 kind_temperature: float = 0.03, back_weight: float = 0.25, oblique_weight: float = 0.75,
                 side_rule: str = "largest", encoder=None):
        if side_rule not in SIDE_RULES:
            raise ValueError(f"side_rule {side_rule!r}: expected one of {SIDE_RULES}")
        self.encoder = encoder if encoder is not None else shared_encoder(device)
        self.text_weight = text_weight
        self.share_saturation = share_saturation
        self.centre_weight = centre_weight
        self.landmark_weight = landmark_weight
        self.coverage_weight = coverage_weight
        self.kind_temperature = kind_temperature
        self.back_weight = back_weight
        self.oblique_weight = oblique_weight
        self.side_rule = side_rule
        self._indexes: weakref.WeakKeyDictionary[ViewMemory, _SemanticIndex] = \
            weakref.WeakKeyDictionary()

    # -- index ----------------------------------------------------------------------------------
    def index(self, memory: ViewMemory) -> _SemanticIndex:
        """Per-view visibility table and descriptions of a memory (computed once, then cached)."""
        if memory not in self._indexes:
            self._indexes[memory] = self._build_index(memory)
        return self._indexes[memory]

    def _build_index(self, memory: ViewMemory) -> _SemanticIndex:
        from ovmm.world.kitchen import build_kitchen

        kitchen = build_kitchen(memory.layout_id, memory.style_id)
        specs = [kitchen.fixture(n) for n in memory.fixture_names]
        kinds = tuple(f.name if f.type == "object" else f.type for f in specs)
        n, h, w = memory.segmentation.shape
        n_fix = len(kinds)
        seg = memory.segmentation.reshape(n, -1).astype(np.int64) + 1
        cols = np.tile(np.arange(w, dtype=np.float64), h)
        share = np.zeros((n, n_fix))
        centroid_u = np.full((n, n_fix), 0.5)
        for i in range(n):
            counts = np.bincount(seg[i], minlength=n_fix + 1)[1:]
            col_sum = np.bincount(seg[i], weights=cols, minlength=n_fix + 1)[1:]
            share[i] = counts / (h * w)
            seen = counts > 0
            centroid_u[i, seen] = (col_sum[seen] / counts[seen] + 0.5) / w
        is_open = np.array([k in _OPENABLE and self._stands_out(memory, share, j, specs[j])
                            for j, k in enumerate(kinds)], dtype=bool)
        along = np.array([_along_counter_m(f) for f in specs])
        facing = np.array([f.facing_heading_rad for f in specs])
        facing_cos = np.cos(memory.poses[:, 2:3] - facing[None])
        descriptions = tuple(_describe(kinds, share[i], centroid_u[i], is_open) for i in range(n))
        return _SemanticIndex(kinds=kinds, share=share, centroid_u=centroid_u, is_open=is_open,
                              along_m=along, facing_cos=facing_cos, descriptions=descriptions,
                              description_emb=self.encoder.encode(list(descriptions)))

    @staticmethod
    def _stands_out(memory: ViewMemory, share: np.ndarray, j: int, spec) -> bool:
        """Whether fixture ``j`` sticks out of its counter front (an open drawer or door).

        Uses the median over the views that see it, so one grazing view does not decide.
        """
        views = np.flatnonzero(share[:, j] >= MIN_VISIBLE_PIXEL_SHARE)
        if len(views) == 0:
            return False
        inward = np.array([math.cos(spec.facing_heading_rad), math.sin(spec.facing_heading_rad)])
        front = np.array(spec.front_xy_m)
        outs = []
        for i in views:
            xy = _world_xy(memory, i, memory.segmentation[i] == j)
            outs.append(np.percentile(-(xy - front) @ inward, 90))
        return bool(np.median(outs) > OPEN_OUT_M)

    # -- scoring --------------------------------------------------------------------------------
    def kind_probabilities(self, kinds: tuple[str, ...], text: str) -> dict[str, float]:
        """Distribution over the kitchen's fixture kinds of what ``text`` names."""
        names = sorted(set(kinds))
        protos = [KIND_NAMES.get(k, (f"a {k}",)) for k in names]
        flat = [p for ps in protos for p in ps]
        sims = self.encoder.encode([text]) @ self.encoder.encode(flat).T
        per_kind, s = [], 0
        for ps in protos:
            per_kind.append(float(sims[0, s:s + len(ps)].max()))
            s += len(ps)
        logits = np.array(per_kind) / self.kind_temperature
        p = np.exp(logits - logits.max())
        return dict(zip(names, p / p.sum(), strict=True))

    def score_views(self, memory: ViewMemory, parsed: ParsedInstruction) -> np.ndarray:
        """Structured score plus ``text_weight`` times the instruction-description cosine."""
        idx = self.index(memory)
        kinds = np.array(idx.kinds)
        structured = np.zeros(len(memory))
        for kind, p in self.kind_probabilities(idx.kinds, parsed.target_text).items():
            if p < 0.02:
                continue
            instances = np.flatnonzero(kinds == kind)
            if parsed.closing and idx.is_open[instances].any():
                instances = instances[idx.is_open[instances]]
            structured += p * self._instance_score(idx, instances, parsed.side)
        if parsed.landmark is not None:
            lm_p = self.kind_probabilities(idx.kinds, parsed.landmark)
            lm_kind = max(lm_p, key=lm_p.get)
            lm_share = idx.share[:, kinds == lm_kind].max(axis=1)
            structured += self.landmark_weight * np.minimum(lm_share / self.share_saturation, 1.0)
        text_sim = idx.description_emb @ self.encoder.encode([parsed.text])[0]
        return structured + self.text_weight * text_sim

    def _visibility(self, idx: _SemanticIndex, j: int) -> np.ndarray:
        share = idx.share[:, j]
        centring = 1.0 - 2.0 * np.abs(idx.centroid_u[:, j] - 0.5)
        vis = np.minimum(share / self.share_saturation, 1.0) + self.centre_weight * centring
        vis = vis * oblique_scale(idx.facing_cos[:, j], self.oblique_weight, self.back_weight)
        return np.where(share >= MIN_VISIBLE_PIXEL_SHARE, vis, 0.0)

    def _instance_score(self, idx: _SemanticIndex, instances: np.ndarray,
                        side: str | None) -> np.ndarray:
        if len(instances) == 0:
            return np.zeros(len(idx.share))
        if side is None or len(instances) == 1:
            return np.max([self._visibility(idx, j) for j in instances], axis=0)
        ordered = instances[np.argsort(idx.along_m[instances], kind="stable")]
        pick = {"left": 0, "middle": len(ordered) // 2, "right": len(ordered) - 1}[side]
        target = ordered[pick]
        if self.side_rule == "largest":
            share = idx.share[:, ordered]
            largest = share[:, pick] >= share.max(axis=1)
            return self._visibility(idx, target) * np.where(largest, 1.0, _OFF_SIDE_SCALE)
        visible = idx.share[:, ordered] >= MIN_VISIBLE_PIXEL_SHARE  # (N, n) in left-right order
        u = np.where(visible, idx.centroid_u[:, ordered], np.nan)
        # The named instance should hold the same place among the candidates the view shows.
        with np.errstate(invalid="ignore"):
            rank = np.sum(u < u[:, [pick]], axis=1)
        n_vis = visible.sum(axis=1)
        if side == "left":
            consistent = rank == 0
        elif side == "right":
            consistent = rank == n_vis - 1
        else:
            consistent = (rank > 0) & (rank < n_vis - 1)
        coverage = n_vis / len(ordered)
        return self._visibility(idx, target) * np.where(consistent, 1.0, _OFF_SIDE_SCALE) + \
            self.coverage_weight * coverage * visible[:, pick]


def _along_counter_m(spec) -> float:
    """Position of a fixture along its counter, to the right of a person facing it."""
    right = spec.facing_heading_rad - math.pi / 2
    return spec.front_xy_m[0] * math.cos(right) + spec.front_xy_m[1] * math.sin(right)


def _world_xy(memory: ViewMemory, i: int, mask: np.ndarray) -> np.ndarray:
    """World xy of the masked pixels of view ``i`` (back-projected with its depth)."""
    vs, us = np.nonzero(mask & np.isfinite(memory.depth_m[i]))
    z = memory.depth_m[i][vs, us].astype(np.float64)
    K = memory.K
    pts = np.stack([(us + 0.5 - K[0, 2]) / K[0, 0] * z, -(vs + 0.5 - K[1, 2]) / K[1, 1] * z, -z,
                    np.ones_like(z)])
    return (memory.T_world_camera[i] @ pts)[:2].T


def _where_word(u: float) -> str:
    return "on the left" if u < 1 / 3 else ("on the right" if u > 2 / 3 else "in the middle")


def _describe(kinds: tuple[str, ...], share: np.ndarray, centroid_u: np.ndarray,
              is_open: np.ndarray) -> str:
    """A sentence listing what a view shows, largest first (e.g. "an open drawer on the left")."""
    seen = [j for j in np.argsort(-share, kind="stable") if share[j] >= MIN_VISIBLE_PIXEL_SHARE]
    if not seen:
        return "a view of the kitchen floor and walls"
    parts = []
    for j in seen:
        state = ("open " if is_open[j] else "closed ") if kinds[j] in _OPENABLE else ""
        noun = f"{state}{kinds[j]}"
        parts.append(f"{'an' if noun[0] in 'aeiou' else 'a'} {noun} {_where_word(float(centroid_u[j]))}")
    return "a kitchen view with " + ", ".join(parts)


# -- CLIP backend -------------------------------------------------------------------------------
@register_retriever("clip")
class ClipRetriever(Retriever):
    """open_clip image-text cosine between the views' RGB and the instruction.

    Args:
        weights_path: The user's open_clip checkpoint file for ``model_name`` (required; nothing
            is downloaded).
        model_name: open_clip architecture name (a built-in or an added model config).
        device: Torch device.
        batch_size: Views embedded per forward pass.

    Raises:
        ovmm.safe_load.UnsafeCheckpointError: The weights file holds pickled objects beyond
            tensors and plain data (it is read with ``weights_only=True``, never unpickled).
    """

    @classmethod
    def from_navigator(cls, navigator) -> ClipRetriever:
        """``navigator.clip_weights`` is the user's open_clip file."""
        return cls(weights_path=navigator.clip_weights)

    def __init__(self, weights_path: str | Path | None = None, model_name: str = "ViT-B-16",
                 device: str = "cpu", batch_size: int = 32):
        if weights_path is None:
            raise ValueError("the clip retriever needs CLIP weights: set weights_path to a local "
                             f"open_clip {model_name} checkpoint file (no weights are downloaded)")
        path = Path(weights_path).expanduser()
        if not path.is_file():
            raise FileNotFoundError(f"the clip retriever's weights_path {str(path)!r} is not a file; "
                                    f"point it at a local open_clip {model_name} checkpoint "
                                    "(no weights are downloaded)")
        import open_clip
        import torch

        self._torch = torch
        # A file path (never a tag) as ``pretrained``: open_clip loads it and downloads nothing,
        # without unpickling (the user's file may hold any pickled object).
        with refuse_unpickling(path):
            self.model, _, self.preprocess = open_clip.create_model_and_transforms(
                model_name, pretrained=str(path), device=device, weights_only=True)
        self.model.eval()
        self.tokenizer = open_clip.get_tokenizer(model_name)
        self.device = device
        self.batch_size = batch_size
        self._image_emb: weakref.WeakKeyDictionary[ViewMemory, np.ndarray] = \
            weakref.WeakKeyDictionary()

    def image_embeddings(self, memory: ViewMemory) -> np.ndarray:
        """(N, D) unit image embeddings of the memory's views (computed once, then cached)."""
        if memory not in self._image_emb:
            from PIL import Image

            out = []
            with self._torch.no_grad():
                for s in range(0, len(memory), self.batch_size):
                    batch = self._torch.stack([self.preprocess(Image.fromarray(im))
                                               for im in memory.rgb[s:s + self.batch_size]])
                    emb = self.model.encode_image(batch.to(self.device))
                    out.append(self._torch.nn.functional.normalize(emb, dim=-1).cpu().numpy())
            self._image_emb[memory] = np.concatenate(out)
        return self._image_emb[memory]

    def score_views(self, memory: ViewMemory, parsed: ParsedInstruction) -> np.ndarray:
        """Cosine between each view's image embedding and the instruction's text embedding."""
        images = self.image_embeddings(memory)
        with self._torch.no_grad():
            text = self.model.encode_text(self.tokenizer([parsed.text]).to(self.device))
            text = self._torch.nn.functional.normalize(text, dim=-1).cpu().numpy()[0]
        return images @ text


# Registered last: the learned backend builds on this module's base class.
from nav import learned as _learned  # noqa: E402, F401
