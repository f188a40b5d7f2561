"""The 40 objects of the Amazon Robotics Challenge 2017, with the original ids 1..40.

Each object is a rigid compound of primitives at its approximate real size and mass, so that heavy
and light, flat and round objects behave differently in the pile and on the suction cup. Sizes are
measured from the product packages (cm in the comments, m in the data); masses are in kg.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GRAVITY_M_S2 = 9.81  # what the masses below weigh under: in the world, and in the planner's sums


@dataclass(frozen=True)
class Part:
    """One primitive of an object, in the object's frame.

    kind: "box" (size = full extents x, y, z) or "cylinder" (size = radius, length; axis along
    the part's z). `offset` is the part's centre (m), `rpy` its orientation (rad)."""

    kind: str
    size: tuple[float, ...]
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class ObjectSpec:
    id: int  # 1..40, as in ARC2017
    name: str
    parts: tuple[Part, ...]
    mass_kg: float
    suctionable: bool  # a 2 cm suction cup can seal on it and hold it
    color: tuple[int, int, int]  # dominant RGB of its texture
    label: str  # text printed on its texture
    aliases: tuple[str, ...] = ()


def _box(x_cm: float, y_cm: float, z_cm: float, offset_cm=(0, 0, 0), rpy=(0, 0, 0)) -> Part:
    return Part("box", (x_cm / 100, y_cm / 100, z_cm / 100),
                tuple(o / 100 for o in offset_cm), rpy)


def _cyl(r_cm: float, len_cm: float, offset_cm=(0, 0, 0), rpy=(0, 0, 0)) -> Part:
    return Part("cylinder", (r_cm / 100, len_cm / 100), tuple(o / 100 for o in offset_cm), rpy)


_ALONG_X = (0.0, np.pi / 2, 0.0)  # turns a cylinder's axis from z to x


def _ice_cube_tray() -> tuple[Part, ...]:
    """A base plate with a 2×7 grid of open cells."""
    length, width, wall, height = 27.0, 11.0, 0.4, 2.5
    parts = [_box(length, width, 0.5, (0, 0, -height / 2 + 0.25))]
    for y in (-width / 2 + wall / 2, 0.0, width / 2 - wall / 2):
        parts.append(_box(length, wall, height, (0, y, 0)))
    for i in range(8):
        x = -length / 2 + wall / 2 + i * (length - wall) / 7
        parts.append(_box(wall, width, height, (x, 0, 0)))
    return tuple(parts)


def _spec(id_, name, parts, mass_g, suctionable, color, label, aliases=()):
    parts = parts if isinstance(parts, tuple) else (parts,)
    return ObjectSpec(id_, name, parts, mass_g / 1000.0, suctionable, color, label, aliases)


OBJECTS: tuple[ObjectSpec, ...] = (
    _spec(1, "avery_binder", _box(28, 26, 4.5), 450, True, (30, 60, 160), "AVERY"),
    _spec(2, "balloons", _box(19, 11, 2), 60, False, (230, 40, 120), "BALLOONS"),
    _spec(3, "band_aid_tape", _cyl(3.0, 2.5), 40, False, (240, 240, 235), "BAND-AID"),
    _spec(4, "bath_sponge", _box(14, 10, 5.5), 40, False, (250, 200, 60), "SPONGE"),
    _spec(5, "black_fashion_gloves", (_box(20, 10, 1.2), _box(6, 3, 1.0, (-6, 6.2, 0))), 60,
          False, (25, 25, 25), "GLOVES"),
    _spec(6, "burts_bees_baby_wipes", _box(19, 11, 6), 280, True, (250, 215, 80), "BURT'S BEES"),
    _spec(7, "colgate_toothbrush_4pk", _box(21, 12, 3), 110, True, (210, 30, 40), "COLGATE"),
    _spec(8, "composition_book", _box(24.8, 19, 1.2), 330, True, (40, 150, 60), "COMPOSITION",
          aliases=("green_book",)),
    _spec(9, "crayons", _box(12, 9, 2.5), 140, True, (250, 220, 30), "CRAYOLA"),
    _spec(10, "duct_tape", _cyl(5.0, 5.0), 220, False, (160, 160, 165), "DUCT"),
    _spec(11, "epsom_salts", _box(18, 12, 6), 900, True, (120, 190, 230), "EPSOM SALT"),
    _spec(12, "expo_eraser", _box(13, 5.5, 3.5), 50, True, (20, 20, 110), "EXPO"),
    _spec(13, "fiskars_scissors", (_box(12, 2, 0.8, (5, 0, 0)), _box(8, 6, 1.2, (-5, 0, 0))), 90,
          False, (240, 120, 20), "FISKARS"),
    _spec(14, "flashlight", _cyl(1.6, 14, rpy=_ALONG_X), 120, False, (60, 60, 70), "LIGHT"),
    _spec(15, "glue_sticks", _box(16, 9, 3), 120, True, (120, 40, 160), "ELMER'S"),
    _spec(16, "hand_weight", (_cyl(1.8, 10, rpy=_ALONG_X), _cyl(4.0, 3.0, (-6.5, 0, 0), _ALONG_X),
                              _cyl(4.0, 3.0, (6.5, 0, 0), _ALONG_X)), 1360, False,
          (90, 30, 140), "3 LB"),
    _spec(17, "hanes_socks", _box(24, 14, 3), 200, False, (235, 235, 240), "HANES"),
    _spec(18, "hinged_ruled_index_cards", _box(15, 10, 4), 160, True, (255, 140, 0), "INDEX"),
    _spec(19, "ice_cube_tray", _ice_cube_tray(), 100, False, (120, 210, 220), "ICE"),
    _spec(20, "irish_spring_soap", _box(9.5, 6, 3.5), 120, True, (30, 120, 70), "IRISH SPRING"),
    _spec(21, "laugh_out_loud_jokes", _box(19, 13, 1.5), 220, True, (250, 90, 40), "LOL JOKES"),
    _spec(22, "marbles", _box(14, 10, 3), 300, False, (60, 140, 220), "MARBLES"),
    _spec(23, "measuring_spoons", (_box(12, 2, 0.4, (0, -1.5, 0)), _cyl(2.5, 1.5, (7, -1.5, 0)),
                                   _box(12, 2, 0.4, (0, 2.5, 0)), _cyl(2.0, 1.5, (7, 2.5, 0))), 60,
          False, (200, 30, 30), "SPOONS"),
    _spec(24, "mesh_cup", _cyl(5.0, 11), 70, False, (40, 40, 45), "MESH"),
    _spec(25, "mouse_traps", _box(10, 10, 2), 70, True, (200, 170, 110), "VICTOR"),
    _spec(26, "pie_plates", _cyl(11.5, 2.5), 100, True, (200, 200, 210), "PIE"),
    _spec(27, "plastic_wine_glass", (_cyl(3.5, 0.4, (-6.5, 0, 0), _ALONG_X),
                                     _cyl(0.5, 6, (-3.5, 0, 0), _ALONG_X),
                                     _cyl(4.0, 8, (3.5, 0, 0), _ALONG_X)), 50, False,
          (215, 230, 240), "GLASS"),
    _spec(28, "poland_spring_water", _cyl(3.3, 21, rpy=_ALONG_X), 530, True, (60, 150, 230),
          "POLAND SPRING"),
    _spec(29, "reynolds_wrap", _box(31, 5, 5), 350, True, (170, 170, 180), "REYNOLDS"),
    _spec(30, "robots_dvd", _box(19, 13.5, 1.5), 100, True, (20, 130, 200), "ROBOTS DVD"),
    _spec(31, "robots_everywhere", _box(25, 21, 1.0), 300, True, (240, 60, 60), "ROBOTS"),
    _spec(32, "scotch_sponges", _box(12, 7, 4), 60, True, (80, 200, 80), "SCOTCH-BRITE"),
    _spec(33, "speed_stick", _box(13, 7.5, 4), 100, True, (20, 40, 120), "SPEED STICK"),
    _spec(34, "table_cloth", _box(26, 18, 2.5), 500, False, (180, 40, 60), "TABLE CLOTH"),
    _spec(35, "tennis_ball_container", _cyl(3.7, 23, rpy=_ALONG_X), 200, True, (200, 240, 40),
          "PENN"),
    _spec(36, "ticonderoga_pencils", _box(19.5, 6, 1.5), 110, True, (250, 200, 0), "TICONDEROGA"),
    _spec(37, "tissue_box", _box(22, 11.5, 8.5), 150, True, (120, 200, 255), "KLEENEX"),
    _spec(38, "toilet_brush", (_cyl(1.2, 25, (-4, 0, 0), _ALONG_X),
                               _cyl(4.0, 8, (12.5, 0, 0), _ALONG_X)), 150, False,
          (245, 245, 245), "BRUSH"),
    _spec(39, "white_facecloth", _box(18, 14, 2), 70, False, (250, 250, 250), "FACECLOTH"),
    _spec(40, "windex", (_box(20, 10, 6), _box(6, 6, 4, (12, 0, 0))), 700, True, (40, 120, 230),
          "WINDEX"),
)

# Why the cell's cup (either of its lips) cannot take the objects marked not suctionable. Piles
# of the trials draw only suctionable objects unless a target or a pool names others.
NOT_SUCTIONABLE_BECAUSE: dict[str, str] = {
    "balloons": "a loose plastic bag: the lip draws the film in and leaks",
    "band_aid_tape": "a small roll whose faces are rings around a hole",
    "bath_sponge": "porous foam: air passes through it",
    "black_fashion_gloves": "knitted fabric: air passes through it",
    "duct_tape": "a ring: its faces are annuli around a hole wider than the inner lip",
    "fiskars_scissors": "thin metal blades and open finger loops, no face the lip covers",
    "flashlight": "a cylinder of 1.6 cm radius, too tightly curved for either lip",
    "hand_weight": "1.36 kg on cylinders: heavier than the inner lip holds, too curved for the outer",
    "hanes_socks": "fabric: air passes through it",
    "ice_cube_tray": "open cells: its top is walls 4 mm thick",
    "marbles": "loose marbles in a net bag: no sealed surface",
    "measuring_spoons": "4 mm handles and small bowls, no face the lip covers",
    "mesh_cup": "mesh: air passes through it",
    "plastic_wine_glass": "a thin stem and a curved bowl, no face the lip covers",
    "table_cloth": "folded fabric: air passes through it",
    "toilet_brush": "bristles and a 1.2 cm handle",
    "white_facecloth": "terry cloth: air passes through it",
}

DEFAULT_PILE_SIZE = (10, 16)  # objects per generated pile, inclusive range
SUCTIONABLE_IDS: tuple[int, ...] = tuple(o.id for o in OBJECTS if o.suctionable)
CLASS_NAMES: tuple[str, ...] = ("__background__", *(o.name for o in OBJECTS))


def by_id(object_id: int) -> ObjectSpec:
    if not 1 <= object_id <= len(OBJECTS):
        raise ValueError(f"unknown object id {object_id}: valid ids are 1..{len(OBJECTS)}")
    return OBJECTS[object_id - 1]


def valid_names() -> list[str]:
    return [o.name for o in OBJECTS] + [a for o in OBJECTS for a in o.aliases]


def resolve(name: str | int) -> ObjectSpec:
    """An object by id, name or alias, case-insensitively; ValueError listing the valid names."""
    if isinstance(name, (int, np.integer)):
        return by_id(int(name))
    key = name.strip().lower()
    if key.isdigit():
        return by_id(int(key))
    for obj in OBJECTS:
        if key == obj.name or key in obj.aliases:
            return obj
    raise ValueError(f"unknown object {name!r}; valid names: {', '.join(valid_names())}")
