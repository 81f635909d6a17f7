"""Configurations of the bc-transformer policy: model, observation set and training schedule.

A config is a frozen dataclass, named in :data:`CONFIGS` or read from a YAML file
(``configs/policy/<name>.yaml``: the name of a base config under ``base`` and the fields it
overrides). ``robomimic_default`` is robomimic's BC-Transformer-GMM (embed 512, 6 layers, 8 heads,
dropout 0.1, context 10, 5 GMM modes); ``cpu_small`` is the shipped model, sized to train on two
CPU cores, on the first observation set (:data:`manip.obs.V1_OBS_KEYS`); ``cpu_small_v2`` is
the same network on every key (adding the microwave latch ``target_latched``), trained longer;
``tiny`` is for tests.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import yaml

from manip.obs import OBS_KEYS, V1_OBS_KEYS

#: The arm OSC delta (6) and the gripper (1); the base part of the env action is always zero.
POLICY_ACTION_DIM = 7
#: Width of the MiniLM instruction embedding (ovmm.text.EMBEDDING_DIM, without importing torch here).
LANG_DIM = 384
#: Fields that change the network or its inputs: a checkpoint must match these to load.
MODEL_FIELDS = ("obs_keys", "quat_as_rot6d", "context_frames", "embed_dim", "num_layers", "num_heads",
                "gmm_modes")


@dataclass(frozen=True)
class BCConfig:
    """One bc-transformer configuration (model + observations + training).

    Attributes:
        name: config name (stored in checkpoints and the artifact card).
        obs_keys: low-dimensional observation keys (:data:`manip.obs.OBS_KEYS`), concatenated per frame.
        quat_as_rot6d: feed quaternion keys as the first two rotation-matrix columns (6 values)
            instead of raw. The ``w >= 0`` quaternion flips sign where ``w`` crosses 0, which the
            gripper's home pose sits next to, and the rotation matrix is the same for both signs;
            off by default because, trained on the same demos, that variant turned the faucet on
            in 0 of 20 oracle-pose episodes where the raw-quaternion model succeeded.
        context_frames: frames in the causal context (the current one and the ones before it).
        embed_dim: transformer width.
        num_layers: transformer blocks.
        num_heads: attention heads.
        dropout: dropout in attention, feed-forward and embeddings.
        gmm_modes: components of the GMM action head.
        gmm_min_std: floor on each component's std (normalised action units).
        batch_size: windows per gradient step.
        lr: peak AdamW learning rate (cosine decay to 10 % after a linear warm-up).
        warmup_steps: linear warm-up steps.
        weight_decay: AdamW weight decay.
        epochs: training epochs.
        steps_per_epoch: gradient steps per epoch (robomimic's ``epoch_every_n_steps``).
        grad_clip: gradient-norm clip.
        seed: training seed (initialisation, batches, paraphrase draws).
    """

    name: str
    obs_keys: tuple[str, ...] = tuple(OBS_KEYS)
    quat_as_rot6d: bool = False
    context_frames: int = 10
    embed_dim: int = 512
    num_layers: int = 6
    num_heads: int = 8
    dropout: float = 0.1
    gmm_modes: int = 5
    gmm_min_std: float = 1e-4
    batch_size: int = 100
    lr: float = 1e-4
    warmup_steps: int = 100
    weight_decay: float = 0.01
    epochs: int = 100
    steps_per_epoch: int = 500
    grad_clip: float = 1.0
    seed: int = 0

    def __post_init__(self):
        unknown = set(self.obs_keys) - set(OBS_KEYS)
        if unknown:
            raise ValueError(f"unknown observation keys {sorted(unknown)}; valid: {list(OBS_KEYS)}")
        if self.embed_dim % self.num_heads:
            raise ValueError(f"embed_dim {self.embed_dim} is not a multiple of num_heads {self.num_heads}")

    @property
    def obs_dim(self) -> int:
        """Width of one observation frame."""
        return sum(6 if self.quat_as_rot6d and is_quat_key(k) else OBS_KEYS[k] for k in self.obs_keys)

    def to_dict(self) -> dict:
        """JSON-ready form."""
        d = dataclasses.asdict(self)
        d["obs_keys"] = list(self.obs_keys)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> BCConfig:
        """Inverse of :meth:`to_dict`; unknown fields are an error that names them."""
        valid = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - valid
        if unknown:
            raise ValueError(f"unknown bc-transformer config fields {sorted(unknown)}; "
                             f"valid: {sorted(valid)}")
        d = dict(d)
        if "obs_keys" in d:
            d["obs_keys"] = tuple(d["obs_keys"])
        return cls(**d)

    def model_differences(self, other: BCConfig) -> dict[str, tuple]:
        """Model fields that differ: name -> (self's value, other's value)."""
        return {k: (getattr(self, k), getattr(other, k)) for k in MODEL_FIELDS
                if getattr(self, k) != getattr(other, k)}


CONFIGS: dict[str, BCConfig] = {
    "robomimic_default": BCConfig(name="robomimic_default"),
    "cpu_small": BCConfig(name="cpu_small", obs_keys=V1_OBS_KEYS, embed_dim=128, num_layers=3, num_heads=4,
                          dropout=0.1, batch_size=128, lr=5e-4, warmup_steps=200, epochs=30,
                          steps_per_epoch=250),
    # The latch tells the policy the button is pressed (so: retreat); 40 epochs for the larger,
    # DART-perturbed demo set (manip.demos: data/demos_v2.hdf5).
    "cpu_small_v2": BCConfig(name="cpu_small_v2", embed_dim=128, num_layers=3, num_heads=4, dropout=0.1,
                             batch_size=128, lr=5e-4, warmup_steps=200, epochs=40, steps_per_epoch=250),
    "tiny": BCConfig(name="tiny", context_frames=4, embed_dim=32, num_layers=1, num_heads=2, dropout=0.0,
                     gmm_modes=2, batch_size=32, lr=3e-3, warmup_steps=1, epochs=2, steps_per_epoch=25),
}


def is_quat_key(key: str) -> bool:
    """Whether an observation key holds an ``(x, y, z, w)`` quaternion."""
    return "_quat" in key


def get_config(name_or_path: str | Path | BCConfig, **overrides) -> BCConfig:
    """A named config, a YAML file (``base`` + overrides) or a config, with keyword overrides."""
    if isinstance(name_or_path, BCConfig):
        cfg = name_or_path
    elif str(name_or_path) in CONFIGS:
        cfg = CONFIGS[str(name_or_path)]
    elif Path(name_or_path).suffix in (".yaml", ".yml"):
        d = yaml.safe_load(Path(name_or_path).read_text()) or {}
        base = d.pop("base", "robomimic_default")
        d.setdefault("name", Path(name_or_path).stem)
        cfg = CONFIGS[base] if base in CONFIGS else get_config(base)
        cfg = BCConfig.from_dict({**cfg.to_dict(), **d})
    else:
        raise ValueError(f"unknown bc-transformer config {str(name_or_path)!r}; named configs: "
                         f"{sorted(CONFIGS)}, or a .yaml file")
    return BCConfig.from_dict({**cfg.to_dict(), **overrides}) if overrides else cfg
