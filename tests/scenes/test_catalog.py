import pytest

from scenes.catalog import OBJECTS, SUCTIONABLE_IDS, resolve, by_id

# The ARC2017 list as given in the reference (ids 1..40).
REFERENCE_NAMES = """avery_binder balloons band_aid_tape bath_sponge black_fashion_gloves
burts_bees_baby_wipes colgate_toothbrush_4pk composition_book crayons duct_tape epsom_salts
expo_eraser fiskars_scissors flashlight glue_sticks hand_weight hanes_socks
hinged_ruled_index_cards ice_cube_tray irish_spring_soap laugh_out_loud_jokes marbles
measuring_spoons mesh_cup mouse_traps pie_plates plastic_wine_glass poland_spring_water
reynolds_wrap robots_dvd robots_everywhere scotch_sponges speed_stick table_cloth
tennis_ball_container ticonderoga_pencils tissue_box toilet_brush white_facecloth windex""".split()


def test_forty_objects_with_the_original_ids_and_names():
    assert [(o.id, o.name) for o in OBJECTS] == list(enumerate(REFERENCE_NAMES, start=1))


def test_green_book_is_the_composition_book_in_any_case():
    assert resolve("green_book").id == 8
    assert resolve("  Green_Book ").name == "composition_book"
    assert resolve("COMPOSITION_BOOK").id == 8
    assert resolve(8).id == 8 and resolve("8").id == 8


def test_unknown_name_lists_the_valid_names():
    with pytest.raises(ValueError) as err:
        resolve("rubber_duck")
    message = str(err.value)
    assert "rubber_duck" in message and "\n" not in message
    assert all(name in message for name in REFERENCE_NAMES) and "green_book" in message
    with pytest.raises(ValueError):
        by_id(41)


def test_twenty_three_suctionable_objects_as_in_the_paper():
    assert len(SUCTIONABLE_IDS) == 23
    assert 8 in SUCTIONABLE_IDS and 24 not in SUCTIONABLE_IDS  # book yes, mesh cup no


def test_sizes_and_masses_are_plausible_real_objects():
    for o in OBJECTS:
        assert 0.03 <= o.mass_kg <= 1.5, o.name
        for part in o.parts:
            assert part.kind in ("box", "cylinder")
            assert all(0.003 <= s <= 0.32 for s in part.size), o.name
    assert by_id(16).mass_kg > 10 * by_id(2).mass_kg  # hand weight vs balloons
    assert len(by_id(19).parts) > 5  # the ice cube tray is a grid of cells
