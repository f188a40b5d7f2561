"""The picker's side of the arm: what it tells the arm of the object it is about to carry."""
import numpy as np
import pytest

from picker.arm import PandaManipulator, expected_payload, reach_m
from picker.cup import suction_params
from picker.suction_point import BinGeometry, SuctionPoint, find_suction_point
from scenes.catalog import resolve
from scenes.world import World

EPSOM = resolve("epsom_salts")  # one box, 18 x 12 x 6 cm, 0.9 kg
ON_END = (0.0, np.sin(np.pi / 4), 0.0, np.cos(np.pi / 4))  # a quarter turn about y: 18 cm up


def point_at(z: float) -> SuctionPoint:
    up = np.array([0.0, 0.0, 1.0])
    return SuctionPoint(np.array([0.5, 0.0, z]), up, -up, (0, 0), 1.0, 0.0, 1.0, 100)


def test_an_object_reaches_as_far_as_its_longest_part():
    assert reach_m(EPSOM) == pytest.approx(0.09)
    assert reach_m(resolve("poland_spring_water")) == pytest.approx(0.21 / 2)  # a cylinder
    # the spray bottle: a 20 cm body and a 6 cm nozzle whose middle is 12 cm from the body's
    assert reach_m(resolve("windex")) == pytest.approx(0.12 + 0.03)


@pytest.mark.parametrize("height, depth", [(0.06, 0.03),  # lying flat: half its 6 cm
                                           (0.18, 0.09),  # on end: half its 18 cm
                                           (0.30, 0.09),  # on a heap: no deeper than it reaches
                                           (-0.01, 0.0)])  # a point below the floor (noise)
def test_the_payload_hangs_half_the_seen_height_below_the_cup(height, depth):
    floor = 0.01
    payload = expected_payload(EPSOM.id, point_at(floor + height), floor)
    assert payload.mass_kg == EPSOM.mass_kg
    assert payload.com_depth_m == pytest.approx(depth)


@pytest.fixture()
def box_on_end():
    """The epsom salts box alone in the source bin, standing on end; the arm at home, and the
    suction point on its top."""
    with World() as w:
        box = w.layout.source_bin
        w.add_object(EPSOM, (0.55, -0.05, box.floor_z + 0.09), ON_END)
        w.settle()
        obs = w.observe()
        sp = find_suction_point(obs.depth, obs.K, obs.cam_pose, obs.truth[0].visible,
                                BinGeometry.from_container(box), suction_params())
        yield PandaManipulator(w), sp


def test_the_arm_is_told_the_payload_of_the_detected_object(box_on_end):
    arm, sp = box_on_end
    plain, _ = arm.plan(sp, "destination_bin")
    told, _ = arm.plan(sp, "destination_bin", label=EPSOM.id)
    light, _ = arm.plan(sp, "destination_bin", label=resolve("expo_eraser").id)
    assert plain.loaded_speed == arm.arm.settings.loaded_speed
    assert told.loaded_speed < 0.8 * plain.loaded_speed
    assert light.loaded_speed == plain.loaded_speed  # 50 g: nothing to slow down for


def test_the_record_says_when_the_transfer_was_slowed(box_on_end):
    arm, sp = box_on_end
    planned = arm.plan(sp, "destination_bin", label=EPSOM.id)
    result = arm.execute(planned)
    share = planned[0].loaded_speed / arm.arm.settings.loaded_speed
    assert result.sealed == 0 and result.held_after_lift
    assert "peeled" not in result.detail
    assert result.detail.endswith(f"; carried at {share:.2f} of the usual speed")
    # the record's stages, in the order run, add up to the motion's time
    assert list(result.stage_s) == ["approach", "descend", "seal", "lift", "transfer", "release"]
    assert sum(result.stage_s.values()) == pytest.approx(result.motion_s)


def test_the_suction_search_leaves_the_weight_the_moment_the_transfer_does_not_take():
    from motion import ArmSettings, SuctionSettings
    cup = SuctionSettings()  # peels at 30 N × 19 mm = 0.57 N·m
    assert suction_params(cup).weight_moment_nm == pytest.approx(0.5 * 0.57)
    assert suction_params(cup, arm=ArmSettings(inertial_moment_share=0.8)
                          ).weight_moment_nm == pytest.approx(0.2 * 0.57)
    assert suction_params(SuctionSettings(max_moment_nm=None)).weight_moment_nm is None
    # the lip's own circle where the cup first touches: 0.9 of the cup's 19 mm
    assert suction_params(cup).touch_lip_radius_m == pytest.approx(0.9 * 0.019)


def test_no_way_home_after_a_pick_that_placed_nothing_is_an_error_and_the_arm_goes_home(
        box_on_end):
    from motion import PlanningError
    arm, sp = box_on_end
    planned = arm.plan(sp, "destination_bin", label=EPSOM.id)
    arm.world.remove(0)  # nothing to seal on: the arm comes back holding nothing

    def no_way_home():
        raise PlanningError("home: the arm would hit the cell at t = 0.30 s")

    arm.arm.go_home = no_way_home
    result = arm.execute(planned)
    assert result.sealed is None and result.detail == "no way home"
    assert result.error == "PlanningError: home: the arm would hit the cell at t = 0.30 s"
    assert np.allclose(arm.arm.q, arm.arm.robot.home, atol=1e-3)  # reset, for the loop to go on


def test_the_transfer_runs_as_low_as_the_object_can_hang():
    with World() as w:
        rim = max(c.rim_z for c in w.layout.containers)
        box = w.layout.source_bin
        w.add_object(EPSOM, (0.55, -0.05, box.floor_z + 0.03))  # lying flat, 6 cm high
        w.settle()
        obs = w.observe()
        flat = find_suction_point(obs.depth, obs.K, obs.cam_pose, obs.truth[0].visible,
                                  BinGeometry.from_container(box), suction_params())
        hang = flat.position[2] - box.floor_z
        assert hang == pytest.approx(0.06, abs=0.003)
        arm = PandaManipulator(w)
        settings = arm.arm.settings
        plan, _ = arm.plan(flat, "destination_bin")
        assert plan.transfer_z == pytest.approx(rim + hang + settings.carry_margin)
        assert plan.place_position[2] == pytest.approx(plan.transfer_z)  # let go there
        # something seen standing higher than the rims lifts it further
        higher, _ = arm.plan(flat, "destination_bin", pile_top_z=rim + 0.02)
        assert higher.transfer_z == pytest.approx(rim + 0.02 + hang + settings.carry_margin)
        result = arm.execute((plan, "destination_bin"))
        assert result.sealed == 0 and result.held_after_lift
        # the arm moves no faster than the Panda's limits allow through the same configurations
        moving = sum(t for name, t in result.stage_s.items() if name not in ("seal", "release"))
        assert 0.5 < result.bound_s["through"] < moving
        assert result.bound_s["through"] <= result.bound_s["rest_to_rest"] + 1e-9
        w.settle()
        assert w.container_of(0) == "destination_bin"


def test_the_pile_top_is_the_highest_point_seen_inside_the_bin():
    from picker.look import pile_top_z
    with World() as w:
        box = w.layout.source_bin
        geo = BinGeometry.from_container(box)
        obs = w.observe()
        assert pile_top_z(obs.depth, obs.K, obs.cam_pose, geo) == pytest.approx(box.floor_z,
                                                                                abs=0.002)
        w.add_object(EPSOM, (0.55, -0.05, box.floor_z + 0.09), ON_END)  # its top 18 cm up
        w.add_object(EPSOM, (0.10, 0.30, 0.09), ON_END)  # on the table, outside the bin
        w.settle()
        obs = w.observe()
        top = pile_top_z(obs.depth, obs.K, obs.cam_pose, geo)
        assert top == pytest.approx(box.floor_z + 0.18, abs=0.003)


def test_the_arm_says_when_it_has_left_the_cameras_view(box_on_end):
    """A pick asked to tell when it leaves the view does so once, mid-transfer: the arm and the
    box it carries are then out of the camera's view of the bin, and were in it before."""
    from picker.arm import bin_image_box, in_view
    arm, sp = box_on_end
    world = arm.world
    region = bin_image_box(world.layout.source_bin, world.camera.K, world.camera.pose)
    told = []
    result = arm.execute(arm.plan(sp, "destination_bin", label=EPSOM.id),
                         when_clear=lambda: told.append(
                             (world.sim_time_s, in_view(arm.arm_boxes(), region,
                                                        world.camera.K, world.camera.pose))))
    assert result.held_after_lift and len(told) == 1
    assert told[0][1] is False  # out of view when told
    before = result.stage_s["approach"] + result.stage_s["descend"] + result.stage_s["lift"]
    assert before < result.motion_s - result.after_clear_s < result.motion_s
