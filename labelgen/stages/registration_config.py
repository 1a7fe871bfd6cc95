"""How a pair of stereo clouds is registered and when the result is trusted (paper Sec. III-A, eqs. 3-5).

The config of the three registration modules (labelgen.stages.registration, .normals and .gate) and
the choices derived from it. It imports neither open3d nor kiss-icp, so that the labelling config
tree (labelgen.config) loads without them.
"""

from __future__ import annotations

from dataclasses import dataclass

from labelgen.core import configtree
from labelgen.stages.guess import GUESSES

BACKENDS = ("o3d-point-to-plane", "o3d-gicp", "kiss-icp")  # the keys of labelgen.stages.registration.REGISTRATION
KERNELS = ("tukey", "huber", "none")
ICP_MODES = ("fallback", "always")
SAMPLINGS = ("stride", "voxel")
NORMALS = ("image", "open3d")


@dataclass(frozen=True)
class RegistrationConfig:
    """The registration of one pair: sampling, normals, ICP stages and the quality gate's limits.

    Stereo depth noise grows with z^2 and a street canyon barely constrains forward motion, so the
    defaults start from a tracked-feature PnP guess and keep it as the label (icp 'fallback': on
    stereo clouds ICP pulls small steps towards zero); ICP runs where PnP has no solution, in one
    stage with a tight Tukey kernel on a pixel-strided cloud (voxel averages bias it). The clouds
    score the label for the gate either way. Distances in m; the ICP stages run coarse to fine.
    """

    backend: str = "o3d-gicp"  # a REGISTRATION key
    guess: str = "pnp"  # a GUESSES key
    sampling: str = "stride"  # 'stride': every k-th point, at most max_points; 'voxel': voxel_size averages
    max_points: int = 10000
    voxel_size: float = 0.2  # m, also kiss-icp's map resolution
    normals: str | None = None  # 'image' (the depth image's windows) or 'open3d' (KD-tree); None: normals_source
    normal_window: int = 2  # 'image': a (2 normal_window + 1)^2 window of the flow stage's grid
    normal_radius: float = 0.5  # m, the 'open3d' neighbourhood
    normal_neighbours: int | None = None  # at most this many in it; None: normal_neighbours()
    max_correspondence_distance: tuple[float, ...] = (0.2,)  # m, one ICP stage each; the gate scores the last
    kernel: str = "tukey"  # robust kernel: 'tukey', 'huber' or 'none'
    kernel_scale: tuple[float, ...] = (0.02,)  # its scale per stage (m point-to-plane; GICP: whitened, unitless)
    max_iterations: int = 10  # per stage
    kiss_threads: int = 0  # 0: all cores
    min_fitness: float = 0.15  # gate: inlier fraction of the current cloud (movers bring it down)
    max_inlier_rmse: float = 0.035  # gate: m, point-to-plane RMS over the best-fitting rmse_share of inliers
    rmse_share: float = 0.5  # so that a mover off the static scene's planes does not fail a right pose
    min_inliers: int = 1000  # gate
    max_translation_jump: float = 0.3  # gate: m, translation against the previous pair's T_prev_cur
    max_rotation_vs_gyro: float = 0.5  # gate: deg, rotation against the integrated gyro
    guided_below: int = 100  # 'pnp': track again through the first solution below this many near inliers (0: never)
    min_scale_inliers: int = 30  # gate with 'pnp': near PnP inliers, which fix the step's length
    icp: str = "fallback"  # 'fallback': ICP only where PnP has no solution; 'always': on every guess (the paper)

    def __post_init__(self) -> None:
        configtree.validate(self)  # also on its own: the registration functions take this config directly

    def problems(self) -> list[str]:
        """What is wrong with this config (empty list: nothing)."""
        out = []
        for what, name, table in (
            ("registration backend", self.backend, BACKENDS),
            ("initial-guess strategy", self.guess, GUESSES),
        ):
            if name not in table:
                out.append(f"unknown {what} '{name}'; expected one of: {', '.join(table)}")
        for name, value, allowed in (
            ("kernel", self.kernel, KERNELS),
            ("sampling", self.sampling, SAMPLINGS),
            ("icp", self.icp, ICP_MODES),
            ("normals", self.normals or NORMALS[0], NORMALS),  # None: normals_source chooses
        ):
            if value not in allowed:
                out.append(f"unknown registration.{name} '{value}'; expected one of: {', '.join(allowed)}")
        stages, scales = self.max_correspondence_distance, self.kernel_scale
        if not stages or len(scales) != len(stages) or min(*stages, *scales) <= 0:
            out.append(
                "max_correspondence_distance and kernel_scale need the same number of positive values (m), "
                f"found {stages} and {scales}"
            )
        positive = ("max_points", "voxel_size", "normal_window", "normal_radius", "max_iterations", "max_inlier_rmse")
        for name in (*positive, "max_translation_jump", "max_rotation_vs_gyro"):
            if not getattr(self, name) > 0:
                out.append(f"registration.{name} must be positive, found {getattr(self, name)}")
        if self.normal_neighbours is not None and not self.normal_neighbours > 0:
            out.append(f"registration.normal_neighbours must be positive or None, found {self.normal_neighbours}")
        for name in ("min_scale_inliers", "guided_below"):
            if getattr(self, name) < 0:
                out.append(f"registration.{name} must be >= 0, found {getattr(self, name)}")
        if not 0 < self.rmse_share <= 1:
            out.append(f"registration.rmse_share must be in (0, 1] (a share of the inliers), found {self.rmse_share}")
        if not 0 <= self.min_fitness <= 1 or self.min_inliers < 0 or self.kiss_threads < 0:
            out.append(
                "registration needs 0 <= min_fitness <= 1, min_inliers >= 0 and kiss_threads >= 0, found "
                f"{self.min_fitness}, {self.min_inliers}, {self.kiss_threads}"
            )
        return out


def normals_source(cfg: RegistrationConfig) -> str:
    """Where the clouds' normals come from (RegistrationConfig.normals): 'image' or 'open3d'."""
    if cfg.sampling != "stride":
        return "open3d"  # voxel averages are no pixels of the depth image
    if cfg.normals is not None:
        return cfg.normals
    return "image" if icp_is_fallback(cfg) else "open3d"


def normal_neighbours(cfg: RegistrationConfig) -> int:
    """At most how many neighbours an open3d normal is fitted to (RegistrationConfig.normal_neighbours):
    15 where the normals mostly score the gate, 30 where ICP runs on every pair (GICP's covariances)."""
    if cfg.normal_neighbours is not None:
        return cfg.normal_neighbours
    return 15 if icp_is_fallback(cfg) else 30


def icp_is_fallback(cfg: RegistrationConfig) -> bool:
    """Whether ICP runs only where PnP has no solution (guess 'pnp', icp 'fallback'), not on every pair."""
    return cfg.guess == "pnp" and cfg.icp == "fallback"
