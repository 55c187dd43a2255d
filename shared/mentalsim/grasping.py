"""Robot control abstraction (Section 2.1.2): grasp configurations and whether a plan exists.

Grasps lie on the object's principal axes at a fixed approach offset, whatever the object, so a
new object type needs no grasp engineering. Motion planning itself is abstracted away (Section
6.1.4): a grasp is *plannable* when its pre-grasp point, on the grasp face's normal, is in free
space (not inside the static environment) and within the arm's reach; the arm then reaches the
pre-grasp pose around whatever is in the way, as a motion planner would, and only the straight
approach along the normal is simulated. Near the edge of the reach the stochastic motion planner
of the original sometimes fails; with planner noise on, success there is drawn with a logistic
probability, which is what makes a right-handed robot prefer objects on its right (Section 4.4).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from mentalsim.catalogue import Shape
from mentalsim.noise import Noise
from mentalsim.scenarios import Scenario

APPROACH_OFFSET = 0.10  # metres from the grasp point, along the normal (docs/facts.md#the-shelf)
_MIN_FACING = 0.2  # cosine: faces turned further away from the robot are not grasped
_FREE_MARGIN = 0.01  # metres a pre-grasp point must stay clear of static geometry
_REACH_SOFTNESS = 0.03  # metres: width of the planner's success fall-off at the reach limit


@dataclass(frozen=True)
class Grasp:
    """A grasp: the contact point on a face, the face's outward normal and the pre-grasp point."""

    point: np.ndarray  # (3,) world
    normal: (
        np.ndarray
    )  # (3,) outward unit normal of the grasped face; the gripper moves along -normal
    pregrasp: np.ndarray  # (3,) point + APPROACH_OFFSET * normal


def _in_static(scenario: Scenario, point: np.ndarray) -> bool:
    for box in scenario.statics:
        if np.all(np.abs(point - box.centre) <= np.asarray(box.half_extents) + _FREE_MARGIN):
            return True
    return False


def grasp_candidates(
    shape: Shape,
    position: np.ndarray,
    orientation: np.ndarray,
    scenario: Scenario,
    rng: np.random.Generator,
    noise: Noise,
) -> list[Grasp]:
    """The plannable grasps of an object at a pose, most preferred first (may be empty).

    Faces are ranked by how squarely they face the robot (``scenario.access``), with the
    planner's choice noise added to that score. Which of them is carried out also depends on
    the other objects: :meth:`mentalsim.simulation.Physics.choose_grasp` checks the approach.
    """
    rotation = Rotation.from_quat(orientation)
    axes = shape.principal_axes()
    normals = rotation.apply(axes)
    score = normals @ np.asarray(scenario.access)
    if noise.grasp_choice > 0:
        score = score + rng.normal(0.0, noise.grasp_choice, size=len(score))
    candidates = []
    for index in np.argsort(-score, kind="stable"):
        if score[index] < _MIN_FACING:
            break
        normal = normals[index]
        point = np.asarray(position) + normal * shape.half_extent_along(axes[index])
        if noise.grasp > 0:
            lateral = rng.normal(0.0, noise.grasp, size=3)
            point = point + lateral - normal * (lateral @ normal)
        pregrasp = point + APPROACH_OFFSET * normal
        if _in_static(scenario, pregrasp):
            continue
        distance = float(np.linalg.norm(pregrasp - np.asarray(scenario.shoulder)))
        if noise.planner:
            p_success = 1.0 / (1.0 + np.exp((distance - scenario.reach) / _REACH_SOFTNESS))
            if rng.random() >= p_success:
                continue
        elif distance > scenario.reach:
            continue
        candidates.append(Grasp(point, normal, pregrasp))
    return candidates
