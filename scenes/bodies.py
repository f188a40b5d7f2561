"""pybullet bodies of catalog objects: primitives for collision, our textured meshes for looks."""
from __future__ import annotations

import pybullet as pb

from scenes.assets import AssetDir
from scenes.catalog import ObjectSpec

LATERAL_FRICTION = 0.5
ROLLING_FRICTION = 0.002  # keeps cylinders from rolling for ever on a flat floor
SPINNING_FRICTION = 0.002


def _collision_shape(client: int, spec: ObjectSpec) -> int:
    kinds, kwargs = [], {"halfExtents": [], "radii": [], "lengths": [],
                         "collisionFramePositions": [], "collisionFrameOrientations": []}
    for part in spec.parts:
        if part.kind == "box":
            kinds.append(pb.GEOM_BOX)
            kwargs["halfExtents"].append([s / 2 for s in part.size])
            kwargs["radii"].append(0.0)
            kwargs["lengths"].append(0.0)
        else:
            kinds.append(pb.GEOM_CYLINDER)
            kwargs["halfExtents"].append([0.0, 0.0, 0.0])
            kwargs["radii"].append(part.size[0])
            kwargs["lengths"].append(part.size[1])
        kwargs["collisionFramePositions"].append(list(part.offset))
        kwargs["collisionFrameOrientations"].append(pb.getQuaternionFromEuler(part.rpy))
    return pb.createCollisionShapeArray(kinds, physicsClientId=client, **kwargs)


def create_object_body(client: int, spec: ObjectSpec, assets: AssetDir,
                       position=(0.0, 0.0, -10.0), orientation=(0.0, 0.0, 0.0, 1.0),
                       dynamic: bool = True) -> int:
    """A body of `spec`. `dynamic=False` gives a massless, collision-free visual copy (for
    rendering an object alone)."""
    visual = pb.createVisualShape(pb.GEOM_MESH, fileName=assets.mesh(spec),
                                  physicsClientId=client)
    collision = _collision_shape(client, spec) if dynamic else -1
    body = pb.createMultiBody(spec.mass_kg if dynamic else 0.0, collision, visual,
                              basePosition=list(position), baseOrientation=list(orientation),
                              physicsClientId=client)
    tex = pb.loadTexture(assets.texture(spec), physicsClientId=client)
    pb.changeVisualShape(body, -1, textureUniqueId=tex, rgbaColor=[1, 1, 1, 1],
                         physicsClientId=client)
    if dynamic:
        pb.changeDynamics(body, -1, lateralFriction=LATERAL_FRICTION,
                          rollingFriction=ROLLING_FRICTION, spinningFriction=SPINNING_FRICTION,
                          physicsClientId=client)
    return body
