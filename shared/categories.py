"""The semantic class table: the ids in the simulator's semantic renders and ``objects.json``, and the
classes of the oracle encoder that reads them (so both ends share it here, not through a service).

Id 0 is "void" (no hit, or unlabelled geometry of a scanned mesh). Ids 1-6 are the six Instance
ImageNav goal categories in the order Habitat's HM3D IIN benchmark lists them; 7-10 are the
furniture distractors; the rest are structure and decoration.
"""

from __future__ import annotations

GOAL_CATEGORIES: tuple[str, ...] = ("chair", "couch", "potted plant", "bed", "toilet", "tv")
DISTRACTOR_CATEGORIES: tuple[str, ...] = ("table", "shelf", "cabinet", "lamp")
STRUCTURE_CLASSES: tuple[str, ...] = (
    "wall", "floor", "ceiling", "door frame", "window", "picture", "rug", "baseboard", "ceiling light", "decor",
)
SEMANTIC_CLASSES: tuple[str, ...] = ("void",) + GOAL_CATEGORIES + DISTRACTOR_CATEGORIES + STRUCTURE_CLASSES
SEMANTIC_ID: dict[str, int] = {name: i for i, name in enumerate(SEMANTIC_CLASSES)}
OBJECT_CATEGORIES: tuple[str, ...] = GOAL_CATEGORIES + DISTRACTOR_CATEGORIES


def semantic_id(name: str) -> int:
    """Id of a semantic class name; raises ``KeyError`` with the known names otherwise."""
    try:
        return SEMANTIC_ID[name]
    except KeyError:
        raise KeyError(f"unknown semantic class {name!r}; known: {', '.join(SEMANTIC_CLASSES)}") from None
