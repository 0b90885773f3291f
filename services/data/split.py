"""The fixed train/validation split of the Quaternius CC0 rigs (shared/data/rigged/quaternius/), by whole packs.

A pack shares one artist's skeleton templates, so holding out whole packs puts templates in validation that
training never saw. Validation = ``animals_pack`` (12 quadrupeds, 38-51 joints: the only real four-legged
templates) + ``cyberpunk_pack`` (7: a 25-joint humanoid and 11-15-joint robots, some flying): 19 of 102 models,
one organic and one mechanical template family. Everything else trains: humans (modular_men, modular_women), fish,
platformer creatures and props, tanks, the space astronauts and mechs. Training still sees quadrupeds, from the
procedural generator. Files outside any known pack (other folders) go to training.
"""
from __future__ import annotations

from pathlib import Path

VALIDATION_PACKS = ("animals_pack", "cyberpunk_pack")
TRAIN_PACKS = ("cute_fish_pack", "modular_men", "modular_women", "platformer_game_pack", "tank_pack",
               "ultimate_space_pack")


def split_of(path: str | Path) -> str:
    """'validation' when a folder of ``path`` is a validation pack, else 'train'."""
    return "validation" if any(part in VALIDATION_PACKS for part in Path(path).parts) else "train"
