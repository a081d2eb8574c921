"""The radar emulator: what the paper's millimetre-wave radar reports from the vehicle's pose.

Pure: no clock, no I/O. :meth:`RadarEmulator.step` is called with the *simulated* time and the
vehicle's true :class:`~sitl.world.pose.Pose` and returns the frames that fell due since the
last call, each with its targets and its bytes in the configured protocol
(:mod:`sitl.radar_encoder`); writing them anywhere is the caller's business
(:mod:`sitl.world.radar_port`).

**Geometry** (§2.2.1, Fig. 2b; Table 1). The radar sits at ``T_r = [0, L_r, H_r − H_u]`` in the
body frame (Eq. 4, ``[mounting]``) and looks along body ``+Y``; its frame is the body frame
(``x`` right, ``y`` forward, ``z`` up), so pitch and roll tilt the beam. For each obstacle of
the :class:`~sitl.world.scene.Scene` the return is the *nearest surface point* of the obstacle
inside the field of view — ``|azimuth| ≤ fov_azimuth_deg``, ``|elevation| ≤ fov_elevation_deg``,
``min_range_m ≤ range ≤ max_range_m`` — found over the exact nearest point of each part and a
grid over the part's face towards the radar (13 bearings × 0.25 m heights), so a pole that
half leaves the beam is seen at the edge that is still in it. One target per obstacle, at that
point's range, azimuth and elevation; radial velocity from the vehicle's velocity (obstacles are
static). Occlusion of one obstacle by another is not modelled.

**Noise and what a real radar does that a naive emulator does not** (:class:`RadarRealism`):

* range noise, Gaussian with σ = ``range_accuracy_m`` (Table 1: 0.05 m);
* angle jitter: azimuth (and elevation) noise σ = ``azimuth_sigma_deg`` plus
  ``width_jitter`` × the target's angular half-width: a tree canopy's return wanders over it;
* ground clutter: while the radar is below ``clutter_below_m`` above the ground, with
  probability ``clutter_rate`` per frame, 1–2 returns where the lower edge of the elevation FOV
  meets the ground (short range, low SNR);
* dropouts: with probability ``dropout_rate`` a frame is not sent at all;
* multipath: with probability ``multipath_rate`` per target, a second return via the ground
  bounce, at the mean of the direct and the reflected path (slightly longer range) and
  ``multipath_snr_drop_db`` weaker.

SNR is ``snr_at_10m_db`` of the obstacle kind − 40·log10(range / 10 m) (the radar equation's
R⁻⁴). **Determinism**: frame ``k`` draws from ``numpy.random.default_rng((seed, k))``, so a
frame's noise depends on the seed and its index only, not on how often ``step`` is called.

**Rate**: frame ``k`` falls due at ``t_start + k / rate_hz`` (Table 1: 90 Hz), ``t_start`` the
simulated time of the first step. Frames due at one step are measured at the pose of that
step; step at least at ``rate_hz`` (the simulator's physics rate is higher). More than
``max_catch_up`` frames due at once (a stalled caller) sends only the newest ones, counted in
``stats.late_skipped``: a radar does not buffer the past.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from avoidd.config.models import MountingConfig, RadarConfig
from avoidd.sensors.radar.base import RadarTarget
from sitl.radar_encoder import ld2451_frame, nra24_cycle, ti_mmwave_frame
from sitl.world.pose import Pose, body_to_ned
from sitl.world.scene import Cylinder, Obstacle, Scene

Vec = npt.NDArray[np.float64]

_BEARINGS = np.linspace(-0.5 * math.pi, 0.5 * math.pi, 13)  # over the half facing the radar
_HEIGHT_STEP_M = 0.25


class RadarEmulatorError(ValueError):
    """A misuse of the emulator: ``what`` went wrong, with the offending ``value``."""

    def __init__(self, what: str, value: object) -> None:
        super().__init__(f"radar emulator: {what} (got {value!r})")
        self.what = what
        self.value = value


@dataclass(frozen=True, slots=True)
class RadarRealism:
    """The imperfections of a real radar (module docstring); :meth:`ideal` turns them off."""

    range_noise: bool = True
    azimuth_sigma_deg: float = 0.5
    width_jitter: float = 0.3
    clutter_below_m: float = 1.5
    clutter_rate: float = 0.3
    clutter_snr_db: float = 6.0
    dropout_rate: float = 0.01
    multipath_rate: float = 0.15
    multipath_snr_drop_db: float = 8.0
    snr_at_10m_db: dict[str, float] = field(
        default_factory=lambda: {"pole": 18.0, "tree": 24.0})

    def __post_init__(self) -> None:
        for name in ("clutter_rate", "dropout_rate", "multipath_rate"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise RadarEmulatorError(f"{name} must be a probability in [0, 1]", value)
        for name in ("azimuth_sigma_deg", "width_jitter", "clutter_below_m"):
            if not getattr(self, name) >= 0.0:
                raise RadarEmulatorError(f"{name} must be >= 0", getattr(self, name))

    @classmethod
    def ideal(cls) -> RadarRealism:
        """A naive radar: exact geometry, no noise, no clutter, no dropouts, no multipath."""
        return cls(range_noise=False, azimuth_sigma_deg=0.0, width_jitter=0.0,
                   clutter_rate=0.0, dropout_rate=0.0, multipath_rate=0.0)


@dataclass(frozen=True, slots=True)
class Return:
    """One noiseless obstacle return: the target, the obstacle, its angular half-width (rad)."""

    target: RadarTarget
    obstacle: Obstacle
    half_width_rad: float


@dataclass(frozen=True, slots=True)
class EmittedFrame:
    """A frame that fell due: simulated time ``t_s``, index ``k``, targets and wire bytes."""

    t_s: float
    index: int
    targets: tuple[RadarTarget, ...]
    data: bytes


@dataclass(slots=True)
class EmulatorStats:
    """``due``: frames whose time came; ``sent``: returned by ``step``; ``dropouts``: missed
    on purpose (:attr:`RadarRealism.dropout_rate`); ``late_skipped``: not sent because the
    caller fell behind; ``clutter``/``multipath``: extra returns added."""

    due: int = 0
    sent: int = 0
    dropouts: int = 0
    late_skipped: int = 0
    clutter: int = 0
    multipath: int = 0


Encoder = Callable[[Sequence[RadarTarget], int], bytes]


def _encode_ti(targets: Sequence[RadarTarget], index: int) -> bytes:
    return ti_mmwave_frame(targets, frame_number=index & 0xFFFFFFFF)


def _encode_nra24(targets: Sequence[RadarTarget], index: int) -> bytes:
    # 1T1R: range and velocity only; the wire carries -35..+67 m/s and at most 255 targets.
    clipped = [RadarTarget(t.range_m, 0.0, None,
                           min(max(t.velocity_mps or 0.0, -35.0), 67.0), None)
               for t in targets[:255]]
    return nra24_cycle(clipped)


def _encode_ld2451(targets: Sequence[RadarTarget], index: int) -> bytes:
    kept = [RadarTarget(t.range_m, max(-math.radians(127), min(t.azimuth_rad, math.radians(127))),
                        None, max(-70.0, min(t.velocity_mps or 0.0, 70.0)))
            for t in targets if round(t.range_m) <= 0xFF][:0xFF]
    return ld2451_frame(kept)


ENCODERS: dict[str, Encoder] = {
    "ti-mmwave": _encode_ti, "nra24": _encode_nra24, "ld2451": _encode_ld2451,
}


class RadarEmulator:
    """The radar of ``radar`` mounted per ``mounting``, looking at ``scene``; see the module
    docstring. ``max_catch_up`` frames at most per step."""

    def __init__(
        self,
        scene: Scene,
        radar: RadarConfig,
        mounting: MountingConfig,
        *,
        seed: int = 0,
        realism: RadarRealism | None = None,
        max_catch_up: int = 4,
    ) -> None:
        if seed < 0:
            raise RadarEmulatorError("seed must be >= 0", seed)
        if max_catch_up < 1:
            raise RadarEmulatorError("max_catch_up must be >= 1", max_catch_up)
        self.scene = scene
        self.radar = radar
        self.mounting = mounting
        self.seed = seed
        self.realism = realism if realism is not None else RadarRealism()
        self.max_catch_up = max_catch_up
        self.stats = EmulatorStats()
        self._encode = ENCODERS[radar.protocol]
        self._az_half = math.radians(radar.fov_azimuth_deg)
        self._el_half = math.radians(radar.fov_elevation_deg)
        self._offset: Vec = mounting.radar_translation_m
        self._t_start: float | None = None
        self._t_last = -math.inf
        self._next = 0

    @property
    def period_s(self) -> float:
        return 1.0 / self.radar.rate_hz

    @property
    def t_start(self) -> float | None:
        """The simulated time of the first step (frame 0), None before it."""
        return self._t_start

    # -- time ----------------------------------------------------------------------------------

    def step(self, t_s: float, pose: Pose) -> list[EmittedFrame]:
        """The frames due at simulated time ``t_s`` (seconds) not yet emitted, measured at
        ``pose``; dropped frames are left out (and counted)."""
        if not math.isfinite(t_s) or t_s < self._t_last:
            raise RadarEmulatorError("simulated time must be finite and never go back", t_s)
        self._t_last = t_s
        if self._t_start is None:
            self._t_start = t_s
        due_end = math.floor((t_s - self._t_start) * self.radar.rate_hz + 1e-9) + 1
        if due_end <= self._next:
            return []
        self.stats.due += due_end - self._next
        first = max(self._next, due_end - self.max_catch_up)
        self.stats.late_skipped += first - self._next
        self._next = due_end
        out: list[EmittedFrame] = []
        for k in range(first, due_end):
            rng = np.random.default_rng((self.seed, k))
            if rng.random() < self.realism.dropout_rate:
                self.stats.dropouts += 1
                continue
            targets = self.measure(pose, rng)
            out.append(EmittedFrame(self._t_start + k * self.period_s, k, targets,
                                    self._encode(targets, k)))
        self.stats.sent += len(out)
        return out

    # -- measurement ---------------------------------------------------------------------------

    def radar_position_ned(self, pose: Pose) -> Vec:
        return pose.position_ned + body_to_ned(pose) @ self._offset

    def returns(self, pose: Pose) -> list[Return]:
        """The noiseless return of each obstacle in the field of view, nearest first."""
        rot = body_to_ned(pose)
        origin = pose.position_ned + rot @ self._offset
        v_ned = pose.velocity_ned
        out: list[Return] = []
        for obstacle in self.scene.obstacles:
            best: tuple[float, Vec] | None = None
            half_width = 0.0
            for part in obstacle.parts():
                local = self._part_points(part, origin) @ rot  # NED offsets → radar frame rows
                rng_m = np.linalg.norm(local, axis=1)
                az = np.arctan2(local[:, 0], local[:, 1])
                el = np.arctan2(local[:, 2], np.hypot(local[:, 0], local[:, 1]))
                inside = ((np.abs(az) <= self._az_half) & (np.abs(el) <= self._el_half)
                          & (rng_m >= self.radar.min_range_m) & (rng_m <= self.radar.max_range_m))
                if not inside.any():
                    continue
                i = int(np.argmin(np.where(inside, rng_m, np.inf)))
                axis_dist = math.hypot(part.north - origin[0], part.east - origin[1])
                half_width = max(half_width, math.asin(min(1.0, part.radius / max(axis_dist,
                                                                                   1e-9))))
                if best is None or rng_m[i] < best[0]:
                    best = (float(rng_m[i]), local[i])
            if best is None:
                continue
            range_m, p = best
            los_ned = rot @ (p / range_m)
            out.append(Return(
                RadarTarget(
                    range_m=range_m,
                    azimuth_rad=math.atan2(p[0], p[1]),
                    elevation_rad=math.atan2(p[2], math.hypot(p[0], p[1])),
                    velocity_mps=-float(v_ned @ los_ned),
                    snr_db=self._snr(obstacle.kind, range_m),
                ),
                obstacle, half_width))
        out.sort(key=lambda r: r.target.range_m)
        return out

    def measure(self, pose: Pose, rng: np.random.Generator) -> tuple[RadarTarget, ...]:
        """One frame's targets: :meth:`returns` with noise, multipath and clutter, by range."""
        real = self.realism
        sigma_r = self.radar.range_accuracy_m if real.range_noise else 0.0
        origin = self.radar_position_ned(pose)
        height = self.scene.up(float(origin[2]))
        out: list[RadarTarget] = []
        for ret in self.returns(pose):
            t = ret.target
            sigma_a = math.radians(real.azimuth_sigma_deg) + real.width_jitter * ret.half_width_rad
            noisy = RadarTarget(
                range_m=max(0.0, t.range_m + sigma_r * float(rng.standard_normal())),
                azimuth_rad=t.azimuth_rad + sigma_a * float(rng.standard_normal()),
                elevation_rad=(t.elevation_rad or 0.0)
                + math.radians(real.azimuth_sigma_deg) * float(rng.standard_normal()),
                velocity_mps=t.velocity_mps,
                snr_db=t.snr_db,
            )
            out.append(noisy)
            if rng.random() < real.multipath_rate:
                out.append(self._multipath(noisy, height, rng))
        if height < real.clutter_below_m and rng.random() < real.clutter_rate:
            out.extend(self._clutter(pose, origin, rng))
        out = [t for t in out if self.radar.min_range_m <= t.range_m <= self.radar.max_range_m]
        return tuple(sorted(out, key=lambda t: t.range_m))

    # -- helpers -------------------------------------------------------------------------------

    def _part_points(self, part: Cylinder, origin: Vec) -> Vec:
        """NED offsets from the radar to candidate surface points of ``part``."""
        n0, e0 = float(origin[0]), float(origin[1])
        up0 = self.scene.up(float(origin[2]))
        exact = part.nearest_point(n0, e0, up0)
        facing = math.atan2(n0 - part.north, e0 - part.east)  # angle of the radar from the axis
        count = max(2, math.ceil((part.top_up - part.bottom_up) / _HEIGHT_STEP_M) + 1)
        heights = np.append(np.linspace(part.bottom_up, part.top_up, count), exact[2])
        bearings = facing + _BEARINGS
        north = part.north + part.radius * np.sin(bearings)
        east = part.east + part.radius * np.cos(bearings)
        grid_n = np.repeat(north[None, :], len(heights), axis=0).ravel()
        grid_e = np.repeat(east[None, :], len(heights), axis=0).ravel()
        grid_u = np.repeat(heights[:, None], len(bearings), axis=1).ravel()
        n = np.append(grid_n, exact[0]) - n0
        e = np.append(grid_e, exact[1]) - e0
        d = -(np.append(grid_u, exact[2]) - up0)
        return np.stack([n, e, d], axis=1)

    def _snr(self, kind: str, range_m: float) -> float:
        return self.realism.snr_at_10m_db.get(kind, 15.0) - 40.0 * math.log10(
            max(range_m, 0.1) / 10.0)

    def _multipath(self, t: RadarTarget, height: float, rng: np.random.Generator) -> RadarTarget:
        """The ground-bounce echo: half of direct + reflected path, ``multipath_snr_drop_db``
        weaker (the target's height from its elevation)."""
        self.stats.multipath += 1
        el = t.elevation_rad or 0.0
        horizontal = t.range_m * math.cos(el)
        target_h = max(0.0, height + t.range_m * math.sin(el))
        reflected = math.hypot(horizontal, height + target_h)
        extra = max(0.1, 0.5 * (reflected - t.range_m))
        return RadarTarget(
            range_m=t.range_m + extra,
            azimuth_rad=t.azimuth_rad + math.radians(self.realism.azimuth_sigma_deg)
            * float(rng.standard_normal()),
            elevation_rad=-el,
            velocity_mps=t.velocity_mps,
            snr_db=None if t.snr_db is None else t.snr_db - self.realism.multipath_snr_drop_db,
        )

    def _clutter(self, pose: Pose, origin: Vec, rng: np.random.Generator) -> list[RadarTarget]:
        """Returns from where the lower edge of the elevation FOV meets the ground."""
        rot = body_to_ned(pose)
        out: list[RadarTarget] = []
        for _ in range(int(rng.integers(1, 3))):
            az = float(rng.uniform(-self._az_half, self._az_half))
            el = -self._el_half * float(rng.uniform(0.85, 1.0))
            d_radar = np.array([math.cos(el) * math.sin(az), math.cos(el) * math.cos(az),
                                math.sin(el)])
            d_ned = rot @ d_radar
            if d_ned[2] <= 1e-6:
                continue  # this edge of the beam does not point at the ground
            range_m = (self.scene.ground_down_m - float(origin[2])) / float(d_ned[2])
            if range_m <= 0.0:
                continue
            range_m *= float(rng.uniform(1.0, 1.15))  # the ground patch has depth
            out.append(RadarTarget(range_m, az, el, -float(pose.velocity_ned @ d_ned),
                                   self.realism.clutter_snr_db
                                   + float(rng.normal(0.0, 1.5))))
            self.stats.clutter += 1
        return out
