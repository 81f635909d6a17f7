"""Demonstrations as training windows for the bc-transformer.

Reads the robomimic-layout file of :func:`manip.demos.generate_demos`: every frame of every demo
ends one window of ``context_frames`` frames (frames before the demo's first are the first frame
repeated, as robomimic pads, and carry no loss). Observations and the 7-dim arm+gripper actions
are normalised with the training split's mean and std (:class:`Normaliser`, stored in the
checkpoint). Each window is paired with the MiniLM embedding of a random training paraphrase of
its demo's task (the demo's own instruction is one of them), so the language varies per sample.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import h5py
import numpy as np

from manip.bc.config import POLICY_ACTION_DIM, BCConfig, is_quat_key

#: Std floor (observation units: m, rad, share; action units) so near-constant features stay finite.
MIN_STD = 1e-2


@dataclass
class Normaliser:
    """Per-dimension mean and std of observation frames and actions."""

    obs_mean: np.ndarray
    obs_std: np.ndarray
    act_mean: np.ndarray
    act_std: np.ndarray

    @classmethod
    def fit(cls, obs: np.ndarray, actions: np.ndarray) -> Normaliser:
        """Statistics of ``(N, obs_dim)`` frames and ``(N, 7)`` actions."""
        return cls(obs.mean(0), np.maximum(obs.std(0), MIN_STD),
                   actions.mean(0), np.maximum(actions.std(0), MIN_STD))

    def obs(self, x: np.ndarray) -> np.ndarray:
        """Normalised observation frames."""
        return ((x - self.obs_mean) / self.obs_std).astype(np.float32)

    def action(self, a: np.ndarray) -> np.ndarray:
        """Normalised actions."""
        return ((a - self.act_mean) / self.act_std).astype(np.float32)

    def unaction(self, a: np.ndarray) -> np.ndarray:
        """Actions in env units from normalised ones."""
        return a * self.act_std + self.act_mean

    def to_dict(self) -> dict[str, list[float]]:
        """JSON/checkpoint-ready form."""
        return {k: np.asarray(v, dtype=np.float64).tolist() for k, v in vars(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> Normaliser:
        """Inverse of :meth:`to_dict`."""
        return cls(**{k: np.asarray(d[k], dtype=np.float32) for k in ("obs_mean", "obs_std", "act_mean",
                                                                        "act_std")})


def quat_to_rot6d(q_xyzw: np.ndarray) -> np.ndarray:
    """First two columns of the rotation matrix of ``(..., 4)`` unit quaternions, as ``(..., 6)``.

    Laid out like :mod:`manip.obs`'s ``target_rot6d_base`` (column 0, then column 1).
    """
    x, y, z, w = np.moveaxis(np.asarray(q_xyzw, dtype=np.float64), -1, 0)
    col0 = [1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)]
    col1 = [2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x)]
    return np.stack(col0 + col1, axis=-1).astype(np.float32)


def obs_frame(obs: dict[str, np.ndarray], cfg: BCConfig) -> np.ndarray:
    """Concatenate the config's observation keys (each ``(..., width)``) into frames ``(..., obs_dim)``."""
    parts = [quat_to_rot6d(obs[k]) if cfg.quat_as_rot6d and is_quat_key(k) else np.asarray(obs[k], np.float32)
             for k in cfg.obs_keys]
    return np.concatenate(parts, axis=-1)


def _template_regex(template: str) -> str:
    return "".join(f"(?P<{p[1:-1]}>.+?)" if p.startswith("{") else re.escape(p)
                   for p in re.split(r"(\{\w+\})", template))


def training_paraphrases(task_name: str, instruction: str) -> list[str]:
    """The training paraphrases of a task with an instruction's slots (the burner, the side) filled in.

    The slots are read back from the instruction through every training template it matches; the
    disambiguation tasks' ``{side_phrase}`` and ``{side}`` are derived from each other with the
    task's ``side_phrases``. Templates whose slots stay unknown are left out; the instruction
    itself is always in the list.
    """
    from ovmm.world.tasks import TASKS

    cls = TASKS[task_name]
    slots: dict[str, str] = {}
    for template in cls.train_instructions:
        match = re.fullmatch(_template_regex(template), instruction)
        if match:
            slots.update(match.groupdict())
    phrases = getattr(cls, "side_phrases", {})
    if "side" in slots and slots["side"] in phrases:
        slots.setdefault("side_phrase", phrases[slots["side"]])
    if "side_phrase" in slots:
        slots.setdefault("side", {v: k for k, v in phrases.items()}.get(slots["side_phrase"], ""))
    out = [t.format(**slots) for t in cls.train_instructions
           if all(f in slots and slots[f] for f in re.findall(r"\{(\w+)\}", t))]
    return out if instruction in out else [instruction, *out]


class DemoWindows:
    """All frames of a demo file, sampled as normalised context windows.

    Args:
        path: demo HDF5 file.
        cfg: config (observation keys, context length).
        normaliser: statistics to use; fitted on the training split when omitted.
        encode: sentence encoder ``list[str] -> (n, 384)``; the shared MiniLM when omitted.
    """

    def __init__(self, path, cfg: BCConfig, normaliser: Normaliser | None = None, encode=None):
        self.cfg = cfg
        obs, actions, starts, demo_of, lang_ids, split = [], [], [], [], [], []
        texts: dict[str, int] = {}
        self.tasks: dict[str, int] = {}
        with h5py.File(path, "r") as f:
            valid = {n.decode() for n in f["mask/valid"][()]} if "mask/valid" in f else set()
            names = sorted(f["data"], key=lambda n: int(n.split("_")[1]))
            n_frames = 0
            for i, name in enumerate(names):
                g = f["data"][name]
                n = int(g.attrs["num_samples"])
                task = str(g.attrs["task"])
                self.tasks[task] = self.tasks.get(task, 0) + 1
                obs.append(obs_frame({k: g["obs"][k][()] for k in cfg.obs_keys}, cfg))
                actions.append(g["actions"][:, :POLICY_ACTION_DIM].astype(np.float32))
                starts.append(np.full(n, n_frames))
                demo_of.append(np.full(n, i))
                split.append(np.full(n, name in valid))
                paraphrases = training_paraphrases(task, str(g.attrs["instruction"]))
                lang_ids.append([texts.setdefault(s, len(texts)) for s in paraphrases])
                n_frames += n
        if not obs:
            raise ValueError(f"{path} holds no demos")
        obs_raw, act_raw = np.concatenate(obs), np.concatenate(actions)
        is_valid = np.concatenate(split)
        self.train_frames = np.flatnonzero(~is_valid)
        self.valid_frames = np.flatnonzero(is_valid)
        self.normaliser = normaliser or Normaliser.fit(obs_raw[self.train_frames], act_raw[self.train_frames])
        self.obs = self.normaliser.obs(obs_raw)
        self.actions = self.normaliser.action(act_raw)
        self.start = np.concatenate(starts)
        self.demo_of = np.concatenate(demo_of)
        self.lang_ids = lang_ids
        self.num_demos = len(names)
        if encode is None:
            from ovmm.text import shared_encoder

            encode = shared_encoder().encode
        self.lang_table = np.asarray(encode(list(texts)), dtype=np.float32)

    def windows(self, frames: np.ndarray, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """Windows ending at ``frames``.

        Returns:
            obs ``(B, T, obs_dim)``, actions ``(B, T, 7)``, mask ``(B, T)`` (False on padding) and
            lang ``(B, 384)`` (a random training paraphrase of each window's demo).
        """
        T = self.cfg.context_frames
        idx = frames[:, None] - np.arange(T - 1, -1, -1)[None]
        start = self.start[frames][:, None]
        mask = idx >= start
        idx = np.maximum(idx, start)
        pick = [ids[rng.integers(len(ids))] for ids in (self.lang_ids[d] for d in self.demo_of[frames])]
        return {"obs": self.obs[idx], "actions": self.actions[idx], "mask": mask,
                "lang": self.lang_table[pick]}
