"""One look at the bin, as the planner sees it: the frame, the instances kept, their relations,
and the suction points and approaches on them, each searched once.

A `Look` is planner-side only (the camera's frame and the segmenter's instances); the task loop
(`picker.episode.Episode`) makes one per frame and decides on it.
"""
from __future__ import annotations

from typing import Callable, Mapping

import numpy as np

from picker.contacts import rises_above
from picker.occlusion import OcclusionGraph
from picker.suction_point import (FLAT_PATCH_RMS_M, BinGeometry, SuctionParams, SuctionPoint,
                                  approach_variants, find_suction_point, first_touch_seals,
                                  project_point, seals_off_centre, surface_mask)
from scenes.catalog import by_id
from scenes.observation import backproject_pixels

ELSEWHERE_RADIUS_M = 0.04  # a second suction point on an object lies at least this far from a
# first one the arm could not plan at, or from where the cup last failed to seal on it
# How far the cup may land from where the camera puts a point (the error of a hand-eye
# calibration) and still seal there: on a curved top (a bottle on its side) the outer lip seals
# only within a few millimetres of the crest, the inner lip further.
CALIBRATION_TOLERANCE_M = 0.005


def pile_top_z(depth: np.ndarray, K: np.ndarray, cam_pose: np.ndarray, geo: BinGeometry,
               step: int = 4) -> float:
    """The height of the highest point seen over the bin's floor (m), from every `step`-th
    pixel's depth; the walls' inner faces (within 5 mm of them) are left out."""
    v, u = np.indices(depth.shape)[:, ::step, ::step].reshape(2, -1)
    pts = backproject_pixels(depth, K, cam_pose, v, u)
    pts = pts[np.isfinite(pts).all(axis=1)]
    inside = geo.clearance_xy(pts[:, :2]) > 0.005
    return float(max(pts[inside, 2].max(initial=geo.floor_z), geo.floor_z))


class Look:
    """The planner's view of one frame. `unsealed_at`: label -> where the cup last touched that
    object without sealing (world, m); a new point on it is sought elsewhere when it can be."""

    def __init__(self, obs, detected: list, instances: list, graph: OcclusionGraph, spec,
                 bin_geometry: BinGeometry, unsealed_at: Mapping[int, np.ndarray]):
        self.obs, self.detected, self.instances, self.graph = obs, detected, instances, graph
        self.spec, self.bin_geometry, self.unsealed_at = spec, bin_geometry, unsealed_at
        self.suction_of = self.suction_points(spec.suction)
        self.steep_suction_of = (self.suction_points(spec.steep_suction)
                                 if spec.steep_suction is not None else None)
        self._raised: dict[int, bool] = {}
        self._pile_top_z: float | None = None

    @property
    def pile_top_z(self) -> float:
        """What an arm moving over the pile must clear (`pile_top_z`)."""
        if self._pile_top_z is None:
            obs = self.obs
            self._pile_top_z = pile_top_z(obs.depth, obs.K, obs.cam_pose, self.bin_geometry)
        return self._pile_top_z

    def label_of(self, i: int) -> int:
        return self.instances[i].label

    def mass_kg(self, i: int) -> float:
        """The catalog's mass of instance i's class: how far off its centroid it may hang."""
        return by_id(self.instances[i].label).mass_kg

    def point_away(self, i: int, pixel: tuple[int, int], depth_m: float,
                   params: SuctionParams | None = None) -> SuctionPoint | None:
        """A suction point on instance i at least ELSEWHERE_RADIUS_M from `pixel`."""
        obs = self.obs
        radius_px = ELSEWHERE_RADIUS_M * obs.K[0, 0] / depth_m
        return find_suction_point(obs.depth, obs.K, obs.cam_pose, self.instances[i].visible,
                                  self.bin_geometry, params or self.spec.suction,
                                  avoid=(pixel, radius_px), mass_kg=self.mass_kg(i))

    def lip_point(self, i: int, params: SuctionParams) -> SuctionPoint | None:
        """Instance i's suction point for one lip, away from where the cup last failed to seal
        on it when the object offers a place there that can seal."""
        obs = self.obs
        failed_place = self.unsealed_at.get(self.instances[i].label)
        seen = None if failed_place is None else project_point(failed_place, obs.K, obs.cam_pose)
        sp = None if seen is None else self.point_away(i, *seen, params)
        return (sp if sp is not None and sp.quality > 0.0 else
                find_suction_point(obs.depth, obs.K, obs.cam_pose, self.instances[i].visible,
                                   self.bin_geometry, params, mass_kg=self.mass_kg(i)))

    def suction_points(self, params: SuctionParams) -> Callable[[int], SuctionPoint | None]:
        """Instance index -> its suction point (searched once): for the cup's outer lip, or,
        where that cannot seal (a face narrower than the cup), for its inner lip."""
        cache: dict[int, SuctionPoint | None] = {}

        def suction_of(i: int) -> SuctionPoint | None:
            if i not in cache:
                sp = self.lip_point(i, params)
                inner = self.spec.inner_of(params)
                if inner is not None and (sp is None or sp.quality <= 0.0
                                          or not self.tolerant(i, sp, params)):
                    small = self.lip_point(i, inner)
                    if small is not None and small.quality > 0.0 and (
                            sp is None or sp.quality <= 0.0 or self.tolerant(i, small, inner)):
                        sp = small
                cache[i] = sp
            return cache[i]
        return suction_of

    def tolerant(self, i: int, sp: SuctionPoint, params: SuctionParams) -> bool:
        """Whether the seal at `sp` survives a cup landing CALIBRATION_TOLERANCE_M off it
        (`seals_off_centre`); a flat patch under the cup, which does, is not checked."""
        if sp.flatness_rms_m <= FLAT_PATCH_RMS_M:
            return True
        obs = self.obs
        member = surface_mask(self.instances[i].visible, obs.depth, params)
        return seals_off_centre(obs.depth, obs.K, obs.cam_pose, member, sp, params,
                                CALIBRATION_TOLERANCE_M)

    def quality(self, i: int) -> float:
        """The seal quality of instance i's suction point; -1 without one."""
        sp = self.suction_of(i)
        return -1.0 if sp is None else sp.quality

    def raised(self, i: int) -> bool:
        """Does instance i rise above what lies around it (`picker.contacts.rises_above`)?"""
        if i not in self._raised:
            obs = self.obs
            self._raised[i] = rises_above(i, self.instances, obs.depth, obs.K, obs.cam_pose)
        return self._raised[i]

    def elsewhere(self, i: int, sp: SuctionPoint,
                  params: SuctionParams | None = None) -> SuctionPoint | None:
        """Another suction point on instance i, away from `sp`, for the lip `sp` is for."""
        params = params or self.spec.suction
        return self.point_away(i, sp.pixel, float(self.obs.depth[sp.pixel]),
                               self.spec.lip_params(params, sp.cup))

    def variants(self, params: SuctionParams) -> Callable[[int, SuctionPoint], list[np.ndarray]]:
        """The approaches to try at instance i's suction point: its own, then the less tilted
        one when the cup, coming that way, would also seal where it first touches."""
        obs = self.obs

        def of(i: int, sp: SuctionPoint) -> list[np.ndarray]:
            lip = self.spec.lip_params(params, sp.cup)
            first, *others = approach_variants(sp, lip.seal_max_tilt_deg)
            if not others:
                return [first]
            member = surface_mask(self.instances[i].visible, obs.depth, lip)
            return [first, *(a for a in others if first_touch_seals(
                obs.depth, obs.K, obs.cam_pose, member, sp.position, a, sp.pixel, lip))]
        return of
