"""Vocabularies of the KIT datasets: object classes, actions, and which objects each task uses.

Facts from the KIT Bimanual Manipulation dataset as the paper's authors use it
(``data_formats.md`` A.6, A.7, A.10.7). The synthetic generator uses the same names, so synthetic
and real recordings share one set of class one-hots.
"""

from __future__ import annotations

__all__ = [
    "PADDING_CLASS",
    "KIT_OBJECT_CLASSES",
    "KIT_OBJECT_LOOKUP_ORDER",
    "KIT_TABLE_NAMES",
    "KIT_MAIN_ACTIONS",
    "FINE_ACTIONS",
    "NO_CONTACT_ACTIONS",
    "ACTION_OBJECTS",
    "DISJOINT_ACTIONS",
    "class_index",
]

PADDING_CLASS = "<padding>"

#: Class id -> name; id 0 is padding, so one-hots are 20 wide (19 classes + padding).
KIT_OBJECT_CLASSES: tuple[str, ...] = (
    PADDING_CLASS, "apple_juice", "cucumber_attachment", "cup_large", "cup_small",
    "cutting_board_small", "draining_rack", "egg_whisk", "knife_black", "ladle", "milk_small",
    "mixing_bowl_green", "mixing_bowl_small", "peeler", "plate_dish", "rolling_pin", "salad_fork",
    "salad_spoon", "sponge_small", "tablespoon",
)  # fmt: skip

#: Order in which the authors look up object motions; the order of a sequence's objects.
KIT_OBJECT_LOOKUP_ORDER: tuple[str, ...] = (
    "apple_juice", "apple_juice_lid", "broom", "cucumber", "cucumber_attachment", "cup_large",
    "cup_small", "cutting_board_small", "draining_rack", "egg_whisk", "knife_black", "ladle",
    "milk_small", "milk_small_lid", "mixing_bowl_green", "mixing_bowl_small", "plate_dish",
    "peeler", "rolling_pin", "salad_fork", "salad_spoon", "sponge_small", "tablespoon",
    "kitchen_sideboard", "kitchen_sideboard_long",
)  # fmt: skip

KIT_TABLE_NAMES: tuple[str, ...] = ("kitchen_sideboard", "kitchen_sideboard_long")

#: The 9 main actions of the paper's configuration, in the authors' id order.
KIT_MAIN_ACTIONS: tuple[str, ...] = (
    "Cut", "Mix", "Peel", "Pour", "RollOut", "Scoop", "Stir", "Transfer", "Wipe",
)  # fmt: skip

#: Fine per-hand actions (ids follow the main actions).
FINE_ACTIONS: tuple[str, ...] = ("Approach", "Move", "Hold", "Place", "Retreat", "Idle")

#: Fine actions during which a hand holds nothing, whatever the annotation's ``main`` says.
NO_CONTACT_ACTIONS: frozenset[str] = frozenset({"Idle", "Approach", "Retreat"})

#: Objects that may appear in a recording of each main action.
ACTION_OBJECTS: dict[str, tuple[str, ...]] = {
    "Cut": ("cucumber_attachment", "cutting_board_small", "knife_black"),
    "Mix": ("mixing_bowl_green", "salad_fork", "salad_spoon"),
    "Peel": ("cucumber_attachment", "cutting_board_small", "peeler", "mixing_bowl_green"),
    "Pour": ("apple_juice", "milk_small", "cup_small", "cup_large"),
    "RollOut": ("rolling_pin",),
    "Scoop": ("mixing_bowl_green", "cup_small", "cup_large", "ladle", "tablespoon", "plate_dish",
              "salad_fork", "salad_spoon"),
    "Stir": ("cup_large", "tablespoon", "egg_whisk", "mixing_bowl_green", "mixing_bowl_small"),
    "Transfer": ("cutting_board_small", "knife_black", "mixing_bowl_green"),
    "Wipe": ("draining_rack", "plate_dish", "sponge_small", "mixing_bowl_green",
             "cutting_board_small"),
}

#: For each main action, the actions whose recordings may donate distractors (no shared object).
DISJOINT_ACTIONS: dict[str, tuple[str, ...]] = {
    "Cut": ("Mix", "Pour", "RollOut", "Scoop", "Stir"),
    "Mix": ("Cut", "Pour", "RollOut"),
    "Peel": ("Pour", "RollOut"),
    "Pour": ("Cut", "Mix", "Peel", "RollOut", "Transfer", "Wipe"),
    "RollOut": ("Cut", "Mix", "Peel", "Pour", "Scoop", "Stir", "Transfer", "Wipe"),
    "Scoop": ("Cut", "RollOut"),
    "Stir": ("Cut", "RollOut"),
    "Transfer": ("Pour", "RollOut"),
    "Wipe": ("Pour", "RollOut"),
}


def class_index(name: str, classes: tuple[str, ...] = KIT_OBJECT_CLASSES) -> int:
    """Class id of an object class name.

    Raises:
        ValueError: naming the class and listing the known ones.
    """
    try:
        return classes.index(name)
    except ValueError:
        raise ValueError(
            f"name: unknown object class {name!r}; expected one of {list(classes[1:])}"
        ) from None
