"""Injected noise of one planning repetition (Sections 4.4-4.5, 6.2.3).

The same calls in fresh pybullet clients give bitwise identical results, so the spread that
makes preference patterns visible has to be injected on purpose: perception noise on the object
poses, noise on the grasp point and the planner's choice of grasp, noise on friction, and the
stochastic success of motion planning near the reach limit. All sampling goes through a
``numpy.random.Generator`` handed in by the caller.
"""

from __future__ import annotations

from dataclasses import dataclass, replace


@dataclass(frozen=True)
class Noise:
    """Standard deviations of the injected noise."""

    position: float = 0.002  # metres, perception noise per axis
    rotation: float = 0.01  # radians, perception noise per axis
    grasp: float = 0.005  # metres, grasp point offset within the face
    grasp_choice: float = 0.1  # noise on the facing score that ranks grasp faces
    friction: float = 0.1  # log-normal sigma of each object's friction coefficient
    planner: bool = True  # stochastic motion planning success near the reach limit
    shuffle: bool = True  # the tree tries alternatives in random order, so ties split evenly

    def scaled(self, factor: float) -> Noise:
        """The same noise with every standard deviation multiplied by ``factor`` (0 = none)."""
        return replace(
            self,
            position=self.position * factor,
            rotation=self.rotation * factor,
            grasp=self.grasp * factor,
            grasp_choice=self.grasp_choice * factor,
            friction=self.friction * factor,
            planner=self.planner and factor > 0,
            shuffle=self.shuffle and factor > 0,
        )


#: No noise at all: the nominal, fully deterministic plan.
NOISELESS = Noise().scaled(0.0)
