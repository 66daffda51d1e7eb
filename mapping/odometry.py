"""Frame-to-frame odometry: Open3D's RGB-D odometry, KISS-ICP on depth points, and the policy.

Every estimator answers the same question: ``T_target_source``, the pose of the ``source``
frame's camera in the ``target`` frame's camera (a registration maps source into target; for
consecutive frames, source = current, target = previous, so the result is ``T_prev_cur``).

The policy (``OdometryPolicy``) does what the measurements on the synthetic houses asked for:
Open3D's hybrid (photometric + geometric) odometry from a constant-velocity guess is the most
accurate, but a wrong guess (the robot stops turning, or reverses) sends it to a wrong minimum
with a still decent fitness; a photometric retry, the previous frame and a try from the identity
are cheap and fix that, and a motion no robot base could make in one frame (far from both the
prediction and rest) is refused. Where
photometric alignment has nothing to hold (bare walls, a blurred frame), KISS-ICP registers the
two depth clouds; where both fail (no depth), the step keeps the last velocity and is flagged
as lost.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from mapping.camera import downscaled_depth, downscaled_rgbd
from mapping.frame import Frame
from mapping.geometry import backproject, inverse, motion_size, orthonormalized, rigidity_problem
from mapping.pyramid import PyramidLevel, rgbd_pyramid, sobel

_O = o3d.t.pipelines.odometry
_METHODS = ("hybrid", "intensity", "depth")
_NAN = float("nan")


@dataclass(frozen=True, eq=False)
class OdometryStep:
    """One registration: ``T_target_source`` (4x4) and how much to trust it.

    ``fitness`` is the share of source pixels (or points) with a correspondence; ``inlier_rmse_m``
    their residual; ``source`` names the estimator that won (``rgbd``, ``rgbd-intensity``,
    ``rgbd-identity``, ``rgbd-identity-intensity``, each prefixed ``keyframe-`` when registered
    to the keyframe, ``kiss``, or ``velocity`` when nothing registered); ``lost`` flags the last.
    """

    T_target_source: np.ndarray
    fitness: float
    inlier_rmse_m: float
    source: str
    lost: bool = False


class RgbdOdometry:
    """Open3D's tensor RGB-D odometry (multi-scale), on frames downscaled to ``width`` pixels.

    The coarse-to-fine Gauss-Newton loop of ``rgbd_odometry_multi_scale`` (its per-iteration
    solvers, its early exit, its criteria) runs here on a pyramid from ``mapping.pyramid``:
    Open3D's own pyramid does not repeat from run to run (see there). Each frame's pyramid is
    built once, in ``prepare``; its levels' device images, gradients and vertex maps are made
    when a registration first wants them and kept for the last few levels used (a keyframe is
    the target of every frame until the next, the current frame the source of several tries),
    so that a kept keyframe holds no more memory than its images.
    """

    def __init__(
        self,
        *,
        width: int | None = 320,
        method: str = "hybrid",
        iterations: tuple[int, ...] = (20, 10, 5),
        depth_max_m: float = 5.0,
        depth_diff_m: float = 0.07,
        device: str = "CPU:0",
    ):
        self.width = width
        self.method = _known_method(method)
        self.criteria = [_O.OdometryConvergenceCriteria(int(n)) for n in iterations]
        self.depth_max_m = depth_max_m
        self.depth_diff_m = depth_diff_m
        self.loss = _O.OdometryLossParams(depth_outlier_trunc=depth_diff_m)
        self.device = o3d.core.Device(device)
        # Levels hash by identity: a cached level is held, so its id is never another's. About
        # three frames' levels: the keyframe, the previous frame and this one.
        self._images = functools.lru_cache(maxsize=_LEVELS_KEPT)(self._level_images)
        self._vertices = functools.lru_cache(maxsize=_LEVELS_KEPT)(self._level_vertices)
        self._gradients = functools.lru_cache(maxsize=2 * _LEVELS_KEPT)(self._level_gradients)

    def prepare(self, frame: Frame) -> PreparedFrame:
        """The frame as the odometry wants it: downscaled, its pyramid built."""
        rgb, depth, intrinsics = frame.rgb, frame.depth_m, frame.intrinsics
        if self.width:
            rgb, depth, intrinsics = downscaled_rgbd(rgb, depth, intrinsics, self.width)
        levels = rgbd_pyramid(
            rgb, depth, intrinsics.K, levels=len(self.criteria),
            depth_max_m=self.depth_max_m, depth_diff_m=self.depth_diff_m,
        )  # fmt: skip
        depth = np.ascontiguousarray(depth, dtype=np.float32)
        return PreparedFrame(levels, depth, intrinsics.K, float((depth > 0).mean()))

    def register(
        self,
        source: PreparedFrame,
        target: PreparedFrame,
        init_T_target_source: np.ndarray,
        method: str | None = None,
    ) -> OdometryStep | None:
        """Register ``source`` into ``target`` from an initial guess; None where it fails.

        ``method`` overrides the configured one (``hybrid``, ``intensity`` or ``depth``).
        """
        method = _known_method(method or self.method)
        T = o3d.core.Tensor(np.asarray(init_T_target_source, dtype=np.float64))
        fitness, rmse = 1.0, 0.0  # Open3D's start: no early exit at the first iteration
        try:
            for src, tgt, criteria in zip(source.levels, target.levels, self.criteria):
                iterate = self._iteration(method, src, tgt)
                for _ in range(criteria.max_iteration):
                    delta = iterate(T)
                    T = delta.transformation.matmul(T)
                    if _converged(fitness, rmse, delta, criteria):
                        break
                    fitness, rmse = float(delta.fitness), float(delta.inlier_rmse)
        except RuntimeError:  # Open3D raises on a singular system or no inliers
            return None
        T = T.numpy()
        if rigidity_problem(T, tolerance=1e-3) is not None:
            return None
        return OdometryStep(orthonormalized(T), fitness, rmse, "rgbd")

    def _iteration(
        self, method: str, src: PyramidLevel, tgt: PyramidLevel
    ) -> Callable[[o3d.core.Tensor], _O.OdometryResult]:
        """One Gauss-Newton step of ``method`` at one level: guess (4x4 tensor) -> result.

        The guess and ``K`` stay on the host, where Open3D's kernels take them on any device.
        """
        K = _K_tensor(tgt.K)
        trunc, loss = self.depth_diff_m, self.loss
        (source_depth, source_intensity), (target_depth, target_intensity) = (
            self._images(src),
            self._images(tgt),
        )
        vertices = self._vertices(src)
        if method == "depth":
            args = (self._vertices(tgt), self._normals(target_depth, K), K)
            return lambda T: _O.compute_odometry_result_point_to_plane(
                vertices, *args, T, trunc, loss.depth_huber_delta
            )
        intensity_dx, intensity_dy = self._gradients(tgt, "intensity")
        images = (source_depth, target_depth, source_intensity, target_intensity)
        if method == "intensity":
            args = (*images, intensity_dx, intensity_dy, vertices, K)
            return lambda T: _O.compute_odometry_result_intensity(
                *args, T, trunc, loss.intensity_huber_delta
            )
        depth_dx, depth_dy = self._gradients(tgt, "depth_m")
        args = (*images, depth_dx, depth_dy, intensity_dx, intensity_dy, vertices, K)
        return lambda T: _O.compute_odometry_result_hybrid(
            *args, T, trunc, loss.depth_huber_delta, loss.intensity_huber_delta
        )

    def _level_images(self, level: PyramidLevel) -> tuple[o3d.core.Tensor, o3d.core.Tensor]:
        return self._image(level.depth_m), self._image(level.intensity)

    def _level_vertices(self, level: PyramidLevel) -> o3d.core.Tensor:
        return _vertex_map(self._images(level)[0], _K_tensor(level.K))

    def _level_gradients(self, level: PyramidLevel, image: str) -> tuple[o3d.core.Tensor, ...]:
        """Sobel ``(d/dx, d/dy)`` of the level's ``image`` (``depth_m`` or ``intensity``)."""
        return tuple(map(self._image, sobel(getattr(level, image))))

    def _image(self, image: np.ndarray) -> o3d.core.Tensor:
        """An HxW float32 image as the HxWx1 tensor on the device that Open3D's kernels take."""
        tensor = o3d.core.Tensor(np.ascontiguousarray(image[..., None]))
        return tensor if tensor.device == self.device else tensor.to(self.device)

    @staticmethod
    def _normals(depth: o3d.core.Tensor, K: o3d.core.Tensor) -> o3d.core.Tensor:  # noqa: N803
        """Normals as Open3D's point-to-plane odometry makes them (of the smoothed depth)."""
        smooth = o3d.t.geometry.Image(depth).filter_bilateral(5, 5.0, 10.0)
        return smooth.create_vertex_map(K, _NAN).create_normal_map(_NAN).as_tensor()

    def information(
        self, source: PreparedFrame, target: PreparedFrame, T_target_source: np.ndarray
    ) -> np.ndarray:
        """Open3D's 6x6 information matrix of a registration (its convention, see posegraph)."""
        info = _O.compute_odometry_information_matrix(
            o3d.t.geometry.Image(self._image(source.depth_m)),
            o3d.t.geometry.Image(self._image(target.depth_m)),
            o3d.core.Tensor(target.K, device=self.device),
            o3d.core.Tensor(T_target_source, device=self.device),
            self.depth_diff_m,
            1.0,
            self.depth_max_m,
        )
        return info.cpu().numpy().astype(np.float64)


_LEVELS_KEPT = 12


def _K_tensor(K: np.ndarray) -> o3d.core.Tensor:  # noqa: N802, N803
    """A 3x3 ``K`` as the float64 host tensor Open3D's odometry kernels take."""
    return o3d.core.Tensor(K.astype(np.float64))


def _known_method(method: str) -> str:
    """``method`` where it is one of ``_METHODS``; a ValueError naming them where not."""
    if method not in _METHODS:
        raise ValueError(f"unknown RGB-D odometry method {method!r}; use one of {list(_METHODS)}")
    return method


def _vertex_map(depth: o3d.core.Tensor, K: o3d.core.Tensor) -> o3d.core.Tensor:  # noqa: N803
    """HxWx3 camera-frame points of an HxWx1 depth tensor; NaN where the depth is."""
    return o3d.t.geometry.Image(depth).create_vertex_map(K, _NAN).as_tensor()


def _converged(fitness: float, rmse: float, delta, criteria) -> bool:
    """Open3D's early exit: fitness and RMSE both changed by less than their relative bounds."""
    if fitness <= 0 or rmse <= 0:
        return False
    return (
        abs(fitness - delta.fitness) / fitness < criteria.relative_fitness
        and abs(rmse - delta.inlier_rmse) / rmse < criteria.relative_rmse
    )


def prepared_cloud(frame: PreparedFrame, voxel_m: float) -> o3d.geometry.PointCloud:
    """The prepared frame's depth as a legacy cloud (camera frame), downsampled, with normals."""
    points = backproject(frame.depth_m, frame.K).reshape(-1, 3)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[points[:, 2] > 0]))
    cloud = cloud.voxel_down_sample(voxel_m)
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * voxel_m, max_nn=30))
    return cloud


def coarse_icp(
    source: PreparedFrame,
    target: PreparedFrame,
    init_T_target_source: np.ndarray,
    distances_m: tuple[float, ...] = (0.4, 0.2, 0.1),
    voxel_m: float = 0.04,
    cloud_of: Callable[[PreparedFrame, float], o3d.geometry.PointCloud] | None = None,
    relative_change: float = 1e-6,
) -> tuple[np.ndarray, float]:
    """Point-to-plane ICP of two prepared frames' depth, with shrinking correspondence gates.

    Returns ``T_target_source`` and its fitness (share of source points within 2 voxels).
    ``cloud_of`` (default ``prepared_cloud``) lets a caller that registers one frame many times
    make its cloud once. Each gate stops at ``relative_change`` of fitness and RMSE (Open3D's
    default 1e-6) or after 30 iterations.

    For loop candidates whose guess is tens of centimetres off, beyond what image alignment
    converges from; the result is a start for it, not an answer.
    """
    cloud_of = cloud_of or prepared_cloud
    src, tgt = cloud_of(source, voxel_m), cloud_of(target, voxel_m)
    T = np.array(init_T_target_source, dtype=np.float64)
    reg = o3d.pipelines.registration
    if len(src.points) < 30 or len(tgt.points) < 30:
        return T, 0.0
    for distance in distances_m:
        T = reg.registration_icp(
            src, tgt, distance, T, reg.TransformationEstimationPointToPlane(),
            reg.ICPConvergenceCriteria(relative_change, relative_change, max_iteration=30),
        ).transformation  # fmt: skip
    fitness = reg.evaluate_registration(src, tgt, 2 * voxel_m, T).fitness
    return orthonormalized(np.array(T)), float(fitness)


@dataclass(frozen=True, eq=False)
class PreparedFrame:
    """A frame ready for RGB-D odometry: its pyramid (coarsest level first), its depth as read
    (HxW float32 metres, 0 where invalid) with that size's 3x3 ``K``, the valid-depth share."""

    levels: tuple[PyramidLevel, ...]
    depth_m: np.ndarray
    K: np.ndarray
    valid_depth: float


def kiss_config(
    *,
    tuned: bool = True,
    max_range_m: float = 5.0,
    min_range_m: float = 0.3,
    voxel_size_m: float = 0.1,
    initial_threshold_m: float = 0.5,
    min_motion_m: float = 0.02,
):
    """A KISS-ICP config: its own defaults (``tuned=False``) or tuned for an indoor depth camera.

    KISS-ICP is LiDAR odometry: its defaults (100 m range, voxels of range/100 = 1 m, deskew,
    a 2 m initial threshold) see a depth camera's cloud as a handful of points. ``load_config``
    derives the voxel from the range when it loads, so the voxel is set explicitly afterwards.
    """
    from kiss_icp.config import load_config

    config = load_config(None)
    if tuned:
        config.data.max_range = max_range_m
        config.data.min_range = min_range_m
        config.data.deskew = False
        config.mapping.voxel_size = voxel_size_m
        config.adaptive_threshold.initial_threshold = initial_threshold_m
        config.adaptive_threshold.min_motion_th = min_motion_m
    return config


def depth_points(frame: Frame, stride: int = 4) -> np.ndarray:
    """Nx3 float64 camera-frame points of the frame's depth at 1/``stride`` of its width."""
    depth, small = downscaled_depth(
        frame.depth_m, frame.intrinsics, frame.intrinsics.width // stride
    )
    points = backproject(depth, small.K).reshape(-1, 3)
    return points[points[:, 2] > 0]


class KissOdometry:
    """KISS-ICP on the depth points of each frame: a stream (``step``) or one pair (``pair``)."""

    MIN_POINTS = 500  # below this KISS-ICP's solver can fail hard (it aborts, not raises)

    def __init__(self, *, stride: int = 4, **config_kwargs):
        """``config_kwargs`` go to ``kiss_config`` (``tuned=False`` keeps KISS-ICP's defaults)."""
        self.stride = stride
        self.config_kwargs = config_kwargs
        self.voxel_size_m = float(kiss_config(**config_kwargs).mapping.voxel_size)
        self._stream = None

    def _new(self):
        from kiss_icp.kiss_icp import KissICP

        return KissICP(kiss_config(**self.config_kwargs))

    def step(self, frame: Frame) -> np.ndarray | None:
        """``T_first_cur`` after registering ``frame`` into the running map; None if no depth."""
        points = depth_points(frame, self.stride)
        if len(points) < self.MIN_POINTS:
            return None
        if self._stream is None:
            self._stream = self._new()
        self._stream.register_frame(points, np.zeros(len(points)))
        return np.array(self._stream.last_pose, dtype=np.float64)

    def pair(self, source: Frame, target: Frame) -> OdometryStep | None:
        """``T_target_source`` from a fresh KISS-ICP map of ``target`` alone; None if no depth."""
        p_target, p_source = depth_points(target, self.stride), depth_points(source, self.stride)
        if min(len(p_target), len(p_source)) < self.MIN_POINTS:
            return None
        kiss = self._new()
        kiss.register_frame(p_target, np.zeros(len(p_target)))
        kiss.register_frame(p_source, np.zeros(len(p_source)))
        T = np.array(kiss.last_pose, dtype=np.float64)
        if rigidity_problem(T, tolerance=1e-3) is not None:
            return None
        T = orthonormalized(T)
        fitness, rmse = _point_fitness(p_source, p_target, T, 3 * self.voxel_size_m)
        return OdometryStep(T, fitness, rmse, "kiss")


def _point_fitness(source: np.ndarray, target: np.ndarray, T: np.ndarray, max_distance: float):
    """Open3D's fitness and inlier RMSE of ``source`` moved by ``T`` against ``target``."""
    a = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(source))
    b = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(target))
    result = o3d.pipelines.registration.evaluate_registration(a, b, max_distance, T)
    return float(result.fitness), float(result.inlier_rmse)


class OdometryPolicy:
    """Odometry that never stops: frame to keyframe, then frame to frame; RGB-D, KISS-ICP, velocity.

    ``step(frame)`` returns ``T_prev_cur`` for each frame after the first. Each frame is
    first registered to the reference keyframe (``make_reference`` sets it to the last frame
    stepped), so drift grows per keyframe, not per frame; where that fails it is registered to
    the previous frame. ``good_fitness`` is the fitness above which the first try is taken
    without another; ``min_fitness`` the least at which any registration is believed;
    ``reference_fitness`` the least at which a keyframe registration is preferred.
    """

    def __init__(
        self,
        rgbd: RgbdOdometry,
        kiss: KissOdometry | None = None,
        *,
        good_fitness: float = 0.85,
        min_fitness: float = 0.3,
        reference_fitness: float = 0.6,
        min_valid_depth: float = 0.05,
        max_jump_m: float = 0.08,
        max_jump_deg: float = 8.0,
    ):
        self.rgbd = rgbd
        self.kiss = kiss
        self.good_fitness = good_fitness
        self.min_fitness = min_fitness
        self.reference_fitness = reference_fitness
        self.min_valid_depth = min_valid_depth
        self.max_jump_m = max_jump_m
        self.max_jump_deg = max_jump_deg
        self._prev: tuple[Frame, PreparedFrame] | None = None
        self._reference: tuple[Frame, PreparedFrame] | None = None
        self._T_ref_prev = np.eye(4)
        self._velocity = np.eye(4)

    @property
    def last_prepared(self) -> PreparedFrame:
        """The prepared image of the frame last given to ``step``."""
        return self._prev[1]

    def reset(self) -> None:
        """Forget the frames seen so far: the next ``step`` starts a new sequence."""
        self._prev = self._reference = None
        self._T_ref_prev = np.eye(4)
        self._velocity = np.eye(4)

    def make_reference(self) -> None:
        """Register the frames that follow to the frame last stepped (a new keyframe)."""
        self._reference = self._prev
        self._T_ref_prev = np.eye(4)

    def step(self, frame: Frame) -> OdometryStep | None:
        """``T_prev_cur`` of ``frame``; None for the first frame."""
        prepared = self.rgbd.prepare(frame)
        if self._prev is None:
            self._prev = self._reference = (frame, prepared)
            return None
        motion = self._velocity
        result = None
        if self._reference is not None and self._reference is not self._prev:
            ref_frame, ref = self._reference
            via = self.register(
                frame, prepared, ref_frame, ref, self._T_ref_prev @ motion, fallbacks=False,
                rest=self._T_ref_prev,
            )  # fmt: skip
            if not via.lost and via.fitness >= self.reference_fitness:
                T_prev_cur = orthonormalized(inverse(self._T_ref_prev) @ via.T_target_source)
                result = OdometryStep(
                    T_prev_cur, via.fitness, via.inlier_rmse_m, f"keyframe-{via.source}"
                )
        if result is None:
            prev_frame, prev = self._prev
            result = self.register(frame, prepared, prev_frame, prev, motion)
        self._T_ref_prev = orthonormalized(self._T_ref_prev @ result.T_target_source)
        self._velocity = result.T_target_source
        self._prev = (frame, prepared)
        return result

    def register(
        self,
        frame,
        prepared,
        target_frame,
        target,
        start: np.ndarray,
        fallbacks: bool = True,
        rest: np.ndarray | None = None,
    ) -> OdometryStep:
        """Register ``frame`` into ``target_frame`` from ``start`` (see the class docstring).

        Without ``fallbacks`` only the tries from ``start`` are made: from the identity, a
        keyframe several degrees away converges to a wrong minimum with a decent fitness.
        ``rest`` is where the frame would be had the camera not moved since the previous frame
        (``T_target_prev``; the identity when the target is the previous frame).
        """
        rest = np.eye(4) if rest is None else rest
        tries = []
        if min(prepared.valid_depth, target.valid_depth) >= self.min_valid_depth:
            identity = np.eye(4)
            plan = [("rgbd", start, None), ("rgbd-intensity", start, "intensity")]
            if fallbacks:
                plan += [
                    ("rgbd-identity", identity, None),
                    ("rgbd-identity-intensity", identity, "intensity"),
                ]
            for name, init, method in plan:
                step = self.rgbd.register(prepared, target, init, method)
                if step is not None and self._plausible(step.T_target_source, start, rest):
                    tries.append(
                        OdometryStep(step.T_target_source, step.fitness, step.inlier_rmse_m, name)
                    )
                    if name == "rgbd" and step.fitness >= self.good_fitness:
                        break
        best = max(tries, key=lambda s: s.fitness, default=None)
        # A base cannot jump: a result far from both the prediction and rest is a wrong minimum.
        if (
            (best is None or best.fitness < self.min_fitness)
            and fallbacks
            and self.kiss is not None
        ):
            kiss = self.kiss.pair(frame, target_frame)
            plausible = kiss is not None and self._plausible(kiss.T_target_source, start, rest)
            if plausible and kiss.fitness >= self.min_fitness:
                best = kiss
        if best is None or best.fitness < self.min_fitness:
            return OdometryStep(start, 0.0, float("nan"), "velocity", lost=True)
        return best

    def _plausible(self, T: np.ndarray, predicted: np.ndarray, rest: np.ndarray) -> bool:
        """Whether ``T`` is within one frame's change of motion from the prediction or from
        ``rest`` (the pose had the camera stood still since the previous frame).

        From rest too: where the camera turned the other way (a reversed turn), the prediction
        is off by both turns, and measured against it alone every right answer was refused and
        the wrong velocity kept, frame after frame (17 frames lost on a tuning tour).
        """
        for reference in (predicted, rest):
            metres, degrees = motion_size(inverse(reference) @ T)
            if metres <= self.max_jump_m and degrees <= self.max_jump_deg:
                return True
        return False
