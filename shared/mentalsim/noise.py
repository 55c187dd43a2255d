"""Injected noise of one planning repetition (Sections 4.4-4.5, 6.2.3).

The same calls in fresh pybullet clients give bitwise identical results, so the spread that
makes preference patterns visible has to be injected on purpose: perception noise on the object
poses, noise on the grasp point and the planner's choice of grasp, noise on friction, and the
stochastic success of motion planning near the reach limit. :class:`Noise` holds the sizes;
:class:`NoiseDraw` is one realisation of them, made from a ``numpy.random.Generator`` handed in
by the caller.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial.transform import Rotation

from mentalsim.scene import Scene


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


def _key(name: str) -> int:
    """A stable integer for a name (Python's ``hash`` of a str changes between processes)."""
    return int.from_bytes(hashlib.blake2b(name.encode(), digest_size=8).digest(), "little")


@dataclass(frozen=True)
class NoiseDraw:
    """One realisation of the injected noise: what one repetition or one execution meets.

    Each random quantity is drawn from its own stream, keyed by what it belongs to (the
    scene's perception, one object's n-th grasp attempt) and never by when it is asked for.
    A plan and an execution of the same order under the same draw therefore meet the same
    noise node by node, whichever branches the search tried in between.
    """

    noise: Noise
    entropy: tuple[int, ...]

    @classmethod
    def from_rng(cls, rng: np.random.Generator, noise: Noise) -> NoiseDraw:
        """The draw that ``rng`` in its current state stands for (advances ``rng``)."""
        return cls(noise, tuple(int(x) for x in rng.integers(0, 2**63, size=2)))

    def _stream(self, *key: int) -> np.random.Generator:
        return np.random.default_rng(np.random.SeedSequence([*self.entropy, *key]))

    def perceive(self, scene: Scene) -> tuple[Scene, dict[str, float]]:
        """The scene as this draw's perception sees it, and each object's noisy friction."""
        noise = self.noise
        if noise.position == 0 and noise.rotation == 0 and noise.friction == 0:
            return scene, {}
        rng = self._stream(0)
        objects, friction = [], {}
        for o in scene.objects:
            position = np.asarray(o.position) + rng.normal(0.0, noise.position, 3)
            turn = Rotation.from_rotvec(rng.normal(0.0, noise.rotation, 3))
            orientation = (turn * Rotation.from_quat(o.orientation)).as_quat()
            objects.append(o.with_pose(position, orientation))
            friction[o.id] = o.type.friction * float(np.exp(rng.normal(0.0, noise.friction)))
        return Scene(scene.scenario, tuple(objects)), friction

    def grasp_rng(self, object_id: str, attempt: int) -> np.random.Generator:
        """The stream of grasp and motion-planning noise of one grasp attempt on an object."""
        return self._stream(1, _key(object_id), attempt)

    def search_rng(self) -> np.random.Generator:
        """The stream that orders the search tree's alternatives (ties split evenly)."""
        return self._stream(2)
