"""The cup as the planner sees it: its searches for suction points and its pushes, sized for the
lips and the holding force of the arm's cup (`motion.cups`). No simulator here: a planner
reading files (`picker.plan`) sizes its searches by the same settings as the robot."""
from __future__ import annotations

from dataclasses import replace

from motion.cups import LARGE, SuctionSettings
from motion.planner import ArmSettings
from picker.push import PushParams
from picker.suction_point import STEEP_MAX_TILT_DEG, SuctionParams
from scenes.catalog import GRAVITY_M_S2


def suction_params(settings: SuctionSettings | None = None, steep: bool = False,
                   arm: ArmSettings | None = None, cup: str = LARGE) -> SuctionParams:
    """The suction-point search sized for one lip of the arm's cup (`motion.suction.CUPS`); with
    `steep`, surfaces too steep for the usual cone of approaches are met on a wider one
    (STEEP_MAX_TILT_DEG). The cup's whole face, whatever lip seals, must stay clear of the
    walls and of what stands around."""
    whole = settings or SuctionSettings()
    s = whole.zone(cup)
    # The transfer is slowed until a held object's swing takes at most the arm's inertial share
    # of the cup's peel moment; the rest is left to its weight, hanging off the grasp.
    share = (arm or ArmSettings()).inertial_moment_share
    weight_moment = None if s.max_moment_nm is None else (1.0 - share) * s.max_moment_nm
    # At the suction point the whole of the cup's face must find the surface (`lip_radius_m`):
    # the simulated lip is checked about the point where the cup first touches, which may lie
    # off its axis, up to its rim. Where that first touch is found (`first_touch_seals`), the
    # lip's own circle is checked (`touch_lip_radius_m`).
    # The inner lip lifts only what weighs at most half its force: the rest is the lift's
    # acceleration and the margin of a seal on a narrow face.
    max_mass = None if cup == LARGE else 0.5 * s.max_force_n / GRAVITY_M_S2
    params = SuctionParams(cup_radius_m=whole.cup_radius_m, seal_max_tilt_deg=s.max_tilt_deg,
                           lip_radius_m=s.lip_radius_m or s.cup_radius_m, lip_gap_m=s.lip_gap_m,
                           touch_lip_radius_m=s.lip_circle_m,
                           weight_moment_nm=weight_moment, cup=cup, max_mass_kg=max_mass)
    return replace(params, steep_max_tilt_deg=STEEP_MAX_TILT_DEG) if steep else params


def push_params(settings: SuctionSettings | None = None) -> PushParams:
    """Pushes sized for the arm's cup."""
    return PushParams(cup_radius_m=(settings or SuctionSettings()).cup_radius_m)
