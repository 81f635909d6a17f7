"""Token caches of a placement corpus: frozen Point-BERT tokens per observation, text tokens per paraphrase.

A cache lives beside its corpus (:func:`token_cache_path`), keyed by the encoder's weights hash
and checked against the corpus's inputs (:func:`inputs_hash`), so an epoch of :mod:`moflo.train`
only runs the head.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np
import torch

from moflo.config import PointBertConfig
from moflo.corpus import PlacementData
from moflo.pointbert import PointBertEncoder, group_centres

TOKEN_FORMAT = "moflo-token-cache/1"


def encoder_hash(encoder: PointBertEncoder) -> str:
    """Short hash of an encoder's weights (keys a token cache to the encoder that made it)."""
    h = hashlib.sha256()
    for k, v in sorted(encoder.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def inputs_hash(data: PlacementData) -> str:
    """sha256 of what the cached tokens depend on: the clouds and the paraphrases (not poses or weights)."""
    h = hashlib.sha256(np.ascontiguousarray(data.arrays["points"]).tobytes())
    if "points_extra" in data.arrays:
        h.update(np.ascontiguousarray(data.arrays["points_extra"]).tobytes())
    h.update("\n".join(data.arrays["texts"].tolist()).encode())
    return h.hexdigest()


@torch.no_grad()
def build_token_cache(
    data: PlacementData, encoder: PointBertEncoder, text_encoder, path: str | Path, batch: int = 32
) -> Path:
    """Frozen Point-BERT tokens per observation and text tokens per paraphrase, written to ``path``.

    Stored as float16 (``visual`` (n_obs, G + 1, D), ``text`` (n_text, L, D_text), ``text_mask``)
    with the encoder hash and :func:`inputs_hash` of the corpus, which :func:`load_token_cache` checks
    (so re-labelled poses or weights keep a cache valid). A corpus with more point subsets also
    gets ``visual_extra`` (n_obs, K - 1, G + 1, D), the tokens of ``points_extra``.
    """
    encoder.eval()

    def encode(pts: np.ndarray) -> np.ndarray:
        out = [encoder(torch.from_numpy(pts[i : i + batch].astype(np.float32))).half().numpy()
               for i in range(0, len(pts), batch)]
        return np.concatenate(out) if out else np.zeros((0,))

    pts = data.arrays["points"]
    extra = {}
    if data.point_subsets > 1:
        extra["visual_extra"] = np.stack([encode(data.subset_points(k))
                                          for k in range(1, data.point_subsets)], 1)
    text, mask = text_encoder.encode(list(data.arrays["texts"]))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "format": TOKEN_FORMAT,
        "encoder_hash": encoder_hash(encoder),
        "inputs_sha256": inputs_hash(data),
        "num_observations": len(pts),
    }
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp.npz")  # concurrent builders never share a tmp file
    np.savez(
        tmp,
        meta=np.array(json.dumps(meta)),
        visual=encode(pts),
        text=text.half().numpy(),
        text_mask=mask.numpy(),
        **extra,
    )
    tmp.replace(path)
    return path


def load_token_cache(
    path: str | Path, data: PlacementData | None = None, encoder: PointBertEncoder | None = None
) -> dict[str, np.ndarray]:
    """Load a :func:`build_token_cache` file, checking it belongs to ``data`` and ``encoder`` when given.

    Keys ``visual``, ``text``, ``text_mask``, ``meta`` and, for a corpus of several point subsets,
    ``visual_extra``.

    Raises:
        ValueError: The cache was made from another corpus or another encoder.
    """
    with np.load(path, allow_pickle=False) as z:
        out = {k: z[k] for k in ("visual", "text", "text_mask", "visual_extra") if k in z.files}
        meta = json.loads(str(z["meta"]))
    if meta.get("format") != TOKEN_FORMAT:
        raise ValueError(f"{path} is not a token cache (format {TOKEN_FORMAT!r})")
    if data is not None and meta.get("inputs_sha256") != inputs_hash(data):
        raise ValueError(f"token cache {path} was built from other observations or texts than {data.path}")
    if encoder is not None and meta["encoder_hash"] != encoder_hash(encoder):
        raise ValueError(
            f"token cache {path} was built with another Point-BERT (hash {meta['encoder_hash']})"
        )
    out["meta"] = meta
    return out


@torch.no_grad()
def observation_centres(data: PlacementData, visual: PointBertConfig, batch: int = 256) -> np.ndarray:
    """(n_obs, K, num_groups, 3) float32 Point-BERT group centres of each of a corpus's K point subsets.

    Metres, capture frame; K is :attr:`~moflo.corpus.PlacementData.point_subsets` (1 for most
    corpora). Cached beside the corpus (``<stem>.centres-<groups>g.npz``, checked by
    :func:`inputs_hash`): FPS is cheap but not free, and the token caches predate the head's use
    of centres.
    """
    path = data.path.with_name(f"{data.path.stem}.centres-{visual.num_groups}g.npz") if data.path else None
    key = inputs_hash(data)
    if path is not None and path.is_file():
        with np.load(path, allow_pickle=False) as z:
            if str(z["inputs_sha256"]) == key and float(z["xyz_scale_m"]) == visual.xyz_scale_m:
                centres = z["centres"]
                return centres[:, None] if centres.ndim == 3 else centres  # 3-D: a one-subset cache

    def centres_of(pts: np.ndarray) -> np.ndarray:
        return np.concatenate([
            group_centres(torch.from_numpy(pts[i : i + batch].astype(np.float32)), visual).numpy()
            for i in range(0, len(pts), batch)
        ]) if len(pts) else np.zeros((0, visual.num_groups, 3), np.float32)

    out = np.stack([centres_of(data.subset_points(k)) for k in range(data.point_subsets)], 1)
    if path is not None:
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp.npz")
        np.savez(tmp, centres=out, inputs_sha256=np.array(key), xyz_scale_m=np.array(visual.xyz_scale_m))
        tmp.replace(path)
    return out


def token_cache_path(corpus_path: str | Path, encoder: PointBertEncoder) -> Path:
    """Where a corpus's token cache for an encoder lives (beside the corpus)."""
    p = Path(corpus_path)
    return p.with_name(f"{p.stem}.tokens-{encoder_hash(encoder)}.npz")
