"""The suction point on synthetic depth images, ray-cast here from the camera model: a plane and a
cylinder whose surfaces and normals are known in closed form."""
import numpy as np
import pytest

from picker.suction_point import (CHAMFER_MIN_STEP, BinGeometry, SuctionParams, _cross,
                                  _edge_distance_px, approach_direction,
                                  approach_variants, find_suction_point, first_touch_seals,
                                  largest_cluster, project_point)
from scenes.camera import Camera

CAM = Camera()
K, POSE = CAM.K, CAM.pose
ORIGIN = POSE[:3, 3]


def rays():
    """World directions of every pixel's ray, scaled so that the camera-frame z is 1: the hit
    distance along them is then the depth."""
    v, u = np.indices((CAM.height, CAM.width))
    cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(u.shape)], -1)
    return cam @ POSE[:3, :3].T


def plane_depth(point, normal):
    d = rays()
    t = ((np.asarray(point) - ORIGIN) @ normal) / (d @ normal)
    return t.astype(np.float32), ORIGIN + d * t[..., None]


def cylinder_depth(axis_point, radius):
    """A cylinder along world x through `axis_point`: first hit of each ray (inf on a miss)."""
    d = rays()
    o = ORIGIN - np.asarray(axis_point)
    a = d[..., 1] ** 2 + d[..., 2] ** 2
    b = 2 * (o[1] * d[..., 1] + o[2] * d[..., 2])
    c = o[1] ** 2 + o[2] ** 2 - radius**2
    disc = b**2 - 4 * a * c
    t = np.where(disc >= 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), np.inf)
    return t.astype(np.float32), ORIGIN + d * np.where(np.isfinite(t), t, 0)[..., None]


def unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def angle_deg(a, b):
    return np.degrees(np.arccos(np.clip(np.dot(unit(a), unit(b)), -1, 1)))


@pytest.mark.parametrize("tilt_deg", [0.0, 20.0])
def test_plane_within_30_degrees_is_approached_along_its_normal(tilt_deg):
    p0 = np.array([0.5, 0.0, 0.05])
    n = np.array([0.0, np.sin(np.radians(tilt_deg)), np.cos(np.radians(tilt_deg))])
    depth, hits = plane_depth(p0, n)
    mask = (np.abs(hits[..., 0] - 0.5) < 0.04) & (np.abs(hits[..., 1]) < 0.03)
    sp = find_suction_point(depth, K, POSE, mask)
    assert sp is not None
    assert abs((sp.position - p0) @ n) < 5e-4  # on the plane
    # The patch is symmetric about p0, so the nearest surface point to its centroid is p0.
    assert np.linalg.norm(sp.position - p0) < 0.004
    assert angle_deg(sp.normal, n) < 1.0
    np.testing.assert_allclose(sp.approach, -sp.normal)
    assert sp.tilt_deg == pytest.approx(tilt_deg, abs=1.0)
    assert sp.flatness_rms_m < 1e-4 and sp.cup_fill > 0.9 and sp.quality > 0.8
    r, c = sp.pixel
    assert mask[r, c]


def test_steep_plane_keeps_the_right_normal_and_the_nearest_allowed_approach():
    p0 = np.array([0.5, 0.0, 0.06])
    n = unit([0.0, -1.0, 1.0])  # 45° from vertical
    depth, hits = plane_depth(p0, n)
    mask = (np.abs(hits[..., 0] - 0.5) < 0.04) & (np.abs(hits[..., 1]) < 0.03)
    sp = find_suction_point(depth, K, POSE, mask)
    assert abs((sp.position - p0) @ n) < 5e-4
    assert angle_deg(sp.normal, n) < 1.0
    # On the edge of the 30° cone, towards the normal: (0, -sin 30°, cos 30°) reversed, which
    # meets the surface 15° off, within the 20° the lip seals.
    np.testing.assert_allclose(sp.approach, [0, 0.5, -np.cos(np.radians(30))], atol=0.02)
    assert not sp.top_down and not sp.along_normal
    assert sp.quality > 0.5
    # As first stated: straight down, 45° off the surface, where the lip cannot seal.
    top = find_suction_point(depth, K, POSE, mask, params=SuctionParams(steep_approach="top_down"))
    np.testing.assert_allclose(top.approach, [0, 0, -1])
    assert top.quality == 0.0


@pytest.mark.parametrize("tilt_deg, tool_deg", [(55.0, 40.0), (62.0, 45.0), (70.0, 45.0)])
def test_a_surface_too_steep_for_the_cone_is_met_on_a_wider_one(tilt_deg, tool_deg):
    # Beyond 50° the 30° cone's edge meets the surface more than the lip's 20° off: the tool
    # tilts to 15° short of the surface (5° inside the seal's limit), at most 45° from vertical;
    # past 65° even that cannot seal.
    p0 = np.array([0.5, 0.0, 0.06])
    n = np.array([0.0, -np.sin(np.radians(tilt_deg)), np.cos(np.radians(tilt_deg))])
    depth, hits = plane_depth(p0, n)
    mask = (np.abs(hits[..., 0] - 0.5) < 0.04) & (np.abs(hits[..., 1]) < 0.02)
    sp = find_suction_point(depth, K, POSE, mask, params=SuctionParams(steep_max_tilt_deg=45.0))
    assert angle_deg(sp.normal, n) < 1.0
    assert angle_deg(-sp.approach, [0, 0, 1]) == pytest.approx(tool_deg, abs=1.0)
    assert sp.approach[1] > 0  # leaning towards the normal, in its vertical plane
    assert abs(sp.approach[0]) < 1e-6
    misalign = tilt_deg - tool_deg
    if misalign <= 20.0:
        assert sp.quality > 0.0
        assert sp.quality == pytest.approx(np.cos(np.radians(tilt_deg)), rel=0.15)
    else:
        assert sp.quality == 0.0
    # without a wider cone (the default), only the 30° one
    narrow = find_suction_point(depth, K, POSE, mask)
    assert angle_deg(-narrow.approach, [0, 0, 1]) == pytest.approx(30.0, abs=1.0)
    assert narrow.quality == 0.0


def test_approach_direction_by_hand():
    for tilt in (0.0, 10.0, 29.0):
        n = np.array([np.sin(np.radians(tilt)), 0.0, np.cos(np.radians(tilt))])
        np.testing.assert_allclose(approach_direction(n, 30.0), -n)
    n = np.array([0.0, np.sin(np.radians(60)), np.cos(np.radians(60))])
    a = approach_direction(n, 30.0)
    assert angle_deg(-a, [0, 0, 1]) == pytest.approx(30.0)
    assert angle_deg(-a, n) == pytest.approx(30.0)
    np.testing.assert_allclose(approach_direction(n, 30.0, "top_down"), [0, 0, -1])
    with pytest.raises(ValueError, match="valid: cone, top_down"):
        approach_direction(n, 30.0, "sideways")


def test_cylinder_top_gives_the_top_line_and_a_vertical_normal():
    axis, r = np.array([0.5, 0.02, 0.04]), 0.03
    depth, hits = cylinder_depth(axis, r)
    mask = np.isfinite(depth) & (np.abs(hits[..., 0] - 0.5) < 0.05)
    sp = find_suction_point(depth, K, POSE, mask)
    radial = sp.position - axis
    radial[0] = 0
    assert np.linalg.norm(radial) == pytest.approx(r, abs=5e-4)  # on the surface
    # The centroid of the visible half lies inside, below the top line: its nearest point on
    # the surface is the top line, where the normal is vertical.
    assert sp.position[2] == pytest.approx(axis[2] + r, abs=1e-3)
    assert angle_deg(sp.normal, [0, 0, 1]) < 3.0
    assert sp.quality < 0.99  # curved under the cup: not a perfect seal


@pytest.mark.parametrize("band, along_normal", [((10.0, 35.0), True), ((35.0, 65.0), False)])
def test_cylinder_side_normal_is_radial(band, along_normal):
    axis, r = np.array([0.5, 0.0, 0.04]), 0.03
    depth, hits = cylinder_depth(axis, r)
    phi = np.degrees(np.arctan2(hits[..., 1] - axis[1], hits[..., 2] - axis[2]))
    mask = np.isfinite(depth) & (np.abs(hits[..., 0] - 0.5) < 0.05) & (phi > band[0]) & (phi < band[1])
    sp = find_suction_point(depth, K, POSE, mask)
    radial = sp.position - axis
    radial[0] = 0
    assert np.linalg.norm(radial) == pytest.approx(r, abs=5e-4)
    phi_p = np.degrees(np.arctan2(radial[1], radial[2]))
    assert band[0] < phi_p < band[1]
    assert angle_deg(sp.normal, radial) < 3.0
    assert sp.tilt_deg == pytest.approx(phi_p, abs=3.0)
    assert sp.along_normal == along_normal
    assert angle_deg(-sp.approach, [0, 0, 1]) <= 30.0 + 1e-6


def test_largest_cluster_wins_and_stray_pixels_are_dropped():
    p0 = np.array([0.5, 0.0, 0.05])
    depth, hits = plane_depth(p0, np.array([0.0, 0.0, 1.0]))
    big = (np.abs(hits[..., 0] - 0.45) < 0.03) & (np.abs(hits[..., 1]) < 0.03)
    small = (np.abs(hits[..., 0] - 0.56) < 0.01) & (np.abs(hits[..., 1]) < 0.01)
    depth = depth.copy()
    depth[small] = 0.95 - 0.09  # the small blob floats 4 cm above the plane: a separate cluster
    sp = find_suction_point(depth, K, POSE, big | small)
    assert sp.position[0] == pytest.approx(0.45, abs=0.004)
    assert sp.position[2] == pytest.approx(0.05, abs=5e-4)
    # Clusters below ten points are not clusters.
    pts = np.array([[0, 0, 0], [0.005, 0, 0], [1, 1, 1.0]])
    assert list(largest_cluster(pts, 0.02, 1)) == [0, 1]
    assert largest_cluster(pts, 0.02, 10).size == 0


def test_cup_is_kept_clear_of_the_bin_wall():
    bin_geo = BinGeometry(lo_xy=(0.29, -0.16), hi_xy=(0.71, 0.16), floor_z=0.01, rim_z=0.14)
    p0 = np.array([0.30, 0.0, 0.05])
    depth, hits = plane_depth(p0, np.array([0.0, 0.0, 1.0]))
    mask = (hits[..., 0] > 0.29) & (hits[..., 0] < 0.33) & (np.abs(hits[..., 1]) < 0.03)
    free = find_suction_point(depth, K, POSE, mask)
    kept = find_suction_point(depth, K, POSE, mask, bin_geometry=bin_geo)
    assert free.position[0] == pytest.approx(0.31, abs=0.003)  # centroid of the patch
    assert kept.position[0] >= 0.29 + 0.015 + 0.005 - 1e-9
    # A patch that lies entirely within a cup's reach of the wall cannot be picked.
    thin = (hits[..., 0] > 0.29) & (hits[..., 0] < 0.305) & (np.abs(hits[..., 1]) < 0.03)
    assert find_suction_point(depth, K, POSE, thin, bin_geometry=bin_geo) is None


def test_tilted_approach_that_would_cross_the_wall_becomes_top_down():
    bin_geo = BinGeometry(lo_xy=(0.29, -0.16), hi_xy=(0.71, 0.16), floor_z=0.01, rim_z=0.14)
    # A surface near the +y wall facing it at 25°: along the normal, the cup would come in
    # over the wall.
    p0 = np.array([0.5, 0.125, 0.03])
    n = np.array([0.0, np.sin(np.radians(25)), np.cos(np.radians(25))])
    depth, hits = plane_depth(p0, n)
    mask = (np.abs(hits[..., 0] - 0.5) < 0.03) & (np.abs(hits[..., 1] - 0.125) < 0.01)
    sp = find_suction_point(depth, K, POSE, mask, bin_geometry=bin_geo)
    assert angle_deg(sp.normal, n) < 1.5
    assert sp.top_down
    # Away from the wall the same surface is approached along its normal.
    p1 = np.array([0.5, -0.05, 0.03])
    depth, hits = plane_depth(p1, n)
    mask = (np.abs(hits[..., 0] - 0.5) < 0.03) & (np.abs(hits[..., 1] + 0.05) < 0.01)
    assert not find_suction_point(depth, K, POSE, mask, bin_geometry=bin_geo).top_down


def test_empty_mask_gives_none():
    depth = np.full((CAM.height, CAM.width), 0.9, np.float32)
    assert find_suction_point(depth, K, POSE, np.zeros(depth.shape, bool)) is None


def _rect_distance(xy, lo, hi):
    """Horizontal distance from points to an axis-aligned rectangle (0 inside)."""
    d = np.maximum(np.maximum(lo - xy, xy - hi), 0.0)
    return np.linalg.norm(d, axis=-1)


def test_the_cup_keeps_clear_of_a_taller_neighbour():
    # A flat object 5 cm up; a block 4 cm taller stands on part of it, near its centre.
    depth, hits = plane_depth(np.array([0.5, 0.0, 0.05]), np.array([0.0, 0.0, 1.0]))
    lo, hi = np.array([0.49, -0.01]), np.array([0.53, 0.03])
    block = _rect_distance(hits[..., :2], lo, hi) == 0
    depth = depth.copy()
    depth[block] = 0.95 - 0.09
    patch = (np.abs(hits[..., 0] - 0.5) < 0.06) & (np.abs(hits[..., 1]) < 0.05)
    sp = find_suction_point(depth, K, POSE, patch & ~block)
    assert not sp.obstructed and sp.quality > 0.5
    assert sp.position[2] == pytest.approx(0.05, abs=5e-4)
    assert _rect_distance(sp.position[:2], lo, hi) >= 0.019 + 0.005 - 1e-3
    # Without the check the cup would have gone next to the block, into its way.
    blind = find_suction_point(depth, K, POSE, patch & ~block,
                               params=SuctionParams(obstacle_tolerance_m=1.0))
    assert _rect_distance(blind.position[:2], lo, hi) < 0.019


def test_a_slot_too_narrow_for_the_cup_gives_quality_zero():
    depth, hits = plane_depth(np.array([0.5, 0.0, 0.05]), np.array([0.0, 0.0, 1.0]))
    slot = (np.abs(hits[..., 0] - 0.5) < 0.05) & (np.abs(hits[..., 1]) < 0.012)
    depth = depth.copy()
    depth[~slot] = 0.95 - 0.10  # walls 5 cm high on both sides of a 2.4 cm slot
    sp = find_suction_point(depth, K, POSE, slot)
    assert sp.obstructed and sp.quality == 0.0


@pytest.mark.parametrize("half_width, seals", [(0.0125, False), (0.025, True)])
def test_the_lip_must_lie_on_the_surface_all_round(half_width, seals):
    # A flat strip 2.5 cm or 5 cm wide, 3 cm above a floor: the lip's circle (1.71 cm radius)
    # fits across the wide one only.
    depth, hits = plane_depth(np.array([0.5, 0.0, 0.03]), np.array([0.0, 0.0, 1.0]))
    strip = (np.abs(hits[..., 0] - 0.5) < 0.06) & (np.abs(hits[..., 1]) < half_width)
    depth = depth.copy()
    depth[~strip] = 0.95 - 0.0  # the floor, 3 cm below the strip
    params = SuctionParams(cup_radius_m=0.019, lip_radius_m=0.9 * 0.019)
    sp = find_suction_point(depth, K, POSE, strip, params=params)
    assert sp.lip_on == seals
    assert (sp.quality > 0) == seals
    assert not sp.obstructed  # nothing higher around: the floor lies below


def test_approach_variants_add_the_least_tilted_sealing_approach():
    from picker.suction_point import SuctionPoint
    n = np.array([0.0, np.sin(np.radians(40)), np.cos(np.radians(40))])
    sp = SuctionPoint(np.zeros(3), n, approach_direction(n, 30.0), (0, 0), 1.0, 0.0, 1.0, 100)
    first, second = approach_variants(sp, seal_max_tilt_deg=20.0, margin_deg=5.0)
    np.testing.assert_allclose(first, sp.approach)
    assert angle_deg(-second, [0, 0, 1]) == pytest.approx(25.0)  # 40° − (20° − 5°)
    assert angle_deg(-second, n) == pytest.approx(15.0)
    level = SuctionPoint(np.zeros(3), np.array([0, 0, 1.0]), np.array([0, 0, -1.0]), (0, 0),
                         1.0, 0.0, 1.0, 100)
    assert len(approach_variants(level)) == 1  # straight down already


def test_a_point_to_avoid_moves_the_suction_point_off_it_onto_the_same_surface():
    p0 = np.array([0.5, 0.0, 0.05])
    n = np.array([0.0, 0.0, 1.0])
    depth, hits = plane_depth(p0, n)
    mask = (np.abs(hits[..., 0] - 0.5) < 0.06) & (np.abs(hits[..., 1]) < 0.06)
    first = find_suction_point(depth, K, POSE, mask)
    assert first is not None and np.linalg.norm(first.position - p0) < 0.004
    radius_px = 0.04 * K[0, 0] / float(depth[first.pixel])  # 4 cm at the point's depth
    other = find_suction_point(depth, K, POSE, mask, avoid=(first.pixel, radius_px))
    assert other is not None and other.quality > 0.5 and other.lip_on
    dr, dc = np.subtract(other.pixel, first.pixel)
    assert np.hypot(dr, dc) > radius_px
    # the nearest place outside the disc: on the plane, about 4 cm from the centre (the
    # lip need not fit round the disc, which is no edge of the surface)
    assert abs((other.position - p0) @ n) < 5e-4
    assert 0.035 < np.linalg.norm(other.position - p0) < 0.05
    # a disc that covers the whole patch leaves no place
    assert find_suction_point(depth, K, POSE, mask, avoid=(first.pixel, 10 * radius_px)) is None


def test_a_world_point_projects_back_onto_the_pixel_whose_ray_it_lies_on():
    depth, points = plane_depth((0.5, 0.0, 0.05), unit((0.2, -0.1, 1.0)))
    for r, c in [(0, 0), (240, 320), (17, 601), (479, 639)]:
        pixel, z = project_point(points[r, c], K, POSE)
        assert pixel == (r, c) and z == pytest.approx(depth[r, c], rel=1e-5)
    behind = ORIGIN - 0.1 * POSE[:3, 2]  # 10 cm behind the camera, along its optical axis
    assert project_point(behind, K, POSE) is None


def test_the_cross_product_of_vectors_and_of_rows_is_numpys():
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=3), rng.normal(size=3)
    assert np.array_equal(_cross(a, b), np.cross(a, b))
    assert np.array_equal(_cross(np.array([1.0, 0, 0]), np.array([0.0, 1, 0])), [0, 0, 1])
    A, B = rng.normal(size=(20, 3)), rng.normal(size=(20, 3))
    assert np.array_equal(_cross(A, B), np.cross(A, B))


def test_bin_clearance_is_the_distance_to_the_nearest_wall_by_hand():
    geo = BinGeometry((0.0, 0.0), (0.4, 0.3), 0.0, 0.2)
    xy = np.array([[0.1, 0.2], [0.35, 0.15], [-0.05, 0.1], [0.2, 0.15]])
    assert np.allclose(geo.clearance_xy(xy), [0.1, 0.05, -0.05, 0.15])
    assert np.allclose(geo.clearance_xy(np.array([0.39, 0.01])), [0.01])


# The arm's cup (motion.SuctionSettings): radius 19 mm, the lip's circle 0.9 of that, 5 mm of
# compliance, 20° of tilt.
ARM_CUP = SuctionParams(cup_radius_m=0.019, lip_radius_m=0.019, touch_lip_radius_m=0.0171,
                        lip_gap_m=0.005, seal_max_tilt_deg=20.0)


def roof_depth(ridge_z, slope_deg):
    """A roof whose ridge runs along world x at y = 0, height ridge_z, each side falling at
    slope_deg: a convex solid, which a ray enters where it crosses the later of its two planes."""
    a = np.radians(slope_deg)
    p0 = np.array([0.5, 0.0, ridge_z])
    (t1, _), (t2, _) = (plane_depth(p0, [0.0, side * np.sin(a), np.cos(a)]) for side in (1, -1))
    t = np.maximum(t1, t2)
    return t, ORIGIN + rays() * t[..., None]


def touch(depth, mask, position, approach):
    pixel, _ = project_point(position, K, POSE)
    return first_touch_seals(depth, K, POSE, mask, np.asarray(position, float),
                             unit(approach), pixel, ARM_CUP)


def test_the_cup_seals_where_it_first_touches_a_face_within_its_tilt():
    p0 = np.array([0.5, 0.0, 0.05])
    depth, hits = plane_depth(p0, [0.0, 0.0, 1.0])
    mask = (np.abs(hits[..., 0] - 0.5) < 0.06) & (np.abs(hits[..., 1]) < 0.06)
    assert touch(depth, mask, p0, [0, 0, -1])
    # A face tilted by 25°: met 15° off its normal the lip still seals (20° allowed), met
    # straight down, 25° off, it does not.
    n = np.array([0.0, np.sin(np.radians(25.0)), np.cos(np.radians(25.0))])
    depth, hits = plane_depth(p0, n)
    mask = (np.abs(hits[..., 0] - 0.5) < 0.06) & (np.abs(hits[..., 1]) < 0.06)
    ten = [0.0, -np.sin(np.radians(10.0)), -np.cos(np.radians(10.0))]
    assert touch(depth, mask, p0, ten)
    assert not touch(depth, mask, p0, [0, 0, -1])


def test_on_a_ridge_the_cup_rests_on_the_ridge_line_and_its_lip_hangs_off():
    depth, hits = roof_depth(0.06, 30.0)
    mask = (np.abs(hits[..., 0] - 0.5) < 0.06) & (np.abs(hits[..., 1]) < 0.06)
    ridge = np.array([0.5, 0.0, 0.06])
    # Straight down onto the ridge: the lip's circle, level at the ridge's height, lies
    # 17.1 mm · sin 30° = 8.6 mm above each face where it crosses the slope's line.
    assert not touch(depth, mask, ridge, [0, 0, -1])
    # 30 mm down one face (more than the lip's radius from the ridge), along its normal: seals.
    a = np.radians(30.0)
    n = np.array([0.0, np.sin(a), np.cos(a)])
    on_face = ridge + 0.03 * np.array([0.0, np.cos(a), -np.sin(a)])
    assert touch(depth, mask, on_face, -n)
    # 8 mm down the face, the lip crosses the ridge: the cup's face touches the ridge first.
    near_ridge = ridge + 0.008 * np.array([0.0, np.cos(a), -np.sin(a)])
    assert not touch(depth, mask, near_ridge, -n)


@pytest.mark.parametrize("radius, seals", [(0.040, True), (0.022, False)])
def test_on_a_curved_top_the_lip_must_reach_the_surface_within_its_compliance(radius, seals):
    # The lip's circle, level at the crest, lies sqrt(R² + ρ²) − R from the cylinder where it
    # crosses it: 3.5 mm for R = 40 mm, 5.9 mm for R = 22 mm (ρ = 17.1 mm, 5 mm allowed).
    axis_point = np.array([0.5, 0.0, 0.03])
    depth, hits = cylinder_depth(axis_point, radius)
    mask = np.isfinite(depth) & (np.abs(hits[..., 0] - 0.5) < 0.08)
    crest = axis_point + [0.0, 0.0, radius]
    assert touch(depth, mask, crest, [0, 0, -1]) is seals


def test_met_straight_down_off_its_crest_a_bottle_holds_the_cup_on_its_crest():
    # A cylinder of R = 40 mm, the cup's axis over a point 5 mm (7.2°) round from the crest.
    # Along that point's normal the lip's circle lies 3.5 mm off the surface and seals. Straight
    # down, the rigid face rests on the crest, and the lip's circle, level there and centred
    # 5 mm off it, reaches 22.1 mm across: 6.7 mm above the surface, past its 5 mm.
    axis_point = np.array([0.5, 0.0, 0.03])
    radius = 0.040
    depth, hits = cylinder_depth(axis_point, radius)
    mask = np.isfinite(depth) & (np.abs(hits[..., 0] - 0.5) < 0.08)
    a = 0.005 / radius
    normal = np.array([0.0, np.sin(a), np.cos(a)])
    off_crest = axis_point + radius * normal
    assert touch(depth, mask, off_crest, -normal)
    assert not touch(depth, mask, off_crest, [0, 0, -1])


def test_a_heavy_object_is_held_near_its_centroid_or_not_at_all():
    # A 12 × 12 cm level top whose middle the cup must avoid (4 cm): the next place lies about
    # 4 cm from the centroid. The cup may take 0.285 N·m of the weight there: a 0.1 kg object
    # may hang 29 cm off, a 0.9 kg one 3.2 cm, so that place is for the light one only.
    p0 = np.array([0.5, 0.0, 0.05])
    depth, hits = plane_depth(p0, [0.0, 0.0, 1.0])
    mask = (np.abs(hits[..., 0] - 0.5) < 0.06) & (np.abs(hits[..., 1]) < 0.06)
    params = SuctionParams(weight_moment_nm=0.285)
    centre = find_suction_point(depth, K, POSE, mask, params=params, mass_kg=0.9)
    assert centre is not None and np.linalg.norm(centre.position - p0) < 0.004
    avoid = (centre.pixel, 0.04 * K[0, 0] / float(depth[centre.pixel]))
    light = find_suction_point(depth, K, POSE, mask, params=params, avoid=avoid, mass_kg=0.1)
    assert light is not None and 0.035 < np.linalg.norm(light.position[:2] - p0[:2]) < 0.05
    assert find_suction_point(depth, K, POSE, mask, params=params, avoid=avoid,
                              mass_kg=0.9) is None
    # without the moment, or without the mass, the weight sets no bound
    assert find_suction_point(depth, K, POSE, mask, avoid=avoid, mass_kg=0.9) is not None
    assert find_suction_point(depth, K, POSE, mask, params=params, avoid=avoid) is not None


def test_the_search_leaves_a_ridge_for_a_face_the_lip_can_lie_on():
    # Under the centroid of a symmetric roof lies its ridge, where the cup would rest on the
    # ridge line (the test above): the search moves down one face, far enough for the lip's
    # circle, in that face's plane, to pass over the ridge by no more than its compliance allows
    # (5 mm above the other face, falling at 60° to this one: 5.8 mm past the ridge).
    depth, hits = roof_depth(0.06, 30.0)
    mask = (np.abs(hits[..., 0] - 0.5) < 0.06) & (np.abs(hits[..., 1]) < 0.06)
    sp = find_suction_point(depth, K, POSE, mask, params=ARM_CUP)
    assert sp is not None and sp.quality > 0.0 and sp.touch_seals
    down_slope = abs(sp.position[1]) / np.cos(np.radians(30.0))
    assert down_slope > 0.0171 - 0.0058
    assert sp.tilt_deg > 15.0  # the normal of a face, not the ridge's level average


def test_the_edge_distance_of_a_window_agrees_with_the_whole_image_on_the_lip_fitting():
    # Random blobs and depth steps; at random pixels, whether the distance reaches a need is the
    # same read from a window CHAMFER_MIN_STEP-wide about the pixel as from the whole image.
    rng = np.random.default_rng(3)
    for _ in range(20):
        h, w = rng.integers(40, 90, size=2)
        member = rng.random((h, w)) < 0.97
        member[rng.integers(0, h, 5)[:, None], :] &= rng.random(w) < 0.5
        d = (0.7 + 0.004 * (rng.random((h, w)) < 0.02)).astype(np.float32)
        full = _edge_distance_px(d, member, (0, h, 0, w))
        for _ in range(30):
            r, c = rng.integers(0, h), rng.integers(0, w)
            need = np.float32(rng.uniform(1.0, 12.0))
            half = int(np.ceil(need / CHAMFER_MIN_STEP)) + 1
            box = (max(r - half, 0), min(r + half + 1, h), max(c - half, 0), min(c + half + 1, w))
            window = _edge_distance_px(d, member, box)
            assert (window[r - box[0], c - box[2]] >= need) == (full[r, c] >= need)


@pytest.mark.parametrize("half_width", [0.015, 0.0175])
def test_on_a_face_narrower_than_the_cup_only_the_inner_lip_seals(half_width):
    # A box on its side: a strip 3 or 3.5 cm wide, 3 cm above the floor. The outer lip's circle
    # (1.9 cm radius) does not lie on it all round; the inner lip's (1.1 cm) does.
    from picker.cup import suction_params
    depth, hits = plane_depth(np.array([0.5, 0.0, 0.03]), np.array([0.0, 0.0, 1.0]))
    strip = (np.abs(hits[..., 0] - 0.5) < 0.06) & (np.abs(hits[..., 1]) < half_width)
    depth = depth.copy()
    depth[~strip] = 0.95
    large = find_suction_point(depth, K, POSE, strip, params=suction_params(cup="large"))
    small = find_suction_point(depth, K, POSE, strip, params=suction_params(cup="small"),
                               mass_kg=0.05)
    assert large.quality == 0.0 and not large.lip_on and large.cup == "large"
    assert small.quality > 0.0 and small.lip_on and small.cup == "small"
    inner = suction_params(cup="small")
    assert abs(small.position[1]) + inner.lip_radius_m <= half_width  # its circle on the strip


def test_the_inner_lip_lifts_only_what_half_its_force_holds():
    from motion.suction import SuctionSettings
    from picker.cup import suction_params
    s = SuctionSettings()
    small = suction_params(cup="small")
    force = s.max_force_n * (s.inner_radius_m / s.cup_radius_m) ** 2  # same pressure
    assert small.max_mass_kg == pytest.approx(0.5 * force / 9.81)
    assert suction_params(cup="large").max_mass_kg is None
    assert small.cup_radius_m == s.cup_radius_m  # the whole face keeps clear of the walls
    depth, hits = plane_depth(np.array([0.5, 0.0, 0.03]), np.array([0.0, 0.0, 1.0]))
    top = (np.abs(hits[..., 0] - 0.5) < 0.06) & (np.abs(hits[..., 1]) < 0.0125)
    assert find_suction_point(depth, K, POSE, top, params=small, mass_kg=0.6) is None


@pytest.mark.parametrize("cup, tolerant", [("large", False), ("small", True)])
def test_on_a_curved_top_only_the_inner_lip_survives_a_cup_landing_5_mm_off(cup, tolerant):
    # A cylinder of R = 37 mm (the tennis-ball can on its side), met straight down at its crest:
    # both lips seal there. Landing 5 mm across from it, the face rests on the crest and the
    # outer lip's circle (17.1 mm) reaches 22.1 mm across, 7.3 mm above the surface: past its
    # 5 mm. The inner lip's (9.9 mm, 14.9 mm across) lies 3.1 mm above it and seals.
    from picker.cup import suction_params
    from picker.suction_point import SuctionPoint, seals_off_centre
    params = suction_params(cup=cup)
    axis_point, radius = np.array([0.5, 0.0, 0.03]), 0.037
    depth, hits = cylinder_depth(axis_point, radius)
    mask = np.isfinite(depth) & (np.abs(hits[..., 0] - 0.5) < 0.08)
    crest = axis_point + [0.0, 0.0, radius]
    down = np.array([0.0, 0.0, -1.0])
    pixel, _ = project_point(crest, K, POSE)
    assert first_touch_seals(depth, K, POSE, mask, crest, down, pixel, params)
    sp = SuctionPoint(crest, -down, down, pixel, 1.0, 0.001, 1.0, 100, cup=cup)
    assert seals_off_centre(depth, K, POSE, mask, sp, params, 0.005) is tolerant
    assert seals_off_centre(depth, K, POSE, mask, sp, params, 0.0005)  # a hair off: both do
