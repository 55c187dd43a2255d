"""Visibility of the objects from the robot's sensor (Section 4.3.2, Eq. 4.1, Fig. 8).

The scenario's :class:`~mentalsim.scenarios.Camera` takes one depth and segmentation image of
the scene (pybullet's tiny renderer). Each object's pixels are back-projected to its 2.5-D
point cloud C(o), and its visibility ratio is (Eq. 4.1)

    r_vis(o) = V(H(C(o))) / V(H(M(o))),

the volume of the convex hull of the visible points over that of the object's model M(o).
Fewer than 4 visible points give r_vis = 0; a flat cloud (one face seen head-on) gives the
near-zero volume of a joggled hull (qhull ``QJ``).

r_vis depends strongly on the object's shape through self-occlusion, so the feature is the
*visibility score* rho_vis: the density at r_vis of a Gaussian mixture fitted, per object type
and scenario, to r_vis of random single-object placements (paper: 10,000; here
``DEFAULT_PLACEMENTS``). Each placement drops the object with a uniformly random orientation at
a uniformly random (x, y) of the scenario's spawn region onto the floor and lets it settle;
placements that leave the workspace or that the camera does not see (r_vis = 0: the perception
would not have found the object) are drawn again. The number of components (1..5) and the
covariance type are chosen by the Bayesian information criterion.

Calibrations are JSON (:class:`VisibilityCalibration`), never pickles: shipped for the built-in
scenarios in ``mentalsim/data/visibility/<scenario>.json`` and computed on demand for any other
scenario or object type, cached in ``$MENTALSIM_CACHE/visibility`` (default ``var/visibility``);
an entry serves a type by its geometry (:func:`type_key`), never by its name alone.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import re
import time
import zlib
from dataclasses import asdict, dataclass, field
from functools import cached_property, lru_cache
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import ConvexHull, QhullError
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from mentalsim.catalogue import BUILTIN_TYPES, ObjectType
from mentalsim.errors import CalibrationError, SceneError, read_json
from mentalsim.scenarios import BUILTIN_SCENARIOS, Camera, Scenario, load_scenario
from mentalsim.scene import Scene, SceneObject, check_in_workspace
from mentalsim.simulation import Physics

log = logging.getLogger("mentalsim.visibility")

DEFAULT_PLACEMENTS = 2000  # random placements per object type (paper: 10,000)
MIN_PLACEMENTS = 10  # fewer cannot be fitted meaningfully
COMPONENTS = (1, 2, 3, 4, 5)  # mixture sizes tried
COVARIANCE_TYPES = ("full", "tied", "diag", "spherical")  # sklearn's, tried in this order
FORMAT = "mentalsim.visibility/1"
CACHE_ENV = "MENTALSIM_CACHE"  # directory of computed data; its visibility/ holds calibrations
_DROP_GAP = 0.002  # metres between the floor and a placed object's lowest point
_PLACEMENT_SETTLE = 2.0  # seconds a placement may take to come to rest
_DRAWS_PER_PLACEMENT = 5  # draws allowed per requested placement before giving up
_MAX_ITERATIONS = 500  # EM iterations of one mixture fit
_VARIANCE_FLOOR = 1e-4  # added to every variance: sigma >= 0.01, about r_vis's resolution


# -- the image ------------------------------------------------------------------------------


def view_matrix(camera: Camera) -> np.ndarray:
    """The camera's OpenGL view matrix (gluLookAt, up +z), row-major, shape (4, 4)."""
    eye, target = np.asarray(camera.position, float), np.asarray(camera.target, float)
    forward = (target - eye) / np.linalg.norm(target - eye)
    up = np.array([0.0, 0.0, 1.0]) if abs(forward[2]) < 0.999 else np.array([1.0, 0.0, 0.0])
    side = np.cross(forward, up)
    side /= np.linalg.norm(side)
    up = np.cross(side, forward)
    matrix = np.eye(4)
    matrix[0, :3], matrix[1, :3], matrix[2, :3] = side, up, -forward
    matrix[:3, 3] = -matrix[:3, :3] @ eye
    return matrix


def projection_matrix(camera: Camera) -> np.ndarray:
    """The camera's OpenGL perspective projection (gluPerspective), row-major, shape (4, 4)."""
    f = 1.0 / math.tan(math.radians(camera.fov) / 2)
    near, far = camera.near, camera.far
    matrix = np.zeros((4, 4))
    matrix[0, 0] = f * camera.height / camera.width
    matrix[1, 1] = f
    matrix[2, 2] = (far + near) / (near - far)
    matrix[2, 3] = 2 * far * near / (near - far)
    matrix[3, 2] = -1.0
    return matrix


@lru_cache(maxsize=16)
def _matrices(camera: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    view, projection = view_matrix(camera), projection_matrix(camera)
    return view, projection, np.linalg.inv(projection @ view)


def visible_points(physics: Physics, camera: Camera) -> list[np.ndarray]:
    """Each object's visible 2.5-D point cloud C(o) (world frame, metres).

    Returns one array of shape (k_i, 3) per object of ``physics.scene.objects``, in that order;
    one point per pixel where the camera sees the object, back-projected through the depth
    buffer. The tiny renderer samples pixel (row, col) at the image point (col, row + 1) from
    the top-left corner (measured: the points then lie on the bodies' surfaces to 0.1 mm).
    """
    view, projection, unproject = _matrices(camera)
    top, left, height, width = _window(physics, camera)
    window = _cropped(projection, camera, top, left, height, width)
    depth, labels = physics.render(view, window, width, height)
    rows, cols = np.nonzero(labels >= 0)
    depth, labels = depth[rows, cols], labels[rows, cols]
    rows, cols = rows + top, cols + left
    ndc = np.column_stack(
        [
            2 * cols / camera.width - 1,
            1 - 2 * (rows + 1) / camera.height,
            2 * depth - 1,
            np.ones(len(rows)),
        ]
    )
    homogeneous = ndc @ unproject.T
    points = homogeneous[:, :3] / homogeneous[:, 3:]
    return [points[labels == i] for i in range(len(physics.scene.objects))]


_WINDOW_MARGIN = 2  # pixels around the objects' projected bounding boxes
_CORNERS = np.array([(i, j, k) for i in (0, 1) for j in (0, 1) for k in (0, 1)])


def _window(physics: Physics, camera: Camera) -> tuple[int, int, int, int]:
    """(top, left, height, width) of the part of the image where objects can be seen: their
    bounding boxes' corners in pixels with a margin (the whole image if one lies behind the
    camera)."""
    view, projection, _ = _matrices(camera)
    boxes = np.array([physics.aabb(o.id) for o in physics.scene.objects])  # (n, 2, 3)
    corners = boxes[:, _CORNERS, np.arange(3)].reshape(-1, 3)  # (8n, 3)
    clip = np.column_stack([corners, np.ones(len(corners))]) @ (projection @ view).T
    if np.any(clip[:, 3] <= camera.near):
        return 0, 0, camera.height, camera.width
    ndc = clip[:, :2] / clip[:, 3:]
    cols = (ndc[:, 0] + 1) * camera.width / 2  # the sampling of :func:`visible_points`
    rows = (1 - ndc[:, 1]) * camera.height / 2 - 1
    left = int(np.clip(np.floor(cols.min()) - _WINDOW_MARGIN, 0, camera.width - 1))
    right = int(np.clip(np.ceil(cols.max()) + _WINDOW_MARGIN, left, camera.width - 1))
    top = int(np.clip(np.floor(rows.min()) - _WINDOW_MARGIN, 0, camera.height - 1))
    bottom = int(np.clip(np.ceil(rows.max()) + _WINDOW_MARGIN, top, camera.height - 1))
    return top, left, bottom - top + 1, right - left + 1


def _cropped(projection, camera: Camera, top: int, left: int, height: int, width: int):
    """The projection whose ``height`` x ``width`` image is the part of the camera's image
    from pixel (top, left): the same pixels, sampled at the same points."""
    ax, ay = camera.width / width, camera.height / height
    crop = np.eye(4)
    crop[0, 0], crop[0, 3] = ax, ax - 2 * left / width - 1
    crop[1, 1], crop[1, 3] = ay, 1 - ay + 2 * top / height
    return crop @ projection


def _hull_volume(points: np.ndarray) -> float:
    """Convex hull volume (m³); 0 for fewer than 4 points; joggled (QJ) if qhull fails."""
    if len(points) < 4:
        return 0.0
    try:
        return float(ConvexHull(points).volume)
    except QhullError:
        try:
            return float(ConvexHull(points, qhull_options="QJ").volume)
        except QhullError:
            return 0.0


@lru_cache(maxsize=64)
def _model_volume(object_type: ObjectType) -> float:
    return _hull_volume(object_type.shape.model_points())


def visibility_ratios(physics: Physics, camera: Camera) -> np.ndarray:
    """r_vis of every object of ``physics.scene.objects`` (Eq. 4.1), shape (n,)."""
    clouds = visible_points(physics, camera)
    return np.array(
        [
            _hull_volume(cloud) / _model_volume(o.type)
            for cloud, o in zip(clouds, physics.scene.objects, strict=True)
        ]
    )


# -- the mixture ----------------------------------------------------------------------------


@dataclass(frozen=True)
class GaussianMixtureDensity:
    """A fitted Gaussian mixture, as scikit-learn's ``GaussianMixture`` holds it.

    Attributes are sklearn's fitted arrays (``weights_``, ``means_``, ``covariances_``,
    ``precisions_cholesky_``) for its ``covariance_type``; :meth:`density` evaluates the
    mixture's probability density without sklearn.
    """

    covariance_type: str
    weights: np.ndarray  # (k,)
    means: np.ndarray  # (k, d)
    covariances: np.ndarray  # full (k, d, d), tied (d, d), diag (k, d), spherical (k,)
    precisions_cholesky: np.ndarray  # same shapes as covariances
    bic: float = float("nan")

    @classmethod
    def from_estimator(cls, estimator, bic: float = float("nan")) -> GaussianMixtureDensity:
        """From a fitted ``sklearn.mixture.GaussianMixture``."""
        return cls(
            estimator.covariance_type,
            np.array(estimator.weights_),
            np.array(estimator.means_),
            np.array(estimator.covariances_),
            np.array(estimator.precisions_cholesky_),
            float(bic),
        )

    @property
    def n_components(self) -> int:
        return len(self.weights)

    @cached_property
    def _terms(self) -> tuple[np.ndarray, np.ndarray]:
        """Each component's precision Cholesky factor as a (d, d) matrix, shape (k, d, d), and
        its log weight plus log normalising constant, shape (k,): computed once per mixture."""
        k, d = self.means.shape
        chol = self.precisions_cholesky
        if self.covariance_type == "full":
            factors = chol
        elif self.covariance_type == "tied":
            factors = np.broadcast_to(chol, (k, d, d))
        elif self.covariance_type == "diag":
            factors = chol[:, :, None] * np.eye(d)
        else:  # spherical
            factors = chol[:, None, None] * np.eye(d)
        log_det = np.log(np.diagonal(factors, axis1=1, axis2=2)).sum(axis=1)
        return factors, np.log(self.weights) + log_det - 0.5 * d * np.log(2 * np.pi)

    def log_density(self, x) -> np.ndarray:
        """Log probability density at ``x`` of shape (m, d) (or (m,) when d = 1), shape (m,)."""
        x = np.asarray(x, float)
        x = x.reshape(-1, self.means.shape[1]) if x.ndim < 2 else x
        factors, constants = self._terms
        y = np.einsum("mkd,kde->mke", x[:, None, :] - self.means[None, :, :], factors)
        log_gauss = constants - 0.5 * np.einsum("mkd,mkd->mk", y, y)  # (m, k)
        top = log_gauss.max(axis=1)  # logsumexp over the components, without scipy's overhead
        return top + np.log(np.exp(log_gauss - top[:, None]).sum(axis=1))

    def density(self, x) -> np.ndarray:
        """Probability density at ``x`` (see :meth:`log_density`), shape (m,)."""
        return np.exp(self.log_density(x))

    def to_dict(self) -> dict[str, Any]:
        return {
            "covariance_type": self.covariance_type,
            "n_components": self.n_components,
            "bic": self.bic,
            "weights": self.weights.tolist(),
            "means": self.means.tolist(),
            "covariances": self.covariances.tolist(),
            "precisions_cholesky": self.precisions_cholesky.tolist(),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "mixture") -> GaussianMixtureDensity:
        try:
            mixture = cls(
                str(data["covariance_type"]),
                np.array(data["weights"], float),
                np.array(data["means"], float),
                np.array(data["covariances"], float),
                np.array(data["precisions_cholesky"], float),
                float(data.get("bic", float("nan"))),
            )
        except (KeyError, TypeError, ValueError) as error:
            raise CalibrationError(f"{where} is not a Gaussian mixture: {error}") from error
        k = len(mixture.weights)
        d = mixture.means.shape[1] if mixture.means.ndim == 2 else 0
        shapes = {
            "full": (k, d, d),
            "tied": (d, d),
            "diag": (k, d),
            "spherical": (k,),
        }
        if (
            mixture.covariance_type not in shapes
            or k == 0
            or mixture.means.shape != (k, d)
            or mixture.precisions_cholesky.shape != shapes[mixture.covariance_type]
            or not np.all(np.isfinite(mixture.precisions_cholesky))
            or not np.isclose(mixture.weights.sum(), 1.0)
        ):
            raise CalibrationError(f"{where} is not a valid Gaussian mixture")
        return mixture


def fit_mixture(samples, rng: np.random.Generator) -> GaussianMixtureDensity:
    """The Gaussian mixture of least BIC over ``COMPONENTS`` x ``COVARIANCE_TYPES``.

    Parameters
    ----------
    samples : array-like of shape (m,)
        Observed values (r_vis), m >= 2.
    rng : numpy.random.Generator
        Seeds the EM initialisation (one seed for every candidate).
    """
    from sklearn.mixture import GaussianMixture

    x = np.asarray(samples, float).reshape(-1, 1)
    seed = int(rng.integers(2**31 - 1))
    best: tuple[float, Any] | None = None
    for n in COMPONENTS:
        if n > len(x) // 2:
            break
        for covariance_type in COVARIANCE_TYPES:
            estimator = GaussianMixture(
                n,
                covariance_type=covariance_type,
                reg_covar=_VARIANCE_FLOOR,
                max_iter=_MAX_ITERATIONS,
                random_state=seed,
            ).fit(x)
            bic = float(estimator.bic(x))
            if best is None or bic < best[0]:
                best = (bic, estimator)
    if best is None:
        raise CalibrationError(f"a mixture needs at least 2 samples, got {len(x)}")
    return GaussianMixtureDensity.from_estimator(best[1], best[0])


# -- calibration ----------------------------------------------------------------------------


@lru_cache(maxsize=64)
def scenario_key(scenario: Scenario) -> str:
    """Hash of everything of a scenario that r_vis depends on: camera, statics, workspace,
    spawn region and floor friction (not the robot's gripper or reach)."""
    data = {
        "camera": asdict(scenario.camera),
        "statics": [(s.centre, s.half_extents) for s in scenario.statics],
        "workspace": (scenario.workspace_lo, scenario.workspace_hi),
        "spawn": (scenario.spawn_lo, scenario.spawn_hi),
        "friction": scenario.static_friction,
    }
    return _digest(data)


@lru_cache(maxsize=256)
def type_key(object_type: ObjectType) -> str:
    """Hash of an object type's geometry and dynamics (not its name or description)."""
    shape = object_type.shape
    data = {
        "shape": (shape.kind, shape.size, shape.radius, shape.height, shape.vertices),
        "dynamics": (object_type.mass, object_type.friction, object_type.damping),
    }
    return _digest(data)


def _digest(data: Any) -> str:
    text = json.dumps(data, sort_keys=True, default=list)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class TypeCalibration:
    """The visibility calibration of one object type in one scenario."""

    type_key: str
    mixture: GaussianMixtureDensity
    placements: int  # placements fitted
    draws: int  # placements drawn (some left the workspace or were not seen)
    seed: int
    r_vis_mean: float
    r_vis_std: float
    seconds: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "type_key": self.type_key,
            "placements": self.placements,
            "draws": self.draws,
            "seed": self.seed,
            "r_vis_mean": self.r_vis_mean,
            "r_vis_std": self.r_vis_std,
            "seconds": self.seconds,
            "mixture": self.mixture.to_dict(),
        }

    @classmethod
    def from_dict(cls, data: Any, where: str) -> TypeCalibration:
        if not isinstance(data, dict):
            raise CalibrationError(f"{where} must be an object")
        try:
            return cls(
                str(data["type_key"]),
                GaussianMixtureDensity.from_dict(data["mixture"], f"{where}.mixture"),
                int(data["placements"]),
                int(data["draws"]),
                int(data["seed"]),
                float(data["r_vis_mean"]),
                float(data["r_vis_std"]),
                float(data["seconds"]),
            )
        except (KeyError, TypeError, ValueError) as error:
            if isinstance(error, CalibrationError):
                raise
            raise CalibrationError(f"{where} is incomplete: {error!r}") from error


@dataclass(frozen=True)
class VisibilityCalibration:
    """Visibility mixtures of object types in one scenario (the JSON calibration file)."""

    scenario: str  # scenario name
    scenario_key: str  # :func:`scenario_key` of the scenario it was made in
    camera: Camera
    types: dict[str, TypeCalibration] = field(default_factory=dict)

    def covers(self, object_type: ObjectType) -> bool:
        entry = self.types.get(object_type.name)
        return entry is not None and entry.type_key == type_key(object_type)

    def rho(self, object_type: ObjectType, r_vis: float) -> float:
        """The visibility score rho_vis of an object of this type with ratio ``r_vis``."""
        if not self.covers(object_type):
            raise CalibrationError(
                f"the {self.scenario} visibility calibration has no entry for object type "
                f"{object_type.name!r} (run mentalsim calibrate-visibility)"
            )
        return float(self.types[object_type.name].mixture.density([r_vis])[0])

    def merged(self, other: VisibilityCalibration) -> VisibilityCalibration:
        """This calibration with ``other``'s types added (``other`` wins on a name)."""
        if other.scenario_key != self.scenario_key:
            raise CalibrationError("cannot merge visibility calibrations of different scenarios")
        return VisibilityCalibration(
            self.scenario, self.scenario_key, self.camera, {**self.types, **other.types}
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "scenario": self.scenario,
            "scenario_key": self.scenario_key,
            "camera": asdict(self.camera),
            "types": {name: entry.to_dict() for name, entry in sorted(self.types.items())},
        }

    @classmethod
    def from_dict(cls, data: Any, where: str = "calibration") -> VisibilityCalibration:
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise CalibrationError(f"{where} is not a visibility calibration ({FORMAT})")
        try:
            camera = Camera(**data["camera"])
            types = {
                str(name): TypeCalibration.from_dict(entry, f"{where}.types.{name}")
                for name, entry in data["types"].items()
            }
            return cls(str(data["scenario"]), str(data["scenario_key"]), camera, types)
        except (KeyError, TypeError, AttributeError) as error:
            raise CalibrationError(f"{where} is incomplete: {error!r}") from error

    def save(self, path: str | Path) -> None:
        """Write the JSON file (atomically: a reader never sees half a file)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        temporary.write_text(json.dumps(self.to_dict(), indent=1) + "\n")
        os.replace(temporary, path)

    @classmethod
    def load(cls, path: str | Path) -> VisibilityCalibration:
        path = Path(path)
        return cls.from_dict(read_json(path, "calibration", CalibrationError), where=path.name)


def _placement(scenario: Scenario, object_type: ObjectType, rng: np.random.Generator):
    """A random pose just above the floor of the spawn region, uniformly random orientation."""
    lo, hi = np.asarray(scenario.spawn_lo), np.asarray(scenario.spawn_hi)
    orientation = Rotation.random(random_state=rng)
    lowest = orientation.apply(object_type.shape.model_points())[:, 2].min()
    position = np.append(rng.uniform(lo[:2], hi[:2]), scenario.floor_z - lowest + _DROP_GAP)
    return position, orientation.as_quat()


def visibility_samples(
    scenario: Scenario,
    object_type: ObjectType,
    placements: int,
    rng: np.random.Generator,
    *,
    progress: bool = False,
) -> tuple[np.ndarray, int]:
    """r_vis of ``placements`` random single-object placements; returns (r_vis, draws)."""
    obj = SceneObject("object", object_type, scenario.spawn_lo, (0.0, 0.0, 0.0, 1.0))
    samples: list[float] = []
    draws = 0
    bar = tqdm(total=placements, desc=f"{scenario.name}: {object_type.name}", disable=not progress)
    with Physics(Scene(scenario, (obj,)), validate=False) as physics, bar:
        while len(samples) < placements:
            if draws >= _DRAWS_PER_PLACEMENT * placements:
                raise CalibrationError(
                    f"only {len(samples)} of {draws} placements of {object_type.name!r} in "
                    f"{scenario.name} stayed in the workspace and in view of the camera"
                )
            draws += 1
            position, orientation = _placement(scenario, object_type, rng)
            physics.place("object", position, orientation)
            physics.settle(["object"], _PLACEMENT_SETTLE)
            pose = physics.pose("object")
            try:
                check_in_workspace(scenario, obj.with_pose(pose[:3], pose[3:]))
            except SceneError:
                continue
            r_vis = float(visibility_ratios(physics, scenario.camera)[0])
            if r_vis > 0.0:
                samples.append(r_vis)
                bar.update()
    return np.array(samples), draws


def calibrate(
    scenario: Scenario,
    object_types: list[ObjectType],
    *,
    placements: int = DEFAULT_PLACEMENTS,
    seed: int = 0,
    progress: bool = False,
) -> VisibilityCalibration:
    """Fit the visibility mixture of each object type in a scenario.

    Type ``t`` draws from ``SeedSequence([seed, crc32(t.name)])``, so a type's calibration does
    not depend on which other types are calibrated with it.
    """
    if placements < MIN_PLACEMENTS:
        raise CalibrationError(f"at least {MIN_PLACEMENTS} placements are needed, got {placements}")
    if seed < 0:
        raise CalibrationError(f"the seed must be a non-negative integer, got {seed}")
    types = {}
    for object_type in object_types:
        start = time.perf_counter()
        entropy = [seed, zlib.crc32(object_type.name.encode())]
        rng = np.random.default_rng(np.random.SeedSequence(entropy))
        samples, draws = visibility_samples(
            scenario, object_type, placements, rng, progress=progress
        )
        types[object_type.name] = TypeCalibration(
            type_key(object_type),
            fit_mixture(samples, rng),
            placements,
            draws,
            seed,
            float(samples.mean()),
            float(samples.std()),
            time.perf_counter() - start,
        )
    return VisibilityCalibration(scenario.name, scenario_key(scenario), scenario.camera, types)


# -- finding a calibration ------------------------------------------------------------------


def default_cache_dir() -> Path:
    """``$MENTALSIM_CACHE/visibility``, by default ``$MENTALSIM_VAR/visibility`` (``var/``):
    the services and workers of one machine share their calibrations."""
    return (
        Path(os.environ.get(CACHE_ENV) or os.environ.get("MENTALSIM_VAR") or "var") / "visibility"
    )


def cache_path(scenario: Scenario, cache_dir: str | Path | None = None) -> Path:
    """Where the computed calibration of a scenario is cached."""
    directory = default_cache_dir() if cache_dir is None else Path(cache_dir)
    name = re.sub(r"[^A-Za-z0-9_.-]", "_", scenario.name)
    return directory / f"{name}-{scenario_key(scenario)}.json"


@lru_cache(maxsize=8)
def shipped_calibration(scenario: Scenario) -> VisibilityCalibration | None:
    """The calibration shipped with the package for a built-in scenario, if it is current."""
    if BUILTIN_SCENARIOS.get(scenario.name) != scenario:
        return None
    source = resources.files("mentalsim") / "data" / "visibility" / f"{scenario.name}.json"
    if not source.is_file():
        return None
    calibration = VisibilityCalibration.from_dict(json.loads(source.read_text()), source.name)
    return calibration if calibration.scenario_key == scenario_key(scenario) else None


def load_calibration(
    scenario: Scenario,
    object_types: list[ObjectType],
    *,
    cache_dir: str | Path | None = None,
    placements: int = DEFAULT_PLACEMENTS,
    progress: bool = False,
    compute: bool = True,
) -> VisibilityCalibration:
    """A calibration of the scenario that covers every given object type.

    Each type's entry is found by its geometry (:func:`type_key`), not its name: first in the
    shipped file, then in the cache (:func:`cache_path` in ``cache_dir``). The types neither
    covers are calibrated now with ``placements`` per type (seed 0) and added to the cache; with
    ``compute=False`` (the API) they are a :class:`CalibrationError` naming the command that
    calibrates them.
    """
    key = scenario_key(scenario)
    sources = [c for c in (shipped_calibration(scenario),) if c is not None]
    missing = _missing(sources, object_types)
    path = cache_path(scenario, cache_dir)
    cached = VisibilityCalibration.load(path) if missing and path.is_file() else None
    if cached is not None and cached.scenario_key == key:
        sources.append(cached)
        missing = _missing(sources, object_types)
    else:
        cached = None
    if missing and not compute:
        raise CalibrationError(_uncalibrated(scenario, missing))
    if missing:
        new = calibrate(scenario, missing, placements=placements, progress=progress)
        sources.append(new)
        try:
            (new if cached is None else cached.merged(new)).save(path)
        except OSError as error:  # a read-only cache (a container's /app): calibrate again later
            log.warning("visibility calibration not cached at %s: %s", path, error)
    entries: dict[str, TypeCalibration] = {}
    for t in object_types:  # two geometries of one name: the second has no entry (rho refuses)
        found = [c.types[t.name] for c in sources if c.covers(t)]
        if found:
            entries.setdefault(t.name, found[0])
    return VisibilityCalibration(scenario.name, key, scenario.camera, entries)


def calibrate_scenario(
    scenario_name: str,
    type_names: list[str] | None = None,
    *,
    placements: int | None = None,
    seed: int = 0,
    out: str | Path | None = None,
    progress: bool = False,
) -> tuple[VisibilityCalibration, Path]:
    """``mentalsim calibrate-visibility``: calibrate named types of a scenario into a file.

    The types default to the scenario's object set; the file to :func:`cache_path`. A file of
    the same scenario that is already there keeps its other types. Returns the calibration of
    the named types and the file written.
    """
    scenario = load_scenario(scenario_name)
    names = list(dict.fromkeys(type_names or scenario.object_set))
    if not names:
        raise CalibrationError(f"scenario {scenario.name!r} has no object_set: name --types")
    unknown = [n for n in names if n not in BUILTIN_TYPES]
    if unknown:
        known = ", ".join(BUILTIN_TYPES)
        raise CalibrationError(f"unknown object types {unknown} (known: {known})")
    calibration = calibrate(
        scenario,
        [BUILTIN_TYPES[n] for n in names],
        placements=DEFAULT_PLACEMENTS if placements is None else placements,
        seed=seed,
        progress=progress,
    )
    path = cache_path(scenario) if out is None else Path(out)
    existing = VisibilityCalibration.load(path) if path.is_file() else None
    if existing is not None and existing.scenario_key == calibration.scenario_key:
        existing.merged(calibration).save(path)
    else:
        calibration.save(path)
    return calibration, path


def _missing(sources: list[VisibilityCalibration], object_types: list[ObjectType]):
    """The object types no source covers, once per name."""
    missing: dict[str, ObjectType] = {}
    for t in object_types:
        if not any(c.covers(t) for c in sources):
            missing.setdefault(t.name, t)
    return list(missing.values())


def _uncalibrated(scenario: Scenario, missing: list[ObjectType]) -> str:
    """Why the calibration of ``missing`` types is refused, and the command that makes it."""
    names = ", ".join(repr(t.name) for t in missing)
    if all(
        t.name in BUILTIN_TYPES and type_key(BUILTIN_TYPES[t.name]) == type_key(t) for t in missing
    ):
        types = ",".join(dict.fromkeys(t.name for t in missing))
        command = f"mentalsim calibrate-visibility --scenario {scenario.name} --types {types}"
    else:  # a type the scene defines (a shape and a mass): calibrated from the scene itself
        command = "mentalsim features SCENE.json (this scene saved as a file)"
    return (
        f"no visibility calibration of object type {names} (by its shape, size and mass) in "
        f"scenario {scenario.name!r} is shipped or cached, and none is computed here: "
        f"calibrate it first with `{command}`, which caches it in $MENTALSIM_CACHE/visibility"
    )
