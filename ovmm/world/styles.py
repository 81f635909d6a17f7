"""Visual styles of the procedural kitchens: materials, colours and textures.

Styles 0-2 are the training styles; 3 and 4 are held out (novel appearance).
"""

from __future__ import annotations

from dataclasses import dataclass

TRAIN_STYLES = (0, 1, 2)
HELDOUT_STYLES = (3, 4)


@dataclass(frozen=True)
class Style:
    """One kitchen appearance. Colours are RGB in [0, 1]; textures are MuJoCo builtins."""

    name: str
    floor_rgb1: tuple[float, float, float]
    floor_rgb2: tuple[float, float, float]
    floor_builtin: str
    wall_rgb: tuple[float, float, float]
    counter_rgb1: tuple[float, float, float]
    counter_rgb2: tuple[float, float, float]
    counter_builtin: str
    front_rgb: tuple[float, float, float]
    handle_rgb: tuple[float, float, float]
    appliance_rgb: tuple[float, float, float]


STYLES: dict[int, Style] = {
    0: Style("oak_white", (0.62, 0.48, 0.32), (0.55, 0.41, 0.27), "checker", (0.92, 0.91, 0.88),
             (0.85, 0.85, 0.83), (0.75, 0.75, 0.73), "gradient", (0.95, 0.95, 0.93),
             (0.25, 0.25, 0.27), (0.80, 0.80, 0.82)),
    1: Style("slate_navy", (0.35, 0.36, 0.38), (0.28, 0.29, 0.31), "checker", (0.80, 0.84, 0.88),
             (0.20, 0.20, 0.22), (0.30, 0.30, 0.33), "gradient", (0.16, 0.24, 0.40),
             (0.85, 0.75, 0.45), (0.65, 0.66, 0.68)),
    2: Style("terracotta_sage", (0.72, 0.42, 0.30), (0.64, 0.36, 0.25), "checker",
             (0.96, 0.93, 0.84), (0.93, 0.90, 0.82), (0.86, 0.83, 0.74), "gradient",
             (0.52, 0.62, 0.50), (0.15, 0.15, 0.15), (0.90, 0.90, 0.90)),
    3: Style("walnut_black", (0.36, 0.24, 0.16), (0.30, 0.19, 0.12), "checker", (0.70, 0.66, 0.60),
             (0.12, 0.12, 0.12), (0.22, 0.22, 0.22), "gradient", (0.10, 0.10, 0.11),
             (0.78, 0.62, 0.38), (0.25, 0.25, 0.27)),
    4: Style("mint_marble", (0.90, 0.90, 0.92), (0.70, 0.72, 0.76), "checker", (0.86, 0.95, 0.92),
             (0.97, 0.97, 0.98), (0.80, 0.82, 0.86), "gradient", (0.98, 0.78, 0.72),
             (0.55, 0.55, 0.58), (0.35, 0.55, 0.60)),
}


def get_style(style_id: int) -> Style:
    """Look a style up by id, with an error that lists the valid ids."""
    if style_id not in STYLES:
        raise ValueError(
            f"unknown style {style_id!r}; valid styles: {sorted(STYLES)} "
            f"(train {list(TRAIN_STYLES)}, held out {list(HELDOUT_STYLES)})"
        )
    return STYLES[style_id]
