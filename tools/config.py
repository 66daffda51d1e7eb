"""The one typed configuration tree of ssod, loaded from YAML, every field documented here.

Components never read this tree themselves: ``tools`` factories pick the fields a component needs
and hand them over as plain keyword arguments, so ``mapping`` and friends stay free of it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from mapping.camera import MODELS
from mapping.errors import InputError
from perception.geometric import CreaseKind, PlaneExtentOf
from perception.sampler import Negatives


class Section(BaseModel):
    """A config section: unknown keys are errors, values are checked, nothing changes later."""

    model_config = ConfigDict(extra="forbid", frozen=True)


class ReaderConfig(Section):
    """How sequences are read from disk."""

    format: Literal["auto", "tum", "avd"] = Field(
        "auto", description="Dataset layout; auto picks AVD for a folder with jpg_rgb/, else TUM."
    )
    resize_width: int | None = Field(
        None, gt=0, le=8192, description="Resize frames to this width on read (aspect kept)."
    )
    undistort: bool = Field(True, description="Undistort rgb, depth and boxes to a pinhole camera.")
    association_tolerance_s: float = Field(
        0.02, gt=0, le=1.0, description="TUM: max rgb/depth timestamp difference for a pair (s)."
    )
    depth_factor: float | None = Field(
        None,
        gt=0,
        description="TUM: depth units per metre (default 5000, or the intrinsics file's).",
    )
    intrinsics_file: Path | None = Field(
        None, description="TUM: YAML/JSON with fx fy cx cy [width height model distortion]."
    )


class CameraConfig(Section):
    """The synthetic camera (OpenCV conventions; cx, cy default to the image centre)."""

    width: int = Field(640, ge=32, le=4096, description="Image width (px).")
    height: int = Field(480, ge=32, le=4096, description="Image height (px).")
    fx: float = Field(525.0, gt=0, description="Focal length along x (px).")
    fy: float = Field(525.0, gt=0, description="Focal length along y (px).")
    cx: float | None = Field(None, description="Principal point x (px); None = (width-1)/2.")
    cy: float | None = Field(None, description="Principal point y (px); None = (height-1)/2.")
    model: str = Field(
        "PINHOLE", description=f"Lens model written to cameras.txt, one of {', '.join(MODELS)}."
    )
    distortion: list[float] = Field(
        default_factory=list, description="OpenCV-order distortion coefficients for the model."
    )

    @model_validator(mode="after")
    def _known_model(self) -> CameraConfig:
        if self.model not in MODELS:
            raise ValueError(f"unknown camera model {self.model!r}; allowed: {', '.join(MODELS)}")
        return self


class DepthNoiseConfig(Section):
    """Depth camera model: axial sigma(z) = sigma_a_m + sigma_b * (z - sigma_z0_m)^2."""

    enabled: bool = Field(True, description="Apply the depth noise model at all.")
    sigma_a_m: float = Field(0.0012, ge=0, description="Constant term of the axial noise (m).")
    sigma_b: float = Field(
        0.0019, ge=0, description="Quadratic coefficient of the axial noise (1/m)."
    )
    sigma_z0_m: float = Field(0.4, ge=0, description="Depth of least noise (m).")
    quantisation_m: float = Field(0.001, gt=0, description="Depth quantisation step (m).")
    min_range_m: float = Field(0.3, ge=0, description="No depth nearer than this (m).")
    max_range_m: float = Field(5.0, gt=0, description="No depth beyond this range limit (m).")
    grazing_deg: float = Field(
        78.0, gt=0, le=90, description="No depth where the ray meets the surface this obliquely."
    )
    edge_jump_m: float = Field(
        0.04, gt=0, description="Depth jump (m, plus 2% of z) that counts as an occlusion edge."
    )
    edge_dropout: float = Field(0.6, ge=0, le=1, description="Share of far-side edge pixels lost.")
    speckle_dropout: float = Field(0.002, ge=0, le=1, description="Share of pixels lost at random.")


class ColourNoiseConfig(Section):
    """Colour camera model: read noise plus shot-like noise growing with brightness."""

    enabled: bool = Field(True, description="Apply the colour noise model at all.")
    read_sigma: float = Field(2.0, ge=0, description="Read noise (grey levels).")
    shot_scale: float = Field(0.25, ge=0, description="Shot noise variance per grey level.")
    exposure_amplitude: float = Field(
        0.06, ge=0, le=0.5, description="Slow auto-exposure drift, as a share of brightness."
    )


class TrajectoryConfig(Section):
    """The continuous robot tour."""

    frames: int = Field(300, ge=2, le=100000, description="Frames in the tour.")
    rate_hz: float = Field(10.0, gt=0, le=100, description="Frame rate (Hz).")
    max_speed_mps: float = Field(0.5, gt=0, description="Fastest driving speed (m/s).")
    turn_rate_deg_s: float = Field(60.0, gt=0, description="Turn-in-place rate (deg/s).")
    pitch_deg: float = Field(-15.0, ge=-60, le=60, description="Mean camera pitch (deg, up +).")


class GridConfig(Section):
    """The AVD-like scan: positions along a tour, several headings at each."""

    frames: int = Field(300, ge=1, le=100000, description="Views wanted (positions x headings).")
    headings: int = Field(12, ge=1, le=72, description="Views per position, evenly spaced.")
    spacing_min_m: float = Field(0.3, gt=0, description="Least distance between positions (m).")
    spacing_max_m: float = Field(0.6, gt=0, description="Greatest step between positions (m).")
    pitch_deg: float = Field(-10.0, ge=-60, le=60, description="Camera pitch (deg, up +).")


class SynthConfig(Section):
    """Synthetic house worlds (``ssod synth``), the stand-in for AVD and the embedded default."""

    seed: int = Field(0, ge=0, description="Everything in the world follows from this seed.")
    rooms_min: int = Field(2, ge=1, le=4, description="Fewest rooms.")
    rooms_max: int = Field(4, ge=1, le=4, description="Most rooms.")
    instances: int = Field(32, ge=1, le=80, description="Household object instances.")
    alike_pairs: int = Field(3, ge=0, description="Instance pairs that share a label design.")
    moved_fraction: float = Field(
        0.8, ge=0, le=1, description="Share of instances moved between scan 1 and scan 2."
    )
    scans: int = Field(2, ge=1, le=2, description="Scans of the house (the second moves objects).")
    captures: list[Literal["trajectory", "grid"]] = Field(
        default_factory=lambda: ["trajectory", "grid"],
        description="Capture kinds recorded in each scan.",
    )
    camera_height_min_m: float = Field(0.6, gt=0, description="Lowest camera height (m).")
    camera_height_max_m: float = Field(1.4, gt=0, description="Highest camera height (m).")
    jpeg_quality: int = Field(95, ge=50, le=100, description="JPEG quality of the rgb images.")
    min_visible_px: int = Field(20, ge=1, description="Fewest visible pixels for a box.")
    render_threads: int = Field(0, ge=0, description="Ray-casting threads (0 = all cores).")
    camera: CameraConfig = Field(default_factory=CameraConfig)
    depth_noise: DepthNoiseConfig = Field(default_factory=DepthNoiseConfig)
    colour_noise: ColourNoiseConfig = Field(default_factory=ColourNoiseConfig)
    trajectory: TrajectoryConfig = Field(default_factory=TrajectoryConfig)
    grid: GridConfig = Field(default_factory=GridConfig)

    @model_validator(mode="after")
    def _ranges(self) -> SynthConfig:
        if self.rooms_min > self.rooms_max:
            raise ValueError(f"rooms_min ({self.rooms_min}) exceeds rooms_max ({self.rooms_max})")
        if self.camera_height_min_m > self.camera_height_max_m:
            raise ValueError("camera_height_min_m exceeds camera_height_max_m")
        return self


class BenchConfig(Section):
    """The fixed benchmark suite (``ssod bench``): worlds never used for tuning."""

    seeds: list[int] = Field(
        default_factory=lambda: [9001, 9002, 9003], description="Seeds of the benchmark houses."
    )
    frames: int = Field(300, ge=10, description="Frames of each scan (grid scans and tours).")
    quick_frames: int = Field(150, ge=10, description="Frames of each scan in `--quick`.")
    out: Path = Field(
        Path("bench/results.json"), description="Where the full suite's results are written."
    )
    quick_out: Path | None = Field(
        None,
        description="Where `--quick` writes its results, apart from the full suite's (its"
        " worlds and runs under houses/ beside them); null = quick/ beside `out`.",
    )


class BatchConfig(Section):
    """``ssod batch``: each home's stages as Ray tasks (one after another without Ray)."""

    retries: int = Field(
        2,
        ge=0,
        le=20,
        description="Times Ray runs a task again whose worker died or that failed on anything"
        " but bad input; it resumes from the stages the run folder holds finished.",
    )
    scan_cpus: float = Field(
        1.0, gt=0, description="CPUs a scan's task (poses, map, proposals) asks Ray for."
    )
    training_cpus: float = Field(
        0.0,
        ge=0,
        description="CPUs the training and finishing tasks ask for (0 = the torch threads they"
        " compute with: perception.embedding.threads, else this machine's cores).",
    )
    training_gpus: float = Field(
        1.0,
        ge=0,
        description="GPUs a home's training task asks for where the cluster has GPUs (0: CPU).",
    )


class OdometryConfig(Section):
    """Frame-to-frame odometry (Open3D RGB-D odometry, KISS-ICP as the fallback)."""

    width: int = Field(160, ge=32, le=4096, description="Width (px) the odometry works at.")
    method: Literal["hybrid", "intensity", "depth"] = Field(
        "hybrid", description="Open3D RGB-D odometry residual of the first try."
    )
    iterations: list[int] = Field(
        default_factory=lambda: [20, 10, 5],
        description="Iterations per pyramid level, coarse to fine.",
    )
    depth_max_m: float = Field(5.0, gt=0, description="Depth beyond this is ignored (m).")
    depth_diff_m: float = Field(0.07, gt=0, description="Depth outlier truncation (m).")
    good_fitness: float = Field(
        0.85, ge=0, le=1, description="Fitness that accepts the constant-velocity try alone."
    )
    min_fitness: float = Field(
        0.3, ge=0, le=1, description="Least fitness believed; below it the frame is lost."
    )
    kiss_fallback: bool = Field(True, description="Register by KISS-ICP where RGB-D fails.")
    kiss_voxel_m: float = Field(0.1, gt=0, description="KISS-ICP voxel size (m).")
    kiss_stride: int = Field(4, ge=1, le=32, description="Use every n-th depth pixel for KISS.")


class GraphConfig(Section):
    """Keyframes and the pose graph (GTSAM, Levenberg-Marquardt)."""

    keyframe_translation_m: float = Field(0.15, gt=0, description="New keyframe after this move.")
    keyframe_rotation_deg: float = Field(10.0, gt=0, description="New keyframe after this turn.")
    odometry_sigmas: list[float] = Field(
        default_factory=lambda: [0.01, 0.01, 0.01, 0.02, 0.02, 0.02],
        description="Odometry edge noise: 3 rotation (rad) then 3 translation (m) sigmas.",
    )
    refine_prior_sigmas: list[float] = Field(
        default_factory=lambda: [0.05, 0.05, 0.05, 0.1, 0.1, 0.1],
        description="refine mode: prior noise on the given poses (rad x3, m x3).",
    )
    robust_kernel: Literal["cauchy", "huber"] = Field("cauchy", description="Loop M-estimator.")
    kernel_width: float = Field(1.0, gt=0, description="M-estimator width (whitened units).")
    loop_radius_m: float = Field(1.0, gt=0, description="Loop candidates: keyframes this near.")
    loop_angle_deg: float = Field(40.0, gt=0, le=180, description="...and views this aligned.")
    loop_min_gap_keyframes: int = Field(20, ge=1, description="...and this many keyframes apart.")
    loops_per_keyframe: int = Field(2, ge=0, description="Candidates tried per keyframe.")
    loop_min_fitness: float = Field(0.6, ge=0, le=1, description="Fitness that accepts a loop.")
    loop_icp_min_fitness: float = Field(
        0.5, ge=0, le=1, description="Fitness at which ICP's answer may seed a loop's check."
    )
    loop_icp_relative_change: float = Field(
        1e-4,
        gt=0,
        description="A loop's ICP stops at this relative change of fitness and RMSE (Open3D's"
        " criteria; its answer only seeds the RGB-D check, which must agree). Chosen on tuning"
        " worlds 13-16's tours: 1e-6 (Open3D's default) gave ATE within 0.1 mm, the loops 12-32 %"
        " slower.",
    )
    loop_global_attempts: int = Field(
        3, ge=0, description="Global registrations (FPFH + RANSAC) tried per run for far loops."
    )
    loop_max_correction_m: float = Field(
        0.75, gt=0, description="A loop may move its keyframe at most this far from odometry."
    )
    loop_point_sigma_m: float = Field(
        1.0, gt=0, description="Point noise that scales a loop's information matrix (m)."
    )
    grid_place_tolerance_m: float | None = Field(
        0.1,
        gt=0,
        allow_inf_nan=False,
        description="Grid scans: a frame farther than this from its place (the median position "
        "of the headings its turns join; or 3x their median spread, if larger) loses its pose "
        "(m; null: never).",
    )
    grid_loops_per_frame: int = Field(
        2,
        ge=0,
        description="Grid scans: loop checks per frame with earlier frames no move joins, "
        "within loop_radius_m and loop_angle_deg of it in the first solution (0: moves only).",
    )


class TsdfConfig(Section):
    """The fused map (Open3D VoxelBlockGrid; CUDA when present)."""

    voxel_size_m: float = Field(0.02, gt=0, le=1, description="Voxel size (m).")
    sdf_trunc_voxels: float = Field(4.0, gt=0, description="Truncation, in voxels.")
    block_count: int = Field(16384, ge=64, description="Voxel blocks allocated up front.")
    depth_max_m: float = Field(4.0, gt=0, description="Depth fused up to this range (m).")
    device: str = Field("auto", description="auto, cpu or cuda[:N].")
    every_nth_frame: int = Field(1, ge=1, description="Fuse every n-th frame.")
    width: int = Field(320, ge=32, le=4096, description="Width (px) frames are fused at.")


class GeometricConfig(Section):
    """Depth-segmentation proposals: large planes removed, the rest cut at jumps and creases."""

    width: int = Field(160, ge=32, le=4096, description="Width (px) the segmentation works at.")
    depth_max_m: float = Field(5.0, gt=0, description="Depth beyond this is ignored (m).")
    plane_distance_m: float = Field(0.02, gt=0, description="RANSAC plane inlier distance (m).")
    plane_min_share: float = Field(
        0.04, gt=0, le=1, description="Least share of the depth points a removed plane holds."
    )
    plane_min_extent_m: float = Field(
        0.5,
        ge=0,
        description="A plane is structure (removed) when both its extents reach this.",
    )
    plane_extent_of: PlaneExtentOf = Field(
        "inliers",
        description="What a plane's extents are measured on: all its inliers, or the largest"
        " 8-connected piece of them (a plane through a shelf's row of objects then keeps their"
        " slices: proposal recall up, discovery down on the benchmark's houses; README).",
    )
    max_planes: int = Field(6, ge=0, description="Planes tried per frame.")
    ransac_iterations: int = Field(60, ge=1, description="RANSAC iterations per plane.")
    ransac_points: int = Field(
        4000,
        ge=3,
        description="Most points RANSAC scores a plane on (evenly spread; inliers from all).",
    )
    jump_ratios: list[float] = Field(
        default_factory=lambda: [0.01, 0.03],
        description="Depth jumps (share of depth) that cut segments; one scale each.",
    )
    crease_deg: float | None = Field(
        30.0,
        gt=0,
        le=180,
        description="Normal turn (deg) between neighbouring pixels that also cuts; normals span"
        " 4 px, so a head-on 90 deg fold turns ~28 deg a pixel and oblique views more (30:"
        " tuned on synthetic worlds); null = depth only.",
    )
    crease_kind: CreaseKind = Field(
        "concave",
        description="Creases that cut: concave only (where objects meet each other or their"
        " support; an object's own convex edges kept), or any turn (with crease_deg 40: the"
        " cut before 2026-12-18's eleventh benchmark run).",
    )
    cut_at_holes: bool = Field(
        True,
        description="Cut the pixels beside a hole (no depth) as the far side of a jump; false"
        " keeps them (proposal recall and SSOD-Dist up, discovery down on tuning worlds; README).",
    )
    merge_px: int = Field(0, ge=0, description="Also propose touching segments merged (px).")
    min_segment_px: int = Field(6, ge=1, description="Least pixels of a segment (working res).")


class ProposalsConfig(Section):
    """Class-agnostic proposals (``ssod propose``)."""

    source: Literal["geometric", "rpn", "gt"] = Field(
        "geometric", description="geometric (depth, no weights), rpn (Faster R-CNN) or gt."
    )
    max_per_frame: int = Field(100, ge=1, description="Most proposals kept a frame, best first.")
    nms_iou: float = Field(0.7, gt=0, le=1, description="Non-maximum suppression IoU.")
    rpn_weights: Path | None = Field(
        None, description="rpn: Faster R-CNN .pth file; null = torchvision's cache; 'random'."
    )
    rpn_score_thresh: float = Field(0.01, ge=0, le=1, description="rpn: least objectness.")
    rpn_min_size: int = Field(
        800, ge=32, description="rpn: images resized to this short side first (px)."
    )
    device: str = Field("auto", description="rpn: auto, cpu or cuda[:N].")
    workers: int = Field(
        0,
        ge=0,
        description="geometric: processes proposing frames at once (0 = every core ssod may"
        " use, 1 = this process alone); the proposals are the same whatever the count.",
    )
    geometric: GeometricConfig = Field(default_factory=GeometricConfig)


class AssociationConfig(Section):
    """Proposals associated across frames through depth and poses (``ssod associate``)."""

    rule: Literal["improved", "paper"] = Field(
        "improved", description="paper: the paper's rule exactly; improved: see the README."
    )
    min_iou: float = Field(
        0.3, ge=0, lt=1, description="improved: least IoU, taken both ways (paper: always 0.1)."
    )
    foreground_m: float = Field(
        0.3, gt=0, description="improved: box points within this of its front depth are used (m)."
    )
    occlusion_m: float = Field(
        0.05, ge=0, description="improved: a point this far behind frame l's depth is hidden (m)."
    )
    occlusion_share: float = Field(0.03, ge=0, description="...plus this share of its depth.")
    min_visible: float = Field(
        0.5, ge=0, le=1, description="improved: least share of a box's points visible in l."
    )
    depth_gap_m: float | None = Field(
        0.1, ge=0, description="improved: most depth gap between matched boxes (m); null = off."
    )
    depth_gap_share: float = Field(0.05, ge=0, description="...plus this share of the depth.")
    depth_width: int = Field(160, ge=16, le=4096, description="Width (px) depth is used at.")
    pair_max_distance_m: float = Field(
        3.0, gt=0, description="Candidate frame pairs: camera centres at most this far apart (m)."
    )
    pair_max_angle_deg: float = Field(
        70.0, gt=0, le=180, description="...view directions at most this far apart (deg)."
    )
    pair_min_overlap: float = Field(
        0.3, ge=0, le=1, description="...and this share of each one's depth seen by the other."
    )
    max_partners: int = Field(20, ge=1, description="Most later partners a frame is paired with.")
    evaluate_gt_poses: bool = Field(
        True, description="Also associate with the sequence's own poses, to compare (metrics)."
    )


class EmbeddingConfig(Section):
    """The self-supervised embedding (``ssod train``, ``ssod embed``)."""

    kind: Literal["cnn", "frcnn"] = Field(
        "cnn", description="cnn: small CNN on crops, from scratch; frcnn: the paper's RoI head."
    )
    dim: int = Field(128, ge=2, description="Embedding dimension (L2-normalised).")
    crop_px: int = Field(64, ge=16, le=512, description="cnn: crop side (px).")
    crop_jitter_px: int = Field(4, ge=0, description="cnn: random shift of training crops (px).")
    crop_context: float = Field(0.1, ge=0, le=1, description="cnn: box widened by this share.")
    use_depth: bool = Field(False, description="cnn: add relative depth as a fourth channel.")
    colour_jitter: float = Field(
        0.25,
        ge=0,
        le=1,
        description="cnn: training crops' contrast gain within 1 ± this, brightness ± 0.4×this"
        " (0: colours kept as seen).",
    )
    width: int = Field(32, ge=4, description="cnn: channels of the first block.")
    frcnn_weights: Path | None = Field(
        None, description="frcnn: Faster R-CNN .pth file; null = torchvision's cache; 'random'."
    )
    frcnn_min_size: int = Field(
        800, ge=32, description="frcnn: images resized to this short side first (px)."
    )
    steps: int = Field(2000, ge=1, description="Training steps.")
    lr: float = Field(1e-4, gt=0, description="Adam learning rate.")
    lr_decay: float = Field(0.94, gt=0, le=1, description="Learning-rate decay factor...")
    lr_decay_every: int = Field(1000, ge=1, description="...applied every this many steps.")
    margin: float = Field(1.0, gt=0, description="Triplet margin.")
    negatives: Negatives = Field(
        "same_frame",
        description="same_frame: the paper's (one box of the anchor's frame apart from it);"
        " in_step: every such box among the step's crops; miner: PML semihard miner on"
        " association labels.",
    )
    objects_only: bool = Field(
        True,
        description="Train on the pairs whose two proposals look like objects (small, standing"
        " out of their surroundings; perception/objectness.py), not on pieces of furniture.",
    )
    object_min_score: float = Field(
        0.4, ge=0, description="objects_only: least proposal score (geometric: box fill share)."
    )
    object_max_extent_m: float = Field(
        0.35, gt=0, description="objects_only: most larger side of the box at its depth (m)."
    )
    object_min_standout: float = Field(
        0.3, ge=0, le=1, description="objects_only: least share of its surroundings behind it."
    )
    frames_per_step: int = Field(24, ge=2, description="Frames of a step: a location + partners.")
    min_crops: int = Field(64, ge=2, description="Least distinct proposals a step.")
    max_triplets: int = Field(64, ge=1, description="Most triplets a step.")
    checkpoint_every: int = Field(250, ge=1, description="Steps between checkpoints.")
    seed: int = Field(0, ge=0, description="Seed of sampling, augmentation and initialisation.")
    device: str = Field("auto", description="auto (CUDA when present), cpu or cuda[:N].")
    threads: int = Field(
        0,
        ge=0,
        description="CPU threads for torch (0 = every core ssod may use): the trained weights"
        " depend on it, so runs on machines of other core counts match only where it is set.",
    )


class PerceptionConfig(Section):
    """Proposals, association and the embedding."""

    proposals: ProposalsConfig = Field(default_factory=ProposalsConfig)
    association: AssociationConfig = Field(default_factory=AssociationConfig)
    embedding: EmbeddingConfig = Field(default_factory=EmbeddingConfig)


class MappingConfig(Section):
    """The mapping stage (``ssod map``): poses, keyframes and loops, the fused map."""

    poses: Literal["gt", "estimate", "refine"] = Field(
        "estimate", description="gt: the sequence's poses; estimate: from scratch; refine."
    )
    pose_threads: int = Field(
        1,
        ge=0,
        description="Open3D threads while poses are estimated and maps aligned: 1 makes them"
        " bit-identical run to run (its parallel ICP and odometry sum in the order threads"
        " finish); 0 = every core, faster, not reproducible.",
    )
    pose_workers: int = Field(
        0,
        ge=0,
        description="Threads registering independent pairs at once (a grid scan's moves, a"
        " tour's local edges and its loop checks from odometry's guess), Open3D held to"
        " pose_threads across them; with pose_threads 1 the poses are the same bits for any"
        " count. 0 = every core this process may use.",
    )
    odometry: OdometryConfig = Field(default_factory=OdometryConfig)
    graph: GraphConfig = Field(default_factory=GraphConfig)
    tsdf: TsdfConfig = Field(default_factory=TsdfConfig)


class DiscoveryConfig(Section):
    """Object discovery by mean-shift over one environment's embeddings (``ssod discover``)."""

    bandwidth: float = Field(
        0.25,
        gt=0,
        le=2,
        description="Mean-shift bandwidth (flat kernel); chosen on tuning worlds 16, 18 and 21"
        " with the 2,000-step embedding (the paper used 0.6 on its embedding; README).",
    )
    min_members: int = Field(8, ge=1, description="Clusters with fewer proposals are dropped.")
    part_inside: float = Field(
        0.8,
        ge=0,
        le=1,
        description="A cluster's member with at least this share of its box inside a bigger"
        " member's box of its frame, at an IoU under part_iou, is a part of that view (the"
        " proposals' scales give an object's whole box and its parts' boxes) and leaves the"
        " cluster before the least cluster size; 0 = off (README, discovery).",
    )
    part_iou: float = Field(
        0.5,
        gt=0,
        le=1,
        description="Two members of a frame at this IoU or more are two views of the whole,"
        " not a part and its whole (the 0.5 that puts a proposal on an instance).",
    )
    small_min_members: int = Field(
        2,
        ge=0,
        description="Clusters under min_members but of at least this many proposals are kept"
        " apart as small clusters (clusters.json 'small'): not discovered objects (not scored,"
        " not mapped), but offered for naming after the kept ones (ssod label, SSOD-Cluster's"
        " oracle), so an object seen in few frames can be named too; 0 (or min_members or"
        " more) = none. Chosen on tuning worlds 13-16, 18, 21, 25 and the demo house (README,"
        " SSOD-Cluster).",
    )
    objects_only: bool = Field(
        False,
        description="Cluster only the object-like proposals (perception.embedding's object_*"
        " thresholds); the rest stay unclustered. Off: on tuning worlds it cost more recall"
        " than it gained precision (README).",
    )
    place_radius_m: float = Field(
        0.4,
        ge=0,
        description="Split each appearance cluster into the places its members stand: members"
        " whose 3D centres (of their foreground depth, placed by the run's poses:"
        " trajectory.tum, else the sequence's) lie within this of one another (m), in a chain,"
        " stay together; 0 = appearance alone, as the paper. Chosen on tuning worlds 13 and 14.",
    )
    fragment_radius_m: float = Field(
        0.2,
        ge=0,
        description="Join the fragments of one object before the least cluster size drops them:"
        " clusters under min_members (once split by place) whose places (their members' median"
        " centre) lie within this of each other (m) and whose mean embeddings lie within"
        " fragment_bandwidths; 0 = off. Needs the places (place_radius_m > 0; README).",
    )
    fragment_bandwidths: float = Field(
        2.0,
        gt=0,
        description="Fragments join whose mean embeddings lie within this many bandwidths.",
    )
    place_depth_width: int = Field(
        160, ge=16, le=4096, description="Depth is downscaled to this width for the places (px)."
    )
    place_foreground_m: float = Field(
        0.15,
        gt=0,
        description="A box's place is the median of its points within this depth behind its"
        " nearest tenth (m).",
    )
    sweep: list[float] = Field(
        default_factory=lambda: [0.2, 0.25, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0],
        description="Bandwidths of the precision/recall curve (with annotations).",
    )
    chunk: int = Field(2048, ge=1, description="Seeds climbed at once (memory ~ chunk x N).")
    device: str = Field("auto", description="auto (CUDA when present), cpu or cuda[:N].")
    montage_clusters: int = Field(40, ge=1, description="Most clusters in the montage image.")
    montage_crops: int = Field(10, ge=1, description="Crops a cluster's row shows.")
    tsne_points: int = Field(3000, ge=0, description="Most points in the t-SNE plot (0 = none).")
    seed: int = Field(0, ge=0, description="Seed of the montage's and the t-SNE's sampling.")


class FewshotConfig(Section):
    """Few-shot detection from a training scan's run to a test scan's (``ssod fewshot``)."""

    shots: list[int] = Field(
        default_factory=lambda: [1, 3, 5, 10],
        description="k: labelled boxes per instance drawn from the training scan.",
    )
    draws: int = Field(
        3, ge=1, le=100, description="Random draws of the k boxes; mAP is their mean."
    )
    untrained_shots: list[int] = Field(
        default_factory=lambda: [1, 5],
        description="k of the nearest-neighbour baseline on the untrained embedder (a subset of"
        " shots; [] = none).",
    )
    supervised: bool = Field(
        True, description="Train the supervised baseline (the same network, labels, cross-entropy)."
    )
    supervised_shots: list[int] | None = Field(
        None,
        description="k of the supervised baseline (a non-empty subset of shots; null: every k of"
        " shots).",
    )
    supervised_steps: int = Field(
        300, ge=1, description="Training steps of the supervised baseline."
    )
    supervised_lr: float = Field(1e-3, gt=0, le=1, description="Its Adam learning rate.")
    supervised_batch: int = Field(
        64, ge=2, description="Boxes a step: half objects, half background."
    )
    head_c: float = Field(
        1.0, gt=0, description="SSOD-Cluster head: inverse L2 strength of the logistic regression."
    )
    background_iou: float = Field(
        0.3,
        ge=0,
        le=1,
        description="SSOD-Cluster: a proposal outside the named clusters is background when it"
        " overlaps no named proposal of its frame above this IoU.",
    )
    cluster_detector: Literal["members", "head", "prototypes", "frcnn"] = Field(
        "members",
        description="SSOD-Cluster's detector: members (a proposal takes its nearest named"
        " cluster member's class, score 2 - distance, less 2 where a background proposal lies"
        " nearer: background a class), head (logistic regression over the proposals'"
        " embeddings, background a class), prototypes (the nearest named cluster's mean"
        " embedding, score 2 - distance, no background class) or frcnn (Faster R-CNN's RPN"
        " and box head fine-tuned on the named clusters' boxes, as the paper; needs"
        " frcnn_weights).",
    )
    supervised_frcnn: bool = Field(
        False,
        description="Also the supervised baseline by Faster R-CNN fine-tuning on the k boxes"
        " (baseline.supervised_frcnn; one fine-tuning per k and draw; needs frcnn_weights).",
    )
    frcnn_weights: Path | None = Field(
        None,
        description="Faster R-CNN ResNet-50-FPN .pth the fine-tuning starts from; null ="
        " torchvision's cache; 'random' = random initialisation (tests only).",
    )
    frcnn_min_size: int = Field(
        800, ge=32, description="Fine-tuning: images resized to this short side first (px)."
    )
    frcnn_proposals: int = Field(
        300, ge=1, le=5000, description="Fine-tuned detector: RPN boxes an image at test time."
    )
    frcnn_steps: int = Field(500, ge=1, description="Fine-tuning: SGD steps of 2 frames.")
    frcnn_lr: float = Field(0.005, gt=0, le=1, description="Fine-tuning: SGD learning rate.")
    seed: int = Field(0, ge=0, description="Seed of the draws and the supervised training.")

    @field_validator("shots", "untrained_shots", "supervised_shots")
    @classmethod
    def _sorted_unique(cls, ks: list[int] | None) -> list[int] | None:
        # A k given twice is one k: the stage scores it once, and either spelling of the same
        # ks resolves to one config (one stage key).
        return None if ks is None else sorted(set(ks))

    @model_validator(mode="after")
    def _consistent_shots(self) -> FewshotConfig:
        if not self.shots or self.shots[0] < 1:
            raise ValueError("shots must be a non-empty list of k >= 1")
        # The baselines are scored on the draws of shots' ks: a k outside shots would be
        # silently skipped, so it is refused instead.
        for name in ("untrained_shots", "supervised_shots"):
            ks = getattr(self, name)
            if ks is not None and not set(ks) <= set(self.shots):
                raise ValueError(f"{name} {ks} must be a subset of shots {self.shots}")
        if self.supervised_shots == []:
            raise ValueError("supervised_shots must name at least one k (supervised: false"
                             " turns the baseline off)")  # fmt: skip
        return self


class ObjectMapConfig(Section):
    """Clusters as 3D objects in the map (``ssod export``) and what moved (``ssod moved``)."""

    poses: Literal["run", "gt"] = Field(
        "run",
        description="Poses the points are placed by: the run's (trajectory.tum, else the"
        " sequence's) or the sequence's ground truth.",
    )
    depth_width: int = Field(
        320, ge=16, le=4096, description="Depth is downscaled to this width for object points (px)."
    )
    foreground_m: float = Field(
        0.15,
        gt=0,
        description="A box's points are those within this depth behind its nearest tenth (m).",
    )
    voxel_m: float = Field(
        0.01,
        gt=0,
        description="Voxel of the object clouds (m); the cleaning's cost grows as"
        " its inverse cube.",
    )
    support_voxel_m: float = Field(
        0.02,
        gt=0,
        allow_inf_nan=False,
        description="Voxel in which an object's member views are counted (m).",
    )
    support_share: float = Field(
        0.1,
        ge=0,
        le=1,
        description="An object keeps the points in voxels at least this share of its member"
        " views (two at the least) put points in (0: every point).",
    )
    least_agreement: float = Field(
        0.8,
        ge=0,
        le=1,
        description="Objects whose points lie in such voxels in a lower share are dropped"
        " (views of different things: furniture, mixed clusters; 0: never).",
    )
    outlier_neighbours: int = Field(20, ge=1, description="Statistical outlier filter: neighbours.")
    outlier_std_ratio: float = Field(
        2.0, gt=0, description="Statistical outlier filter: spread (standard deviations) kept."
    )
    component_eps_m: float = Field(
        0.03, gt=0, description="DBSCAN radius of the largest-component step (m)."
    )
    component_min_points: int = Field(10, ge=1, description="DBSCAN's least points of a core.")
    min_points: int = Field(30, ge=4, description="Objects with fewer cleaned points are dropped.")
    max_extent_m: float = Field(
        0.6, gt=0, description="Objects with a longer side are dropped (not household objects, m)."
    )
    merge_overlap: float = Field(
        0.3,
        gt=0,
        le=1,
        description="Objects merge where their axis-aligned boxes' 3D IoU is this or more.",
    )
    merge_view_iou: float = Field(
        0.45,
        ge=0,
        le=1,
        description="Two clusters with proposals in common frames merge only where, in those"
        " frames, their boxes overlap at least this much (median best 2D IoU): two things seen"
        " side by side in one frame are two objects (0 = 3D overlap alone).",
    )
    merge_group_inside: float = Field(
        0.7,
        ge=0,
        le=1,
        description="A cluster whose box holds two clusters seen apart (each with this share of"
        " its box's volume inside or more) spans a group of objects, and merges with neither"
        " (0 = off).",
    )
    moved_max_embedding_distance: float = Field(
        0.8, gt=0, le=2, description="ssod moved: farthest mean embeddings of one object's views."
    )
    moved_stay_radius_m: float = Field(
        0.1, gt=0, description="ssod moved: an object that moved less than this stayed (m)."
    )
    moved_position_weight: float = Field(
        0.1, ge=0, description="ssod moved: weight of position (per metre, up to 1 m) in matching."
    )
    moved_place_share: float = Field(
        0.5,
        ge=0,
        le=1,
        description="ssod moved: an object whose points scan B's depth still meets in this share"
        " of their views stayed, whatever matching said (0 = matching alone).",
    )
    moved_place_least: int = Field(
        50, ge=1, description="ssod moved: least point-views of that check to decide on."
    )
    moved_place_tolerance_m: float = Field(
        0.04, gt=0, description="ssod moved: depth within this (plus 2 % of it) meets a point (m)."
    )
    moved_arrival_share: float = Field(
        0.2,
        ge=0,
        le=1,
        description="ssod moved: a move the place check would undo stands where scan A's depth"
        " met under this share of the point-views of the B object it was matched to (at least"
        " moved_place_least): its new place lay empty, so it arrived there (0 = the place"
        " check alone).",
    )
    moved_look_least: int = Field(
        3,
        ge=0,
        description="ssod moved: an object B's depth still meets in place has not stayed where,"
        " in this many views or more, B's proposals over its place lie (median) farther than"
        " moved_look_distance from its embedding: something else stands there (0 = depth alone).",
    )
    moved_look_distance: float = Field(
        1.2,
        gt=0,
        le=2,
        description="ssod moved: embedding distance beyond which what covers an object's place"
        " in B is something else (unit vectors: 1.41 is orthogonal).",
    )
    moved_look_iou: float = Field(
        0.5,
        gt=0,
        le=1,
        description="ssod moved: least IoU of a proposal of B with the box of an object's points"
        " seen in place, for that proposal to show what stands there.",
    )


class SsodConfig(Section):
    """Everything ssod can be told; ``ssod config`` prints it resolved."""

    reader: ReaderConfig = Field(default_factory=ReaderConfig)
    mapping: MappingConfig = Field(default_factory=MappingConfig)
    perception: PerceptionConfig = Field(default_factory=PerceptionConfig)
    discovery: DiscoveryConfig = Field(default_factory=DiscoveryConfig)
    fewshot: FewshotConfig = Field(default_factory=FewshotConfig)
    objects: ObjectMapConfig = Field(default_factory=ObjectMapConfig)
    synth: SynthConfig = Field(default_factory=SynthConfig)
    bench: BenchConfig = Field(default_factory=BenchConfig)
    batch: BatchConfig = Field(default_factory=BatchConfig)


def load_config(path: Path | None = None, base: dict | None = None) -> SsodConfig:
    """The config in the YAML file ``path`` over ``base`` (a preset, such as ``DEMO_PRESET``)
    over the defaults."""
    if path is None:
        return validated(base or {}, "preset")
    path = Path(path)
    data = read_yaml(path, "config file") or {}
    if not isinstance(data, dict):
        raise InputError(path, "config must be a mapping of sections")
    # A section whose lines are all commented out reads as null: it means "the defaults".
    data = {k: {} if v is None else v for k, v in data.items()}
    return validated(merged(base or {}, data), path)


def read_yaml(path: Path, what: str):
    """The YAML document in ``path`` (a ``what``: a config file, a manifest); every way it
    cannot be read is one InputError naming the file (and the line, for bad YAML)."""
    path = Path(path)
    try:
        return yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise InputError(path, f"{what} does not exist") from None
    except IsADirectoryError:
        raise InputError(path, f"is a folder, not a {what}") from None
    except OSError as err:
        raise InputError(path, f"cannot be read: {err.strerror or err}") from None
    except UnicodeDecodeError:
        raise InputError(path, "not a text file (expected UTF-8 YAML)") from None
    except yaml.YAMLError as err:
        line = getattr(getattr(err, "problem_mark", None), "line", None)
        raise InputError(path, "not valid YAML", None if line is None else line + 1) from None


def first_problem(err: ValidationError, whole: str = "config") -> str:
    """A pydantic error as one line: where (dotted) and what, and how many more there are."""
    first = err.errors()[0]
    where = ".".join(str(p) for p in first["loc"]) or whole
    more = f" (and {err.error_count() - 1} more)" if err.error_count() > 1 else ""
    # A validator's own ValueError: its message as raised, without pydantic's "Value error, ".
    what = str(first["ctx"]["error"]) if first["type"] == "value_error" else first["msg"]
    return f"{where}: {what}{more}"


def merged(base: dict, over: dict) -> dict:
    """``over`` on top of ``base``, nested mappings merged key by key."""
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merged(out[key], value)
        else:
            out[key] = value
    return out


# What ``ssod bench`` changes from the defaults, so three houses fit in 45 minutes on two cores:
# the supervised baseline at k = 1 only, 100 steps. Training is the default's 2,000 steps: the
# figures after it are those of the embedding a user gets (on tuning worlds 16, 18, 19, 21, 22
# at two training seeds, 400 steps left retrieval, SSOD-Cluster and discovery's precision
# lower; README). Six few-shot draws, not the default's three: one draw's SSOD-Dist k = 1 moves
# by 0.03-0.05 mAP on tuning worlds 16 and 18, and a draw costs ~14 s a house.
BENCH_PRESET: dict = {
    "fewshot": {"draws": 6, "supervised_shots": [1], "supervised_steps": 100},
}

# A fifth of the default's training, for the runs that must fit in ten minutes on two cores.
SHORT_TRAINING: dict = {"perception": {"embedding": {"steps": 400, "lr_decay_every": 200}}}

# ``ssod bench --quick``, a smoke test of ten minutes: two few-shot draws.
BENCH_QUICK_PRESET: dict = merged(merged(BENCH_PRESET, SHORT_TRAINING), {"fewshot": {"draws": 2}})


# What ``ssod demo`` changes from the defaults so the whole pipeline fits in ten minutes on two
# cores (the README's figure): the quick bench's budget and the house; a --config file goes
# over it.
DEMO_PRESET: dict = merged(
    BENCH_QUICK_PRESET,
    {
        # Each scan's grid capture: the robot looks around at every place; the tour sees a few
        # rooms only. House 23 (two rooms, 32 instances) was picked among seeds 1-40 by how
        # many object views over the paper's size filter its grid scans hold (a projection
        # count, then the rendered annotations), with 300 frames in both scans, before any
        # stage ran on it: seed 0's four rooms leave 22 such boxes in scan 1 (README, "The
        # demo").
        "synth": {"seed": 23, "captures": ["grid"]},
        # The ground-truth-pose association beside the estimated one is `ssod compare`'s job.
        "perception": {"association": {"evaluate_gt_poses": False}},
    },
)


def validated(data: dict, source: str | Path = "<config>") -> SsodConfig:
    """``data`` checked against the tree; the first problem becomes one InputError line."""
    try:
        return SsodConfig.model_validate(data)
    except ValidationError as err:
        raise InputError(source, first_problem(err)) from None


def with_overrides(config: SsodConfig, section: str, **values) -> SsodConfig:
    """``config`` with fields of ``section`` (dotted for a nested one, e.g.
    ``perception.proposals``) replaced (None values are left alone), re-validated."""
    data = config.model_dump(mode="json")
    part = data
    for key in section.split("."):
        part = part[key]
    part.update({k: v for k, v in values.items() if v is not None})
    return validated(data, "command line")


def commented_yaml(model: BaseModel, indent: int = 0) -> str:
    """YAML of ``model`` with each field's description as a comment above it."""
    lines = []
    pad = " " * indent
    for name, field in type(model).model_fields.items():
        value = getattr(model, name)
        if field.description:
            lines.append(f"{pad}# {field.description}")
        if isinstance(value, BaseModel):
            # A section without a docstring gets no comment (rather than an IndexError).
            doc = next(iter((type(value).__doc__ or "").strip().splitlines()), "")
            lines.append(f"{pad}{name}:  # {doc}" if doc else f"{pad}{name}:")
            lines.append(commented_yaml(value, indent + 2))
        else:
            dumped = yaml.safe_dump({name: _plain(value)}, default_flow_style=True, width=1000)
            lines.append(pad + dumped.strip().removeprefix("{").removesuffix("}"))
    return "\n".join(lines)


def _plain(value):
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value
