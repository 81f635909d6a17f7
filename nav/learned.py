"""The learned retriever: a dual encoder trained on our own kitchens that reads only pixels and text.

At run time it sees a memory's RGB and depth frames and the instruction, nothing else (no
segmentation, no fixture list, no parsing of the instruction into a target):

* the **image tower** is a torchvision architecture (``mobilenet_v3_small`` by default, randomly
  initialised: no weights can be downloaded) over RGB plus depth at ``image_px`` pixels; its last
  feature map is kept as a grid (a 1x1 projection, then flattened), so where a fixture stands in
  the image (left / middle / right) survives into the embedding;
* the **text tower** is the shipped all-MiniLM-L6-v2 sentence encoder, frozen, with a learned
  two-layer projection; :class:`SentenceEncoder` runs it as sentence-transformers does (mean of
  the last hidden states over real tokens, unit length) without that library's per-call overhead;
* a view's score is the cosine of the two embeddings;
* with ``context_steps`` k > 0 (a second training stage, :func:`nav.train_retriever.train_context`)
  a view's embedding also reads the feature grids of the views up to k heading steps to its left
  and right at the same tour position (:func:`heading_neighbours`), so it sees a wider field:
  which of three drawers is the middle one is a matter of what lies beside it, often outside one
  view;
* an :class:`OwnShortlist` model (the shipped one) ranks, by that score, only the few views whose
  own embedding (the view alone) is closest to the instruction's, so a neighbour cannot answer for
  a view that does not show the target itself.

A memory's image embeddings are computed once per model (:meth:`LearnedRetriever.image_embeddings`)
and kept in ``memory.embeddings`` under the model's id (a hash of its weights file), which the
harness saves beside the memory; a query is then one text encoding and one matrix product.

Training (:mod:`nav.train_retriever`) is contrastive within a kitchen: for every query, a softmax
over that kitchen's views, against the views that answer it (labels from ground truth, at
training time only: :mod:`nav.retriever_data`).
"""

from __future__ import annotations

import hashlib
import weakref
from dataclasses import asdict, dataclass, replace
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from nav.memory import ViewMemory
from nav.retrieval import (
    ParsedInstruction,
    Retriever,
    look_at_facing_headings,
    oblique_scale,
    register_retriever,
)
from nav.retriever_data import MAX_DEPTH_M, resize_views
from ovmm.safe_load import load_weights_only

CHECKPOINT_FORMAT = "ovmm-retriever/1"
#: The shipped weights (``ovmm train retriever`` reproduces them; card beside them).
DEFAULT_WEIGHTS = Path(__file__).resolve().parents[1] / "artifacts" / "retriever" / "learned.pt"
TEXT_DIM = 384  # all-MiniLM-L6-v2 sentence embedding
#: The front-view rule's oblique and back-view weights: the semantic backend's defaults.
FRONT_OBLIQUE_WEIGHT = 0.75
FRONT_BACK_WEIGHT = 0.25


@dataclass(frozen=True)
class RetrieverConfig:
    """Sizes of the dual encoder.

    Attributes:
        arch: torchvision classification architecture whose ``features`` form the image tower.
        image_px: Input side in pixels: views are resized to the stored size
            (:data:`~nav.retriever_data.IMAGE_PX`) and then to this, at training and run time alike.
        use_depth: Whether depth is a fourth input channel.
        grid_channels: Channels of the 1x1 projection of the last feature map, before flattening.
        embed_dim: Width of the shared embedding.
        text_hidden: Hidden width of the text projection.
        context_steps: Heading steps to each side whose views' feature grids a view's embedding
            also reads (:meth:`DualEncoder.embed_grid`); 0: the view alone.
        context_with_own: For a context model, embed a view as the mean of its own unit embedding
            (the view alone) and its context one, so its score is the mean of the two cosines
            (trained with the loss on both, ``train_context``'s ``own_weight``): the view itself
            must show what was asked, and its neighbours say which of several it is.
    """

    arch: str = "mobilenet_v3_small"
    image_px: int = 96
    use_depth: bool = True
    grid_channels: int = 64
    embed_dim: int = 256
    text_hidden: int = 512
    context_steps: int = 0
    context_with_own: bool = False


def _first_conv_to(features: nn.Module, in_channels: int) -> None:
    """Swap the first convolution of ``features`` for one reading ``in_channels`` channels."""
    for parent in features.modules():
        for name, child in parent.named_children():
            if isinstance(child, nn.Conv2d):
                setattr(parent, name, nn.Conv2d(in_channels, child.out_channels, child.kernel_size,
                                                child.stride, child.padding, bias=child.bias is not None))
                return
    raise ValueError("the image tower has no convolution to read the input")


class DualEncoder(nn.Module):
    """Image tower over (B, C, P, P) views and a projection of (B, 384) MiniLM sentence embeddings."""

    def __init__(self, config: RetrieverConfig = RetrieverConfig()):
        super().__init__()
        import torchvision

        self.config = config
        net = torchvision.models.get_model(config.arch, weights=None)
        if not hasattr(net, "features"):
            raise ValueError(f"torchvision model {config.arch!r} has no .features; use a CNN such as "
                             "mobilenet_v3_small, mobilenet_v2, efficientnet_b0")
        self.features = net.features
        _first_conv_to(self.features, 4 if config.use_depth else 3)
        with torch.no_grad():
            probe = torch.zeros(1, self.in_channels, config.image_px, config.image_px)
            c, h, w = self.features(probe).shape[1:]
        self.grid_hw = (h, w)  # cells of the feature grid the embedding is read from
        self.grid = nn.Sequential(nn.Conv2d(c, config.grid_channels, 1), nn.BatchNorm2d(config.grid_channels),
                                  nn.ReLU(inplace=True))
        self.image_proj = nn.Linear(config.grid_channels * h * w, config.embed_dim)
        if config.context_steps:  # zero at first: a context model starts as the model it is trained from
            self.context_proj = nn.Linear(2 * config.context_steps * config.grid_channels * h * w,
                                          config.embed_dim)
            nn.init.zeros_(self.context_proj.weight)
            nn.init.zeros_(self.context_proj.bias)
        self.text_proj = nn.Sequential(nn.Linear(TEXT_DIM, config.text_hidden), nn.GELU(),
                                       nn.Linear(config.text_hidden, config.embed_dim))
        self.log_scale = nn.Parameter(torch.tensor(float(np.log(1 / 0.07))))

    @property
    def in_channels(self) -> int:
        """Input channels: RGB, plus depth when ``use_depth``."""
        return 4 if self.config.use_depth else 3

    def image_grid(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, P, P) normalised views -> (B, grid_channels, h, w) the feature grid the embedding reads."""
        return self.grid(self.features(x))

    def embed_grid(self, grid: torch.Tensor, neighbours: torch.Tensor | None = None) -> torch.Tensor:
        """(B, grid_channels, h, w) feature grid -> (B, embed_dim) embeddings.

        Unit length, except with ``context_with_own``: the mean of :meth:`embed_parts`' two unit
        embeddings. A context model also needs ``neighbours`` (B, 2 k, grid_channels, h, w), k its
        ``context_steps``: the grids of the views in :func:`heading_neighbours`' order (zeros
        where there is none, :func:`neighbour_grids`).
        """
        return self.scored(*self.embed_parts(grid, neighbours))

    def scored(self, own: torch.Tensor, context: torch.Tensor | None) -> torch.Tensor:
        """The embedding the retriever scores with, from :meth:`embed_parts`' two."""
        if context is None:
            return own
        return (own + context) / 2 if self.config.context_with_own else context

    def embed_parts(self, grid: torch.Tensor, neighbours: torch.Tensor | None = None
                    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The view's own unit embedding, and with context its context one (else None)."""
        z = self.image_proj(grid.flatten(1))
        if not self.config.context_steps:
            return F.normalize(z, dim=-1), None
        if neighbours is None:
            raise ValueError("this retriever reads each view's heading neighbours "
                             "(config.context_steps): pass their grids (nav.learned.neighbour_grids)")
        return F.normalize(z, dim=-1), F.normalize(z + self.context_proj(neighbours.flatten(1)), dim=-1)

    def embed_images(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, P, P) normalised views -> (B, embed_dim) unit embeddings (no context)."""
        return self.embed_grid(self.image_grid(x))

    def embed_texts(self, sentence: torch.Tensor) -> torch.Tensor:
        """(B, 384) MiniLM sentence embeddings -> (B, embed_dim) unit embeddings."""
        return F.normalize(self.text_proj(sentence), dim=-1)

    @property
    def embed_width(self) -> int:
        """Width of :meth:`embed_grid`'s and :meth:`embed_texts`' rows."""
        return self.config.embed_dim


#: Parameters of the image tower, which the members of an :class:`EnsembleEncoder` share.
TOWER_PREFIXES = ("features.", "grid.")


class EnsembleEncoder(nn.Module):
    """Several second stages over one image tower: a view's score is the mean of their scores.

    Each member is a :class:`DualEncoder` trained from the same first stage with another seed
    (``ovmm train retriever --context-members``); their frozen towers are the same weights, so a
    view's feature grid is computed once. A view's (and a text's) embedding is the members'
    embeddings side by side, each divided by the square root of their number, so the dot product
    of a view's and a text's is the mean of the members' dot products: a query is still one text
    encoding and one matrix product.

    Raises:
        ValueError: Members of other sizes, or whose image towers differ.
    """

    def __init__(self, members: list[DualEncoder]):
        super().__init__()
        if not members:
            raise ValueError("an ensemble needs at least one member")
        first = members[0]
        tower = {k: v for k, v in first.state_dict().items() if k.startswith(TOWER_PREFIXES)}
        for i, m in enumerate(members[1:], 1):
            if m.config != first.config:
                raise ValueError(f"ensemble member {i} has config {m.config}, member 0 {first.config}")
            theirs = m.state_dict()
            if any(not torch.equal(v, theirs[k]) for k, v in tower.items()):
                raise ValueError(f"ensemble member {i}'s image tower differs from member 0's: "
                                 "train every member from the same first stage")
            m.features, m.grid = first.features, first.grid  # one tower, run once
        self.members = nn.ModuleList(members)
        self.config = first.config
        self.grid_hw = first.grid_hw
        self._norm = float(np.sqrt(len(members)))

    @property
    def features(self) -> nn.Module:
        """The shared image tower's convolutional features."""
        return self.members[0].features

    @property
    def grid(self) -> nn.Module:
        """The shared 1x1 projection of the last feature map."""
        return self.members[0].grid

    @property
    def embed_width(self) -> int:
        """Members times each member's ``embed_dim``."""
        return len(self.members) * self.config.embed_dim

    def image_grid(self, x: torch.Tensor) -> torch.Tensor:
        """The shared tower's feature grid (:meth:`DualEncoder.image_grid`)."""
        return self.members[0].image_grid(x)

    def embed_grid(self, grid: torch.Tensor, neighbours: torch.Tensor | None = None) -> torch.Tensor:
        """(B, embed_width): every member's :meth:`DualEncoder.embed_grid`, side by side, scaled."""
        return torch.cat([m.embed_grid(grid, neighbours) for m in self.members], -1) / self._norm

    def embed_texts(self, sentence: torch.Tensor) -> torch.Tensor:
        """(B, embed_width): every member's :meth:`DualEncoder.embed_texts`, side by side, scaled."""
        return torch.cat([m.embed_texts(sentence) for m in self.members], -1) / self._norm


class OwnShortlist(nn.Module):
    """A context model (or an ensemble of them) that ranks only the views the view alone shortlists.

    A ``context_with_own`` model scores a view with the mean of its own and its context cosine, so
    a view whose neighbour shows the target can outrank one that shows it itself (the cabinet door
    just out of frame, session 23). Here a query first shortlists the ``shortlist`` views of the
    highest own cosine (the view itself must show what was asked) and then ranks them by the mean
    (its neighbours say which of several it is). ``shortlist`` is chosen on held-out layouts of the
    training set (:func:`nav.train_retriever.choose_shortlist`), never on the benchmark's.

    A view's embedding is every member's own and context unit embeddings side by side;
    :meth:`embed_texts` gives the text row whose dot product with it is the inner model's score
    (the members' mean of the two cosines); :meth:`embed_text_pair` gives it with the row that
    gives the members' mean own cosine. A query is one text encoding and two dot products a view.

    Raises:
        ValueError: The inner model is not a ``context_with_own`` context model, or ``shortlist`` < 1.
    """

    def __init__(self, inner: DualEncoder | EnsembleEncoder, shortlist: int):
        super().__init__()
        if not (inner.config.context_steps and inner.config.context_with_own):
            raise ValueError("an own-view shortlist needs a context model with its own view "
                             "(config.context_steps > 0 and context_with_own)")
        if shortlist < 1:
            raise ValueError(f"shortlist must be at least 1 view, got {shortlist}")
        self.inner = inner
        self.shortlist = int(shortlist)
        self.config = inner.config
        self.grid_hw = inner.grid_hw

    @property
    def members(self) -> list[DualEncoder]:
        """The inner model's members (itself when it is one model)."""
        return list(self.inner.members) if isinstance(self.inner, EnsembleEncoder) else [self.inner]

    @property
    def features(self) -> nn.Module:
        """The image tower's convolutional features."""
        return self.inner.features

    @property
    def grid(self) -> nn.Module:
        """The image tower's 1x1 projection of the last feature map."""
        return self.inner.grid

    @property
    def embed_width(self) -> int:
        """Members times twice each member's ``embed_dim`` (own and context)."""
        return 2 * len(self.members) * self.config.embed_dim

    def image_grid(self, x: torch.Tensor) -> torch.Tensor:
        """The image tower's feature grid (:meth:`DualEncoder.image_grid`)."""
        return self.inner.image_grid(x)

    def embed_grid(self, grid: torch.Tensor, neighbours: torch.Tensor | None = None) -> torch.Tensor:
        """(B, embed_width): every member's own and context unit embeddings, side by side."""
        return torch.cat([torch.cat(m.embed_parts(grid, neighbours), -1) for m in self.members], -1)

    def embed_text_pair(self, sentence: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, embed_width) rows of (B, 384) sentences: :meth:`embed_texts`'s, and the own cosine's.

        The second scores the members' mean own cosine (the shortlist's). Each member's text
        projection runs once for both.
        """
        e = [m.embed_texts(sentence) / len(self.members) for m in self.members]
        zero = torch.zeros_like(e[0])
        mean = torch.cat([torch.cat([x / 2, x / 2], -1) for x in e], -1)
        own = torch.cat([torch.cat([x, zero], -1) for x in e], -1)
        return mean, own

    def embed_texts(self, sentence: torch.Tensor) -> torch.Tensor:
        """(B, embed_width) rows that score the members' mean of the own and context cosines."""
        return self.embed_text_pair(sentence)[0]


def own_shortlist_mask(own: np.ndarray, shortlist: int) -> np.ndarray:
    """Along the last axis, the views among the ``shortlist`` of the highest ``own`` cosine (ties all kept).

    The one rule :class:`OwnShortlist` ranks by at run time and
    :func:`nav.train_retriever.choose_shortlist` measures on held-out folds.
    """
    n = own.shape[-1]
    if shortlist >= n:
        return np.ones(own.shape, bool)
    kth = np.partition(own, n - shortlist, axis=-1)[..., n - shortlist, None]
    return own >= kth


def with_context(base: DualEncoder, steps: int, with_own: bool = False) -> DualEncoder:
    """A context model (``context_steps = steps``, ``context_with_own = with_own``) with ``base``'s weights.

    Its context projection is zero, so it embeds every view as ``base`` does until it is trained.
    """
    model = DualEncoder(replace(base.config, context_steps=steps, context_with_own=with_own))
    missing, unexpected = model.load_state_dict(base.state_dict(), strict=False)
    if unexpected or not all(k.startswith("context_proj.") for k in missing):
        raise ValueError(f"not a first-stage retriever: unexpected {unexpected}, missing {missing}")
    return model


def heading_neighbours(poses: np.ndarray, n_headings: int, steps: int = 1) -> np.ndarray:
    """(N, 2 steps) indices of each view's neighbours at its tour position, -1 where there is none.

    Columns ``2 j`` and ``2 j + 1`` are the views ``j + 1`` heading steps (``2 pi / n_headings``)
    counter-clockwise of it (what lies to its left) and clockwise (to its right). Views are at
    the same position when their base positions agree to the millimetre. A left-right mirror
    swaps each pair (:func:`mirror_neighbours`).
    """
    poses = np.asarray(poses, dtype=np.float64)
    step = 2 * np.pi / n_headings
    cell = np.round(poses[:, :2] * 1000).astype(np.int64)
    k = np.round(poses[:, 2] / step).astype(np.int64) % n_headings
    keys = [(int(a), int(b), int(c)) for a, b, c in zip(cell[:, 0], cell[:, 1], k, strict=True)]
    index = {key: i for i, key in enumerate(keys)}
    out = np.full((len(poses), 2 * steps), -1, dtype=np.int64)
    for i, (a, b, c) in enumerate(keys):
        for j in range(steps):
            out[i, 2 * j] = index.get((a, b, (c + j + 1) % n_headings), -1)
            out[i, 2 * j + 1] = index.get((a, b, (c - j - 1) % n_headings), -1)
    return out


def mirror_neighbours(neighbours: np.ndarray) -> np.ndarray:
    """:func:`heading_neighbours` of the views mirrored left-right: each left / right pair swapped."""
    n = np.asarray(neighbours)
    return n.reshape(len(n), -1, 2)[:, :, ::-1].reshape(n.shape).copy()


def neighbour_grids(grids: torch.Tensor, neighbours: np.ndarray) -> torch.Tensor:
    """(N, C, h, w) grids of a memory's views and (M, K) neighbour indices -> (M, K, C, h, w), zeros at -1."""
    idx = torch.from_numpy(np.ascontiguousarray(neighbours))
    out = grids[idx.clamp(min=0)]
    return out * (idx >= 0)[:, :, None, None, None].to(out.dtype)


class SentenceEncoder:
    """all-MiniLM-L6-v2 sentence embeddings, as ``ovmm.text.TextEncoder`` gives them, in less time.

    The transformer runs through :class:`moflo.text._FastBert` in float32 on every CPU (the
    embedding must not depend on whether the CPU has bf16); the pooling is sentence-transformers'
    for this model: the mean of the last hidden states over real tokens, then unit length. The
    result matches ``TextEncoder`` to float rounding; one instruction takes about two thirds of its
    time (``benchmarks/nav.py --retrieval-only``). Strings are cached.

    Args:
        device: Torch device.
        max_tokens: Tokens kept per text (the model's own limit).
    """

    def __init__(self, device: str = "cpu", max_tokens: int = 256):
        from moflo.text import MiniLMTokenEncoder

        self._tokens = MiniLMTokenEncoder(max_tokens, device, matmul_dtype=torch.float32)
        self._cache: dict[str, np.ndarray] = {}

    @torch.inference_mode()
    def encode_uncached(self, texts: list[str] | tuple[str, ...]) -> np.ndarray:
        """(len(texts), 384) float32 unit rows, without reading or filling the cache."""
        if not texts:
            return np.zeros((0, TEXT_DIM), np.float32)
        tokens, mask = self._tokens.hidden_states(list(texts))  # unpadded: (B, longest, 384)
        m = mask[..., None].float()
        mean = (tokens * m).sum(1) / m.sum(1).clamp(min=1.0)
        return F.normalize(mean, dim=-1).cpu().numpy().astype(np.float32)

    def encode(self, texts: list[str] | tuple[str, ...]) -> np.ndarray:
        """Embed sentences: (len(texts), 384) float32 unit rows (each text encoded alone, cached)."""
        for t in texts:
            if t not in self._cache:
                # Alone, not in a padded batch: a text's vector is then the same in every call.
                self._cache[t] = self.encode_uncached([t])[0]
        if not texts:
            return np.zeros((0, TEXT_DIM), np.float32)
        return np.stack([self._cache[t] for t in texts])


@lru_cache(maxsize=2)
def shared_sentence_encoder(device: str = "cpu") -> SentenceEncoder:
    """One :class:`SentenceEncoder` per device for the process (loading takes seconds)."""
    return SentenceEncoder(device)


def to_model_size(rgb: np.ndarray, depth_m: np.ndarray, px: int) -> tuple[np.ndarray, np.ndarray]:
    """Stored-size views (:func:`~nav.retriever_data.resize_views`) at the model's ``px``; depth float32."""
    depth = np.asarray(depth_m, dtype=np.float32)
    if rgb.shape[1] == px:
        return rgb, depth
    import cv2

    return (np.stack([cv2.resize(im, (px, px), interpolation=cv2.INTER_AREA) for im in rgb]),
            np.stack([cv2.resize(d, (px, px), interpolation=cv2.INTER_NEAREST) for d in depth]))


def views_to_tensor(rgb: np.ndarray, depth_m: np.ndarray, use_depth: bool = True) -> torch.Tensor:
    """(N, P, P, 3) uint8 and (N, P, P) metres at the model's size -> (N, C, P, P) normalised float32."""
    x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(0, 3, 1, 2).float()
    x = x.div_(255.0).sub_(0.5).div_(0.25)
    if not use_depth:
        return x
    d = torch.from_numpy(np.asarray(depth_m, dtype=np.float32))[:, None].div(MAX_DEPTH_M).sub_(0.5).div_(0.25)
    return torch.cat([x, d], 1)


def save_retriever(model: DualEncoder | EnsembleEncoder | OwnShortlist, path: str | Path,
                   extra: dict | None = None) -> None:
    """Write the model's weights with its config (loadable with ``weights_only=True``).

    An ensemble stores its first member whole and of the others only what is not the shared tower
    (``member_heads``); an :class:`OwnShortlist` stores its inner model so and its size
    (``own_shortlist``).
    """
    blob = {"format": CHECKPOINT_FORMAT, **(extra or {})}
    if isinstance(model, OwnShortlist):
        blob["own_shortlist"] = model.shortlist
        model = model.inner
    members = list(model.members) if isinstance(model, EnsembleEncoder) else [model]
    blob.update(config=asdict(members[0].config), state_dict=members[0].state_dict())
    if isinstance(model, EnsembleEncoder):
        blob["member_heads"] = [{k: v for k, v in m.state_dict().items() if not k.startswith(TOWER_PREFIXES)}
                                for m in members[1:]]
    torch.save(blob, path)


def load_retriever(path: str | Path) -> tuple[DualEncoder | EnsembleEncoder | OwnShortlist, str]:
    """The model in a weights file and its id (first 16 hex digits of the file's sha256).

    A file with ``member_heads`` (:func:`save_retriever` of an :class:`EnsembleEncoder`) gives the
    ensemble; one with ``own_shortlist``, that model inside an :class:`OwnShortlist`.

    Raises:
        FileNotFoundError: No such file (says how to make one).
        ValueError: Not a retriever checkpoint of this format.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"retriever weights {str(path)!r} not found; train them with "
                                "`ovmm train retriever` or set navigator.weights to a file")
    blob = load_weights_only(path)
    if not isinstance(blob, dict) or blob.get("format") != CHECKPOINT_FORMAT:
        got = blob.get("format") if isinstance(blob, dict) else type(blob).__name__
        raise ValueError(f"{path}: not a learned-retriever checkpoint (format {got!r}, expected "
                         f"{CHECKPOINT_FORMAT!r})")
    config = RetrieverConfig(**blob["config"])
    model = DualEncoder(config)
    model.load_state_dict(blob["state_dict"])
    if "member_heads" in blob:
        tower = {k: v for k, v in blob["state_dict"].items() if k.startswith(TOWER_PREFIXES)}
        members = [model]
        for heads in blob["member_heads"]:
            member = DualEncoder(config)
            member.load_state_dict({**tower, **heads})
            members.append(member)
        model = EnsembleEncoder(members)
    if "own_shortlist" in blob:
        model = OwnShortlist(model, int(blob["own_shortlist"]))
    model.eval().requires_grad_(False)
    return model, hashlib.sha256(path.read_bytes()).hexdigest()[:16]


@register_retriever("learned")
class LearnedRetriever(Retriever):
    """Cosine between learned image embeddings of the views and the instruction's text embedding.

    Args:
        weights_path: A checkpoint from ``ovmm train retriever`` (default: the shipped one).
        device: Torch device.
        batch_size: Views embedded per forward pass when a memory is indexed.
        encoder: A loaded :class:`SentenceEncoder` (the process-wide one otherwise).
        front_weight: The front-view rule's exponent (``navigator.front_weight``): a view's
            score is ``max(cosine, 0) * s ** front_weight``, ``s`` the semantic backend's oblique
            scale (:func:`~nav.retrieval.oblique_scale`, weights :data:`FRONT_OBLIQUE_WEIGHT` and
            :data:`FRONT_BACK_WEIGHT`) of the angle between the view's heading and the heading
            that faces the surface it looks at, estimated from its depth and the static map
            (:func:`~nav.retrieval.look_at_facing_headings`). 0: the cosine alone.
    """

    @classmethod
    def from_navigator(cls, navigator) -> LearnedRetriever:
        """``navigator.weights`` is a checkpoint of ``ovmm train retriever`` (unset: the shipped one)."""
        return cls(weights_path=navigator.weights, front_weight=navigator.front_weight)

    def __init__(self, weights_path: str | Path | None = None, device: str = "cpu", batch_size: int = 64,
                 encoder=None, front_weight: float = 0.0):
        self.model, self.model_id = load_retriever(weights_path or DEFAULT_WEIGHTS)
        self.model.to(device)
        self.device = device
        self.batch_size = batch_size
        self.encoder = encoder if encoder is not None else shared_sentence_encoder(device)
        self.front_weight = float(front_weight)
        self._front_scale: weakref.WeakKeyDictionary[ViewMemory, np.ndarray] = weakref.WeakKeyDictionary()

    @property
    def embedding_key(self) -> str:
        """Key of this model's embeddings in ``ViewMemory.embeddings``."""
        return f"learned-{self.model_id}"

    @torch.inference_mode()
    def view_grids(self, rgb: np.ndarray, depth_m: np.ndarray) -> torch.Tensor:
        """(N, grid_channels, h, w) feature grids of full-size views (uint8 RGB, depth in metres)."""
        px = self.model.config.image_px
        out = []
        for s in range(0, len(rgb), self.batch_size):
            # The same two resizes as the training data went through (stored size, then the model's).
            small_rgb, small_d = to_model_size(*resize_views(rgb[s:s + self.batch_size],
                                                             depth_m[s:s + self.batch_size]), px)
            x = views_to_tensor(small_rgb, small_d, self.model.config.use_depth)
            out.append(self.model.image_grid(x.to(self.device)).cpu())
        if not out:
            return torch.zeros((0, self.model.config.grid_channels, *self.model.grid_hw))
        return torch.cat(out)

    @torch.inference_mode()
    def embed_views(self, rgb: np.ndarray, depth_m: np.ndarray,
                    neighbours: np.ndarray | None = None) -> np.ndarray:
        """(N, D) embeddings of full-size views (uint8 RGB, depth in metres), as ``embed_grid`` gives them.

        A context model needs ``neighbours``, (N, 2 k) indices into the same views
        (:func:`heading_neighbours` with its ``context_steps`` k); other models ignore them.
        """
        grids = self.view_grids(rgb, depth_m)
        nbr = None
        if self.model.config.context_steps:
            if neighbours is None:
                raise ValueError("this retriever reads each view's heading neighbours: pass neighbours")
            nbr = neighbour_grids(grids, neighbours)
        out = [self.model.embed_grid(grids[s:s + self.batch_size].to(self.device),
                                     None if nbr is None else nbr[s:s + self.batch_size].to(self.device))
               for s in range(0, len(grids), self.batch_size)]
        return torch.cat(out).cpu().numpy().astype(np.float32) if out else \
            np.zeros((0, self.model.embed_width), np.float32)

    def image_embeddings(self, memory: ViewMemory) -> np.ndarray:
        """The memory's view embeddings: stored ones if it has this model's, else computed now.

        Computed ones come from ``rgb`` and ``depth_m`` only and are kept in ``memory.embeddings``.
        """
        emb = memory.embeddings.get(self.embedding_key)
        if emb is None or emb.shape != (len(memory), self.model.embed_width):
            steps = self.model.config.context_steps
            nbr = heading_neighbours(memory.poses, memory.n_headings, steps) if steps else None
            emb = self.embed_views(memory.rgb, memory.depth_m, nbr)
            memory.embeddings[self.embedding_key] = emb
        return emb

    def prepare_memory(self, memory: ViewMemory) -> bool:
        """Index a memory; True when its embeddings were computed now (so the caller saves them)."""
        had = self.embedding_key in memory.embeddings
        self.image_embeddings(memory)
        return not had

    @torch.inference_mode()
    def text_embedding(self, text: str) -> np.ndarray:
        """(D,) unit embedding of an instruction."""
        sentence = torch.from_numpy(self.encoder.encode([text])).to(self.device)
        return self.model.embed_texts(sentence)[0].cpu().numpy()

    def own_text_embedding(self, text: str) -> np.ndarray:
        """(D,) the row that scores each view's own cosine (:meth:`OwnShortlist.embed_text_pair`'s second)."""
        return self._text_pair(text)[1]

    @torch.inference_mode()
    def _text_pair(self, text: str) -> tuple[np.ndarray, np.ndarray]:
        """An :class:`OwnShortlist`'s two (D,) rows for ``text``: the mean's and the own cosine's."""
        sentence = torch.from_numpy(self.encoder.encode([text])).to(self.device)
        mean, own = self.model.embed_text_pair(sentence)
        return mean[0].cpu().numpy(), own[0].cpu().numpy()

    def front_scale(self, memory: ViewMemory) -> np.ndarray:
        """(N,) the oblique scale ``s`` of every view (see ``front_weight``); 1 where unknown."""
        if memory not in self._front_scale:
            from ovmm.world.kitchen import build_kitchen

            occupancy = build_kitchen(memory.layout_id, memory.style_id).occupancy
            facing = look_at_facing_headings(memory, occupancy)
            cos = np.where(np.isnan(facing), 1.0, np.cos(memory.poses[:, 2] - np.nan_to_num(facing)))
            self._front_scale[memory] = oblique_scale(cos, FRONT_OBLIQUE_WEIGHT, FRONT_BACK_WEIGHT)
        return self._front_scale[memory]

    def score_views(self, memory: ViewMemory, parsed: ParsedInstruction) -> np.ndarray:
        """Cosine of every view's embedding with the full instruction's (times the front-view scale).

        An :class:`OwnShortlist` model ranks the views of its shortlist (the highest own cosines,
        ties all kept) first: every other view's score is lowered by the scores' spread plus one,
        so it ranks below them, in its own order.
        """
        emb = self.image_embeddings(memory)
        shortlist = isinstance(self.model, OwnShortlist)
        if shortlist:  # both rows from one text encoding
            mean_row, own_row = self._text_pair(parsed.text)
            score, own = emb @ mean_row, emb @ own_row
        else:
            score = emb @ self.text_embedding(parsed.text)
        if self.front_weight > 0.0:
            score = np.maximum(score, 0.0) * self.front_scale(memory) ** self.front_weight
        if shortlist:
            keep = own_shortlist_mask(own, self.model.shortlist)
            score = np.where(keep, score, score - (np.ptp(score) + 1.0))
        return score
