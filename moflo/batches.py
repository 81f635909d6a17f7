"""Training rows as tensors (:class:`TokenSet`: a corpus and its token cache) and each head's batch targets.

The endpoint heads read the tuple's target pose (jittered for N2M without rollouts); N2M draws a
successful rollout pose of the tuple's scene, the score-only scorer a success or a failure
(:func:`rollout_batch`), or oracle-proximity labels on sampler candidates without rollouts
(:func:`scorer_batch`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from moflo.corpus import PlacementData, join_rollout_weights
from moflo.model import ObservationTokens, PoseModel
from moflo.outcomes import RolloutPools, pool_arrays, tuple_keys
from moflo.pose import encode_relative
from moflo.text import make_text_encoder
from moflo.tokens import load_token_cache, observation_centres, token_cache_path
from moflo.train_settings import TrainSettings


@dataclass
class TokenSet:
    """A corpus's tuples as tensors, with its cached tokens.

    ``visual`` (n_obs, K, G + 1, D) and ``centres`` (n_obs, K, G, 3) are per observation and point
    subset (K = 1 unless the corpus was rendered with more), ``text`` / ``text_mask`` per
    paraphrase; ``obs`` / ``text_idx`` index them per tuple. Poses are encoded relative to each
    tuple's capture pose (:mod:`moflo.pose`); ``scale_m`` converts encoded position units to
    metres. ``candidates`` (n, C, 4), scorer only, are the tuple's layout-aware sampler
    candidates in the same encoding.
    ``pool`` (n, P, 4) with ``pool_success`` / ``pool_valid`` (n, P), with rollouts only, are the
    rollout start poses of each tuple's scene (N2M: the successful ones), in the same encoding.
    """

    visual: torch.Tensor
    text: torch.Tensor
    text_mask: torch.Tensor
    obs: torch.Tensor
    text_idx: torch.Tensor
    x0: torch.Tensor
    x1: torch.Tensor
    weight: torch.Tensor
    scale_m: float
    task: np.ndarray
    candidates: torch.Tensor | None = None
    centres: torch.Tensor | None = None
    pool: torch.Tensor | None = None
    pool_success: torch.Tensor | None = None
    pool_valid: torch.Tensor | None = None
    weights_info: dict | None = None

    def __len__(self) -> int:
        return len(self.obs)

    @property
    def point_subsets(self) -> int:
        """Point subsets per observation."""
        return self.visual.shape[1]

    def tokens(self, idx: torch.Tensor, use_language: bool,
               subset: torch.Tensor | int = 0) -> ObservationTokens:
        """Conditioning of tuples ``idx`` (float32) from point subset ``subset`` (per tuple, or one)."""
        obs = self.obs[idx]
        vis = self.visual[obs, subset].float()
        centres = None if self.centres is None else self.centres[obs, subset]
        if not use_language:
            return ObservationTokens(visual=vis, centres=centres)
        t = self.text_idx[idx]
        return ObservationTokens(visual=vis, text=self.text[t].float(), text_mask=self.text_mask[t],
                                 centres=centres)


def load_token_set(
    corpus_path: str | Path, model: PoseModel, settings: TrainSettings, cache_path: str | Path | None = None,
    pools: RolloutPools | None = None,
) -> TokenSet:
    """A corpus's tuples with the tokens of ``model``'s frozen Point-BERT (the cache is built if missing).

    ``pools`` are the already loaded ``settings.rollouts`` (loaded here when None).
    """
    from moflo.tokens import build_token_cache

    data = PlacementData.load(corpus_path)
    cache_path = Path(cache_path) if cache_path else token_cache_path(corpus_path, model.visual)
    if not cache_path.is_file():
        build_token_cache(data, model.visual, make_text_encoder(model.config.text), cache_path)
    cache = load_token_cache(cache_path, data, model.visual)
    a = data.arrays
    keep = np.ones(len(data), dtype=bool)
    task = a["obs_task"][a["tuple_obs"]]
    weights_info = None
    if not settings.rollouts:
        pools = None
    else:
        pools = pools or RolloutPools.load(settings.rollouts)
        a, weights_info = join_rollout_weights(a, pools.oracle, "rollouts: " + ", ".join(pools.sources))
        weights_info["failure_weighted_tuples"] = int((a["tuple_weight"] < 1).sum())
    if settings.tasks is not None:
        keep &= np.isin(task, settings.tasks)
    if settings.one_per_observation:
        first = np.zeros(len(data), dtype=bool)
        pairs = np.char.add(a["tuple_obs"].astype(str), np.char.add("/", a["tuple_target"]))
        first[np.unique(pairs, return_index=True)[1]] = True
        keep &= first
    pool_heads = ("n2m", "score_only")
    if pools is not None and settings.head_kind in pool_heads:
        keys = tuple_keys(a, np.arange(len(data)))
        world, success, valid = pool_arrays(pools, keys, successes_only=settings.head_kind == "n2m")
        keep &= valid.any(1)  # a scene without (successful) rollouts teaches these heads nothing
    scale_m = model.config.head.pose_scale_m
    x0, x1 = data.encoded_poses(scale_m)
    sel = np.flatnonzero(keep)
    pool = None
    if pools is not None and settings.head_kind in pool_heads:
        n, width = len(sel), world.shape[1]
        x0w = np.repeat(a["obs_x0_xyh"][a["tuple_obs"][sel]], width, axis=0)  # each row's x0, per entry
        pool = encode_relative(x0w, world[sel].reshape(-1, 3), scale_m).reshape(n, width, 4)
        success, valid = success[sel], valid[sel]
    candidates = None
    if settings.head_kind == "score_only":
        candidates = torch.from_numpy(_sampler_candidates(data, sel, settings.scorer_candidates, scale_m,
                                                          settings.seed))
    visual = cache["visual"][:, None]
    if "visual_extra" in cache:
        visual = np.concatenate([visual, cache["visual_extra"]], 1)
    return TokenSet(
        visual=torch.from_numpy(visual),
        text=torch.from_numpy(cache["text"]),
        text_mask=torch.from_numpy(cache["text_mask"]),
        obs=torch.from_numpy(a["tuple_obs"][sel].astype(np.int64)),
        text_idx=torch.from_numpy(a["tuple_text"][sel].astype(np.int64)),
        x0=torch.from_numpy(x0[sel]),
        x1=torch.from_numpy(x1[sel]),
        # N2M's and the scorer's samples carry their own outcome: no w on top
        weight=torch.from_numpy(np.ones(len(sel), np.float32) if pool is not None
                                else np.asarray(a["tuple_weight"])[sel].astype(np.float32)),
        scale_m=scale_m,
        task=task[sel],
        candidates=candidates,
        centres=(torch.from_numpy(observation_centres(data, model.config.visual))
                 if model.config.head.visual_positions else None),
        pool=None if pool is None else torch.from_numpy(pool),
        pool_success=None if pool is None else torch.from_numpy(success),
        pool_valid=None if pool is None else torch.from_numpy(valid),
        weights_info=weights_info,
    )


def _sampler_candidates(
    data: PlacementData, sel: np.ndarray, n: int, scale_m: float, seed: int
) -> np.ndarray:
    """(len(sel), n, 4) layout-aware candidates per tuple, encoded relative to its capture pose."""
    from ovmm.world.env import ROBOT_FOOTPRINT
    from ovmm.world.kitchen import build_kitchen
    from ovmm.world.sampler import layout_aware_candidates

    a = data.arrays
    rng = np.random.default_rng(seed)
    pools: dict[tuple[int, int, str], np.ndarray] = {}
    out = np.zeros((len(sel), n, 4), np.float32)
    for row, i in enumerate(sel):
        obs = a["tuple_obs"][i]
        key = (int(a["obs_layout"][obs]), int(a["obs_style"][obs]), str(a["tuple_target"][i]))
        if key not in pools:
            kitchen = build_kitchen(key[0], key[1])
            pools[key] = layout_aware_candidates(kitchen.fixture(key[2]), kitchen.occupancy, ROBOT_FOOTPRINT,
                                                 rng, 8 * n)
        pool = pools[key]
        pick = pool[rng.choice(len(pool), n, replace=len(pool) < n)]
        out[row] = encode_relative(a["obs_x0_xyh"][obs], pick, scale_m)
    return out


def scorer_batch(data: TokenSet, idx: torch.Tensor, settings: TrainSettings,
                 generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """(candidates (B, 4), oracle-proximity labels (B,)) for scorer training rows ``idx``.

    Half the rows take one of the tuple's sampler candidates, half a pose jittered within twice the
    label tolerance around the oracle (so the boundary is seen from both sides); the label is 1 when
    the pose is within the tolerance of the oracle.
    """
    x1 = data.x1[idx]
    b = len(idx)
    near = jitter_x1(x1, data.scale_m, 2 * settings.scorer_tol_m, 2 * settings.scorer_tol_rad, generator)
    k = torch.randint(data.candidates.shape[1], (b,), generator=generator)
    far = data.candidates[idx, k]
    cand = torch.where((torch.rand(b, generator=generator) < 0.5)[:, None], near, far)
    return cand, proximity_labels(cand, x1, data.scale_m, settings)


def rollout_batch(data: TokenSet, idx: torch.Tensor, settings: TrainSettings,
                  generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """(poses (B, 4), success labels (B,)): one rollout start pose of each row's scene.

    N2M (successes only in its pool) draws uniformly; the scorer draws a success or a failure
    half and half, falling back to whatever its scene has.
    """
    valid = data.pool_valid[idx]
    success = data.pool_success[idx] & valid
    if settings.head_kind == "score_only":
        want = (torch.rand(len(idx), generator=generator) < 0.5)[:, None]
        mask = torch.where(want, success, valid & ~success)
        mask = torch.where(mask.any(1, keepdim=True), mask, valid)
    else:
        mask = valid
    k = torch.multinomial(mask.float(), 1, generator=generator)[:, 0]
    return data.pool[idx, k], data.pool_success[idx, k].float()


def proximity_labels(
    cand: torch.Tensor, x1: torch.Tensor, scale_m: float, settings: TrainSettings
) -> torch.Tensor:
    """1.0 where encoded poses lie within the label tolerance of the oracle ``x1``, else 0.0."""
    pos_cm, head_deg = pose_errors(cand, x1, scale_m)
    ok = (pos_cm <= 100 * settings.scorer_tol_m) & (head_deg <= math.degrees(settings.scorer_tol_rad))
    return torch.from_numpy(ok.astype(np.float32))


def jitter_x1(
    x1: torch.Tensor,
    scale_m: float,
    jitter_m: float,
    jitter_rad: float,
    generator: torch.Generator,
) -> torch.Tensor:
    """Uniform jitter of encoded poses: +-``jitter_m`` in each pose's own frame, +-``jitter_rad`` heading."""
    n = x1.shape[0]
    u = (torch.rand(n, 3, generator=generator) * 2 - 1) * torch.tensor([jitter_m, jitter_m, jitter_rad])
    h = torch.atan2(x1[:, 3], x1[:, 2])
    c, s = torch.cos(h), torch.sin(h)
    dxy = torch.stack([c * u[:, 0] - s * u[:, 1], s * u[:, 0] + c * u[:, 1]], -1) / scale_m
    h2 = h + u[:, 2]
    return torch.cat([x1[:, :2] + dxy, torch.cos(h2)[:, None], torch.sin(h2)[:, None]], -1)


def pose_errors(pred: torch.Tensor, target: torch.Tensor, scale_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-row (position error cm, heading error deg) between poses encoded in one frame.

    The encoding is a rotation and a scaling away from the world, so distances carry over.
    """
    pos_m = ((pred[:, :2] - target[:, :2]) * scale_m).norm(dim=-1)
    dh = torch.atan2(pred[:, 3], pred[:, 2]) - torch.atan2(target[:, 3], target[:, 2])
    dh = torch.remainder(dh + math.pi, 2 * math.pi) - math.pi
    return (100 * pos_m).numpy(), np.degrees(dh.abs().numpy())
