"""``avoidd bench fusion``: Table 4 of the paper (§3.2) on rendered scenes, real pole photos, speed.

**Table 4.** The paper's column (0.11 m across, 2.1 m tall) stands 3, 4 and 5 m from the radar
(its near face; the paper measures "the distance from the radar and camera to the obstacle").
Each scene is drawn by :mod:`avoidd.bench.scene` with the configured camera and mounting, the
column at a random bearing within ±10° (seeded), and the radar's reading is the true range plus
Gaussian noise of σ = 5 cm (Table 1's range accuracy) and the true bearing plus σ = 1° (our
choice, half the 2° the contour search allows for). :func:`avoidd.perception.contour.extract`
then gives the distance, the bearing, the height and the diameter. Errors are
``|measured − set| / set``; each distance reports the mean and the worst over its seeds, and the
signed mean (the paper's measurements all came out short).

*What is scored.* The **distance** is the radar's range: the camera does not refine it, so its
error is the injected radar noise and nothing of the method; it is printed (as the radar's own
noise) beside the paper's figure, never as a target. What the camera adds is scored: the
**bearing** (from the contour's axis; the radar's own error is printed beside it), the **height**
and the **diameter** — the mean error per distance, and the worst *undersizing* of any scene
(an obstacle measured narrower than it is is flown closer than planned; a wider one only costs
detour). A diameter that is the radar-only fallback (an outline never seen from both sides) is
counted and reported, not scored as a measurement: it is the conservative size by design.

*The loop's path.* Every scene is measured twice: as above, on the rendered colour image at full
resolution (the method), and as the fusion loop sees a frame (:mod:`avoidd.perception.loop`):
JPEG-encoded at quality LOOP_JPEG_QUALITY (the simulator's camera stream's), only the luma
decoded, at the reduction :func:`~avoidd.perception.contour.reduction_for` picks for the radar's
range (half resolution at 3 and 4 m, full at 5 m). Both are printed and both are scored, so a
cheaper decoding that cost accuracy would show as a MISS.

*Poses.* The paper does not give the pose of its validation. **Hover**: the body origin 1.0 m
above the ground (camera 1.14 m, radar 0.86 m); the whole column is in view at all three
distances. **Standing** as in §3.1: the camera is 0.46 m above the ground, and at 3 m a level
camera with the L515's 43° vertical view sees only the lowest 1.8 m of a 2.1 m column. Its top
is out of the picture (the rendered truth says so, scene by scene), so no method can measure
that height: those scenes are scored on being flagged ``clipped`` (the height a lower bound) in
every case, and their heights are left out of the height target. That is also what the daemon
relies on: its avoidance plans around every obstacle in the horizontal plane whatever its
height (a disc of the measured width), so a lower-bound height never lets it fly over one.

**Real photos.** ``shared/data/obstacles/poles/small`` (the six pole photos at a quarter of
their size; the annotated boxes ÷ 4, as its README says). They come with no radar and no camera
calibration, so a radar window cannot be computed. Two searches, both documented in the output:

* ``aimed`` stands in for a radar bearing: a window of all rows and the annotated pole's centre
  column ± its box width, the obstacle required to reach its centre column ± a quarter of the
  box width;
* ``blind`` searches the whole image and takes the tallest outline.

Each search runs on the photo as it is and on its luma decoded at half size (windows halved,
boxes doubled back), the reduction the fusion loop uses for near targets.

A *hit* is a detected box at least 90 % inside the annotated box (widened by the annotation's
±10 px tolerance) covering at least half its height; the IoU with the box is reported too (it is
low by design for poles with crossarms: the obstacle's box is the pole's width, the annotation
includes the crossarm).

**Speed.** Median wall time of one :func:`~avoidd.perception.contour.extract` on a 1920×1080
frame (the 3 m hover scene, whose search window is the widest), OpenCV held to one thread, and
the CPU use over that loop (process CPU time / wall time); the whole-frame search is timed for
comparison. The time-fusion loop on real sensors (§2.2.2: radar at 90 Hz, fused at the
camera's 30 Hz; the ≥ 29.5 Hz and < 35 % of one core targets) is run by
:mod:`avoidd.bench.fusion_loop`, whose cases and baseline this report prints.
"""

from __future__ import annotations

import json
import math
import platform
import statistics
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
import structlog

from avoidd.bench import fusion_loop
from avoidd.bench.scene import Column, Scene, radar_height, render
from avoidd.bench.target import Target
from avoidd.config.models import VehicleConfig
from avoidd.perception.contour import (
    ContourMatch,
    ContourParams,
    Extraction,
    SearchWindow,
    extract,
    find_contour,
    reduction_for,
)
from avoidd.perception.obstacle import BBox
from avoidd.perception.projection import Extrinsics
from avoidd.sensors.camera import CameraFrame

log = structlog.get_logger()

DISTANCES_M: tuple[float, ...] = (3.0, 4.0, 5.0)
COLUMN_DIAMETER_M = 0.11
COLUMN_HEIGHT_M = 2.1
HOVER_BODY_HEIGHT_M = 1.0
RANGE_SIGMA_M = 0.05
AZIMUTH_SIGMA_DEG = 1.0
BEARING_SPREAD_DEG = 10.0
ANNOTATION_TOLERANCE_PX = 10.0  # the README's ±10 px for small/

#: Table 4: per set distance, (set mm, measured mm, error %) for distance, height, diameter.
PAPER_TABLE4: dict[float, dict[str, tuple[float, float, float]]] = {
    3.0: {"distance": (3000, 2916, 2.8), "height": (2100, 1908, 9.1),
          "diameter": (110, 85, 22.7)},
    4.0: {"distance": (4000, 3738, 6.6), "height": (2100, 1825, 13.1),
          "diameter": (110, 83, 24.5)},
    5.0: {"distance": (5000, 4591, 8.2), "height": (2100, 1712, 18.5),
          "diameter": (110, 80, 27.3)},
}
#: This project's targets for the worst distance's mean error, percent (the distance is the
#: radar's own noise and has none: see the module docstring).
TARGET_PCT: dict[str, float] = {"height": 5.0, "diameter": 10.0}
#: No scene's diameter measured more than this much too narrow, percent.
TARGET_UNDERSIZE_PCT = 5.0
#: The camera-refined bearing's worst mean error, degrees (the radar's σ is 1°).
TARGET_BEARING_DEG = 0.3
#: Scenes whose column top is out of view that must be flagged ``clipped``, percent.
TARGET_CLIPPED_PCT = 100.0
TARGET_MEDIAN_MS = 10.0
#: The loop's path encodes each scene as the simulator's camera stream does.
LOOP_JPEG_QUALITY = 90
#: The reduction of the photos' second search (module docstring, "Real photos").
PHOTO_REDUCTION = 2
QUANTITIES: tuple[str, ...] = ("distance", "height", "diameter")


@contextmanager
def one_thread() -> Iterator[None]:
    """OpenCV on one thread for the duration (the per-core figure the target is about)."""
    before = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        yield
    finally:
        cv2.setNumThreads(before)


def column_scene(vehicle: VehicleConfig, distance_m: float, azimuth_rad: float, *,
                 body_height_m: float, seed: int) -> Scene:
    """The paper's column at ``distance_m`` and bearing, from the vehicle at ``body_height_m``."""
    return render(Column(distance_m, azimuth_rad, COLUMN_DIAMETER_M, COLUMN_HEIGHT_M),
                  camera=vehicle.camera, extrinsics=Extrinsics.from_config(vehicle.mounting),
                  radar_height_m=radar_height(vehicle.mounting, body_height_m), seed=seed)


def _errors_pct(measured: float, true: float) -> float:
    return 100.0 * (measured - true) / true


def loop_extract(image: npt.NDArray[np.uint8], range_m: float, azimuth_rad: float, *,
                 vehicle: VehicleConfig, params: ContourParams) -> Extraction:
    """One scene as the fusion loop measures a frame: JPEG at LOOP_JPEG_QUALITY, the luma
    decoded at the reduction chosen for the radar's range (module docstring)."""
    ext = Extrinsics.from_config(vehicle.mounting)
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, LOOP_JPEG_QUALITY])
    if not ok:
        msg = f"JPEG encoding failed for an image of shape {image.shape}"
        raise ValueError(msg)
    frame = CameraFrame(0.0, 1, jpeg=np.asarray(buf, dtype=np.uint8).reshape(-1))
    r = reduction_for(range_m, azimuth_rad, extrinsics=ext, camera=vehicle.camera,
                      params=params)
    return extract(frame.contour_image(r), range_m, azimuth_rad, extrinsics=ext,
                   camera=vehicle.camera, params=params, reduction=r)


def _scene_row(ex: Extraction, scene: Scene, distance: float, *, seed: int, bearing: float,
               radar_bearing: float) -> dict[str, Any]:
    o = ex.obstacle
    # Truth: the column's top is inside the picture (not at its top border).
    top_in_view = scene.bbox_px is not None and scene.bbox_px[1] > 2
    measured_width = ex.match is not None and ex.match.two_sided_rows > 0
    return {
        "seed": seed, "bearing_deg": math.degrees(bearing),
        "radar_bearing_deg": math.degrees(radar_bearing),
        "distance_m": o.range_m, "height_m": o.height_m, "diameter_m": o.width_m,
        "azimuth_deg": math.degrees(o.azimuth_rad), "source": o.source,
        "clipped": o.clipped, "bbox_px": list(o.bbox_px) if o.bbox_px else None,
        "top_in_view": top_in_view, "reduction": ex.reduction,
        "width_source": "measured" if measured_width else "fallback",
        "true_bbox_px": list(scene.bbox_px) if scene.bbox_px else None,
        "errors_pct": {
            "distance": _errors_pct(o.range_m, distance),
            "height": _errors_pct(o.height_m, COLUMN_HEIGHT_M),
            "diameter": _errors_pct(o.width_m, COLUMN_DIAMETER_M)},
    }


def table4_pose(vehicle: VehicleConfig, *, body_height_m: float, seeds: int,
                first_seed: int = 0) -> dict[str, Any]:
    """Every distance of Table 4 on ``seeds`` scenes each, from one vehicle pose: ``groups``
    on the colour image at full resolution, ``loop.groups`` through the loop's path."""
    ext = Extrinsics.from_config(vehicle.mounting)
    params = ContourParams.for_radar(vehicle.radar)
    groups, loop_groups = [], []
    for distance in DISTANCES_M:
        scenes: list[dict[str, Any]] = []
        loop_scenes: list[dict[str, Any]] = []
        for k in range(seeds):
            seed = first_seed + 1000 * int(distance) + k
            rng = np.random.default_rng(seed)
            bearing = math.radians(rng.uniform(-BEARING_SPREAD_DEG, BEARING_SPREAD_DEG))
            scene = column_scene(vehicle, distance, bearing, body_height_m=body_height_m,
                                 seed=seed)
            measured_range = distance + rng.normal(0.0, RANGE_SIGMA_M)
            radar_bearing = bearing + math.radians(rng.normal(0.0, AZIMUTH_SIGMA_DEG))
            ex = extract(scene.image, measured_range, radar_bearing, extrinsics=ext,
                         camera=vehicle.camera, params=params)
            looped = loop_extract(scene.image, measured_range, radar_bearing, vehicle=vehicle,
                                  params=params)
            for rows, found in ((scenes, ex), (loop_scenes, looped)):
                rows.append(_scene_row(found, scene, distance, seed=seed, bearing=bearing,
                                       radar_bearing=radar_bearing))
        groups.append({"distance_m": distance, "scenes": scenes,
                       "summary": _summary(scenes, distance)})
        loop_groups.append({"distance_m": distance, "scenes": loop_scenes,
                            "summary": _summary(loop_scenes, distance)})
        log.info("bench.fusion_group", distance_m=distance, body_height_m=body_height_m,
                 scenes=len(scenes))
    return {"body_height_m": body_height_m,
            "camera_height_m": body_height_m + vehicle.mounting.h_c_m - vehicle.mounting.h_u_m,
            "radar_height_m": radar_height(vehicle.mounting, body_height_m), "groups": groups,
            "loop": {"jpeg_quality": LOOP_JPEG_QUALITY, "groups": loop_groups}}


def _summary(scenes: list[dict[str, Any]], distance: float) -> dict[str, Any]:
    out: dict[str, Any] = {
        "fused": sum(s["source"] == "fused" for s in scenes),
        "clipped": sum(bool(s["clipped"]) for s in scenes), "scenes": len(scenes),
        "azimuth_error_deg_mean": statistics.fmean(
            abs(s["azimuth_deg"] - s["bearing_deg"]) for s in scenes),
        "radar_azimuth_error_deg_mean": statistics.fmean(
            abs(s["radar_bearing_deg"] - s["bearing_deg"]) for s in scenes),
    }
    true = {"distance": distance, "height": COLUMN_HEIGHT_M, "diameter": COLUMN_DIAMETER_M}
    for q in QUANTITIES:
        errs = [s["errors_pct"][q] for s in scenes]
        out[q] = {"set_mm": 1000 * true[q],
                  "measured_mm_mean": 1000 * statistics.fmean(s[f"{q}_m"] for s in scenes),
                  "error_pct_mean": statistics.fmean(abs(e) for e in errs),
                  "error_pct_max": max(abs(e) for e in errs),
                  "error_pct_signed_mean": statistics.fmean(errs)}
    in_view = [s for s in scenes if s["top_in_view"]]
    out["top_in_view"] = len(in_view)
    out["height_in_view_error_pct_mean"] = (statistics.fmean(
        abs(s["errors_pct"]["height"]) for s in in_view) if in_view else None)
    out_of_view = [s for s in scenes if not s["top_in_view"]]
    out["top_out_of_view_clipped"] = sum(bool(s["clipped"]) for s in out_of_view)
    measured = [s for s in scenes if s["width_source"] == "measured"]
    out["fallback_width"] = len(scenes) - len(measured)
    out["diameter_measured_error_pct_mean"] = (statistics.fmean(
        abs(s["errors_pct"]["diameter"]) for s in measured) if measured else None)
    out["diameter_undersize_pct_max"] = max(
        (max(0.0, -s["errors_pct"]["diameter"]) for s in scenes), default=0.0)
    bbox_err = [max(abs(a - b) for a, b in zip(s["bbox_px"], s["true_bbox_px"], strict=True))
                for s in scenes if s["source"] == "fused" and s["true_bbox_px"]]
    out["bbox_error_px_median"] = statistics.median(bbox_err) if bbox_err else None
    out["reductions"] = sorted({int(s.get("reduction", 1)) for s in scenes})
    return out


def _iou(a: Sequence[float], b: Sequence[float]) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def score_box(found: BBox, box: Sequence[float]) -> dict[str, Any]:
    """IoU, the fraction of ``found`` inside ``box`` (± tolerance), height coverage, hit."""
    tol = ANNOTATION_TOLERANCE_PX
    grown = (box[0] - tol, box[1] - tol, box[2] + tol, box[3] + tol)
    area = max(1, (found[2] - found[0])) * max(1, (found[3] - found[1]))
    ix = max(0.0, min(found[2], grown[2]) - max(found[0], grown[0]))
    iy = max(0.0, min(found[3], grown[3]) - max(found[1], grown[1]))
    inside = ix * iy / area
    cover = max(0.0, min(found[3], box[3]) - max(found[1], box[1])) / (box[3] - box[1])
    return {"iou": _iou(found, box), "inside": inside, "height_cover": cover,
            "hit": inside >= 0.9 and cover >= 0.5}


def photo_windows(image_shape: tuple[int, ...], box: Sequence[float]
                  ) -> dict[str, SearchWindow]:
    """The ``aimed`` and ``blind`` searches of the module docstring for one annotated pole."""
    height, width = image_shape[:2]
    bw, cx = box[2] - box[0], (box[0] + box[2]) / 2
    return {
        "aimed": SearchWindow.pixels(image_shape, (cx - bw, 0, cx + bw, height),
                                     band_u=(cx - bw / 4, cx + bw / 4)),
        "blind": SearchWindow.pixels(image_shape, (0, 0, width, height)),
    }


def photos(folder: Path | None, params: ContourParams | None = None) -> dict[str, Any]:
    """Contour extraction on the real pole photos against ``annotations.json``."""
    if folder is None:
        return {"skipped": "disabled"}
    notes = folder / "annotations.json"
    small = folder / "poles" / "small"
    if not notes.is_file() or not small.is_dir():
        return {"skipped": f"no pole photos at {folder} (only the development checkout has "
                           "../shared/data)"}
    p = params if params is not None else ContourParams()
    annotations = json.loads(notes.read_text(encoding="utf-8"))
    rows: list[dict[str, Any]] = []
    for key, entry in sorted(annotations.items()):
        if not key.startswith("obstacles/poles/"):
            continue
        path = small / Path(key).name
        read = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if read is None:
            rows.append({"image": path.name, "error": "unreadable"})
            continue
        image = np.asarray(read, dtype=np.uint8)
        box = [c / 4 for c in entry["objects"][0]["bbox"]]
        row: dict[str, Any] = {"image": path.name, "label": entry["objects"][0]["label"],
                               "box_px": box}
        jpeg = np.frombuffer(path.read_bytes(), dtype=np.uint8)
        half = CameraFrame(0.0, 1, jpeg=jpeg).contour_image(PHOTO_REDUCTION)
        r = PHOTO_REDUCTION
        for mode, window in photo_windows(image.shape, box).items():
            row[mode] = _photo_score(find_contour(image, window, p), box, 1)
        for mode, window in photo_windows(half.shape, [c / r for c in box]).items():
            row[f"{mode}_half"] = _photo_score(find_contour(half, window, p.reduced(r)), box, r)
        rows.append(row)
    scored = [r for r in rows if "error" not in r]
    summary = {mode: {"hits": sum(r[mode]["hit"] for r in scored), "images": len(scored),
                      "iou_mean": statistics.fmean(r[mode]["iou"] for r in scored)
                      if scored else 0.0} for mode in PHOTO_MODES}
    return {"folder": str(folder), "images": rows, "summary": summary,
            "half_reduction": PHOTO_REDUCTION}


#: The photos' searches: on the photo, and on its luma at half size.
PHOTO_MODES: tuple[str, ...] = ("aimed", "blind", "aimed_half", "blind_half")


def _photo_score(match: ContourMatch | None, box: Sequence[float], reduction: int
                 ) -> dict[str, Any]:
    """One search's result against the annotated box, its boxes in the photo's pixels."""
    if match is None:
        return {"found": False, "hit": False, "iou": 0.0}
    bbox = tuple(c * reduction for c in match.bbox_px)
    extent = [c * reduction for c in match.extent_px]
    return {"found": True, "bbox_px": list(bbox), "extent_px": extent,
            **score_box((bbox[0], bbox[1], bbox[2], bbox[3]), box)}


def speed(vehicle: VehicleConfig, frames: int) -> dict[str, Any]:
    """Per-frame extraction time on 1920×1080 (one OpenCV thread) and CPU use."""
    ext = Extrinsics.from_config(vehicle.mounting)
    params = ContourParams.for_radar(vehicle.radar)
    scene = column_scene(vehicle, DISTANCES_M[0], 0.0, body_height_m=HOVER_BODY_HEIGHT_M,
                         seed=7)
    image, cam = scene.image, vehicle.camera
    whole = SearchWindow.pixels(image.shape, (0, 0, image.shape[1], image.shape[0]))
    with one_thread():
        extract(image, DISTANCES_M[0], 0.0, extrinsics=ext, camera=cam, params=params)
        times = []
        wall0, cpu0 = time.perf_counter(), time.process_time()
        for _ in range(frames):
            t0 = time.perf_counter_ns()
            extract(image, DISTANCES_M[0], 0.0, extrinsics=ext, camera=cam, params=params)
            times.append((time.perf_counter_ns() - t0) / 1e6)
        wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
        full = []
        for _ in range(max(1, frames // 4)):
            t0 = time.perf_counter_ns()
            find_contour(image, whole, params)
            full.append((time.perf_counter_ns() - t0) / 1e6)
    ordered = sorted(times)
    return {"frames": frames, "image": f"{image.shape[1]}x{image.shape[0]}",
            "opencv_threads": 1, "median_ms": statistics.median(times),
            "p90_ms": ordered[min(len(ordered) - 1, int(0.9 * len(ordered)))],
            "cpu_use": cpu / wall if wall > 0 else float("nan"),
            "full_frame_median_ms": statistics.median(full)}


def accuracy_targets(pose: str, table: dict[str, Any]) -> list[Target]:
    """The accuracy targets of one pose (module docstring, "What is scored"), judged on what the
    camera adds: bearing, height where the top is in view, measured diameters, undersizing,
    and the ``clipped`` flag where the top is out of view."""
    groups = table["groups"]
    radar = statistics.fmean(g["summary"]["radar_azimuth_error_deg_mean"] for g in groups)
    out = [Target(f"bearing error (camera-refined; radar alone {radar:.2f}°), worst mean over "
                  f"3/4/5 m ({pose})",
                  max(g["summary"]["azimuth_error_deg_mean"] for g in groups),
                  TARGET_BEARING_DEG, "°")]
    heights = [(g["distance_m"], g["summary"]["height_in_view_error_pct_mean"]) for g in groups
               if g["summary"]["height_in_view_error_pct_mean"] is not None]
    if heights:
        where = "/".join(f"{d:.0f}" for d, _ in heights)
        out.append(Target(f"height error, worst mean over {where} m, top in view ({pose})",
                          max(e for _, e in heights), TARGET_PCT["height"], "%"))
    diameters = [g["summary"]["diameter_measured_error_pct_mean"] for g in groups
                 if g["summary"]["diameter_measured_error_pct_mean"] is not None]
    if diameters:
        out.append(Target(f"diameter error, worst mean over 3/4/5 m, measured widths ({pose})",
                          max(diameters), TARGET_PCT["diameter"], "%"))
    out.append(Target(f"diameter undersized, worst scene over 3/4/5 m ({pose})",
                      max(g["summary"]["diameter_undersize_pct_max"] for g in groups),
                      TARGET_UNDERSIZE_PCT, "%"))
    hidden = sum(g["summary"]["scenes"] - g["summary"]["top_in_view"] for g in groups)
    if hidden:
        flagged = sum(g["summary"]["top_out_of_view_clipped"] for g in groups)
        out.append(Target(f"top out of view flagged clipped, {hidden} scenes ({pose})",
                          100.0 * flagged / hidden, TARGET_CLIPPED_PCT, "%", at_least=True))
    return out


def radar_noise(table: dict[str, Any]) -> float:
    """The distance figure: the worst mean range error, i.e. the injected radar noise."""
    return float(max(g["summary"]["distance"]["error_pct_mean"] for g in table["groups"]))


def targets(hover: dict[str, Any], timing: dict[str, Any], loop: dict[str, Any] | None,
            standing: dict[str, Any] | None = None) -> list[Target]:
    """The fusion issue's targets: accuracy of what the camera adds in each pose, at full
    resolution and through the loop's path, the per-frame time, and the fusion loop's rate
    and CPU use."""
    out = accuracy_targets("hover", hover)
    if standing is not None:
        out.extend(accuracy_targets("standing", standing))
    for pose, table in (("hover", hover), ("standing", standing)):
        if table is not None and "loop" in table:
            out.extend(accuracy_targets(f"{pose}, loop path", table["loop"]))
    out.append(Target("per-frame extraction, 1920×1080, one thread, median",
                      timing["median_ms"], TARGET_MEDIAN_MS, "ms"))
    if loop is not None:
        out.append(Target("fusion loop rate, radar at 90 Hz, camera 30 fps, 1920×1080",
                          loop["camera_hz"], fusion_loop.TARGET_HZ, "Hz", at_least=True))
        out.append(Target("fusion loop CPU use, target inside the warning distance (every frame "
                          "decoded and extracted), % of one core",
                          100 * loop["cpu_use"], 100 * fusion_loop.CPU_TARGET, "%"))
        far = loop.get("cases", {}).get("far")
        if far is not None:
            out.append(Target(f"fusion loop CPU use, target {far['radar_range_m']:g} m (every "
                              "frame decoded and extracted at full resolution), % of one core",
                              100 * far["cpu_use"], 100 * fusion_loop.CPU_TARGET, "%"))
    return out


def run(vehicle: VehicleConfig, *, seeds: int = 10, with_standing: bool = True,
        photos_dir: Path | None = None, timing_frames: int = 200,
        loop_seconds: float = 5.0) -> dict[str, Any]:
    """The whole benchmark as one JSON-ready document (``loop_seconds=0`` skips the loop)."""
    hover = table4_pose(vehicle, body_height_m=HOVER_BODY_HEIGHT_M, seeds=seeds)
    standing = (table4_pose(vehicle, body_height_m=vehicle.mounting.h_u_m, seeds=seeds)
                if with_standing else None)
    timing = speed(vehicle, timing_frames)
    loop = fusion_loop.measure(vehicle, seconds=loop_seconds) if loop_seconds > 0 else None
    return {
        "benchmark": "fusion",
        "machine": {"python": platform.python_version(), "processor": platform.machine(),
                    "opencv": cv2.__version__, "numpy": np.__version__},
        "settings": {"seeds": seeds, "distances_m": list(DISTANCES_M),
                     "column_m": {"diameter": COLUMN_DIAMETER_M, "height": COLUMN_HEIGHT_M},
                     "radar_noise": {"range_sigma_m": RANGE_SIGMA_M,
                                     "azimuth_sigma_deg": AZIMUTH_SIGMA_DEG},
                     "bearing_spread_deg": BEARING_SPREAD_DEG,
                     "error": "|measured − set| / set per scene; mean and max over seeds"},
        "paper": {str(d): {q: dict(zip(("set_mm", "measured_mm", "error_pct"), v, strict=True))
                           for q, v in row.items()} for d, row in PAPER_TABLE4.items()},
        "table4": {"hover": hover, "standing": standing},
        "photos": photos(photos_dir),
        "speed": timing,
        "loop": loop,
        "targets": [t.as_dict() for t in targets(hover, timing, loop, standing)],
        "radar_noise": {"distance_error_pct_worst_mean": radar_noise(hover),
                        "range_sigma_m": RANGE_SIGMA_M},
        "notes": [
            "Distance is the radar's range; the camera does not refine it, so its error is the "
            f"simulated radar noise (σ = {100 * RANGE_SIGMA_M:.0f} cm) alone: printed, not a "
            "target.",
            "Both poses are scored on what the camera adds. Standing (§3.1) a level camera "
            "0.46 m up cannot see the top of a 2.1 m column 3 m away: that height cannot be "
            "measured by any method, so it is scored on being flagged clipped (a lower bound) "
            "and left out of the height target; the daemon flies around every obstacle in the "
            "horizontal plane whatever its height, so a lower bound never lets it fly over.",
            "Diameters given the radar-only fallback width (an outline never seen from both "
            "sides) are counted, and left out of the mean diameter error: they are the "
            "conservative size, never an undersizing.",
            "Fusion loop: real RadarReader on a pty at 90 Hz, real Camera replaying rendered "
            "1920×1080 MJPG at 30 fps, the FusionLoop between them with the warning distance "
            "set as the daemon sets it; CPU use counts every thread (the pty's radar writer "
            "too). Cases: 'triggered', the target inside the warning distance (every frame "
            "decoded and extracted; the camera reads the MJPEG raw and only extracted frames "
            "are decoded, here at half resolution); 'far', the same 7 m ahead (full "
            "resolution: the column is too thin for half); 'beyond', the target beyond it "
            "(nothing decoded); 'baseline', 'triggered' with every frame decoded in colour in "
            "the camera thread as before raw reading (then reduced for the search), measured "
            "in the same run: the CPU ratio is triggered / baseline.",
            "Table 4 through the loop's path: each scene JPEG-encoded at quality "
            f"{LOOP_JPEG_QUALITY} (the simulator's camera stream), its luma decoded at the "
            "reduction the loop picks for the radar's range (half size at 3 and 4 m); scored "
            "like the full-resolution colour path, both printed.",
            "Photos: no radar and no calibration; 'aimed' stands in for a radar bearing at the "
            "annotated pole's centre column, 'blind' searches the whole image.",
        ],
    }


def _loop_case(name: str, lp: dict[str, Any]) -> str:
    """One line of the fusion loop section: a case's rate, extractions and CPU use."""
    mean = lp["extract_ms_mean"]
    mode = "raw MJPEG, decode on extraction" if lp.get("raw_mjpeg") else "decode every frame"
    sizes = {"1": "full", "2": "half", "4": "quarter", "8": "eighth"}
    at = ", ".join(f"{n} {sizes.get(k, k)}" for k, n in sorted(lp.get("reductions", {}).items()))
    return (f"  {name:<9} target {lp.get('radar_range_m', 0.0):>4.1f} m, {mode}: camera "
            f"{lp['camera_hz']:.2f} Hz processed, radar {lp['radar_hz']:.1f} Hz received, "
            f"{lp['extractions']} extractions{f' ({at} size)' if at else ''} (decode + extract "
            f"{'-' if mean is None else f'{mean:.2f}'} ms mean, {lp['extract_ms_max']:.2f} ms "
            f"max), camera frames dropped {lp['camera_dropped']}, CPU use "
            f"{100 * lp['cpu_use']:.1f} % of one core")


def _loop_path_lines(doc: dict[str, Any]) -> list[str]:
    """Table 4 through the loop's path beside the full-resolution colour path."""
    lines: list[str] = []
    for pose in ("hover", "standing"):
        t = doc["table4"][pose]
        if t is None or "loop" not in t:
            continue
        if not lines:
            lines.append(f"\nTable 4 through the fusion loop's path (JPEG quality "
                         f"{t['loop']['jpeg_quality']}, luma, size chosen by range) | "
                         "full-resolution colour")
        for g, lg in zip(t["groups"], t["loop"]["groups"], strict=True):
            full, sm = g["summary"], lg["summary"]
            sizes = "/".join({1: "full", 2: "half"}.get(r, str(r)) for r in sm["reductions"])

            def pair(key: str, fmt: str, a: dict[str, Any] = sm, b: dict[str, Any] = full
                     ) -> str:
                x, y = a[key], b[key]
                return "-" if x is None else f"{x:{fmt}} | {'-' if y is None else f'{y:{fmt}}'}"
            lines.append(
                f"  {pose:<8} {g['distance_m']:.0f}m {sizes:<4}: diameter "
                f"{sm['diameter']['measured_mm_mean']:.1f} | "
                f"{full['diameter']['measured_mm_mean']:.1f} mm, err "
                f"{pair('diameter_measured_error_pct_mean', '.2f')} %, worst undersizing "
                f"{pair('diameter_undersize_pct_max', '.1f')} %, height err "
                f"{pair('height_in_view_error_pct_mean', '.2f')} %, bearing err "
                f"{pair('azimuth_error_deg_mean', '.2f')}°, fused {sm['fused']} | "
                f"{full['fused']}, clipped {sm['clipped']} | {full['clipped']}")
    return lines


def format_report(doc: dict[str, Any]) -> str:
    """The human-readable report of a :func:`run` document."""
    s = doc["settings"]
    lines = [f"Table 4: column {1000 * s['column_m']['diameter']:.0f} mm × "
             f"{1000 * s['column_m']['height']:.0f} mm, {s['seeds']} rendered scenes per "
             f"distance, radar σ {100 * s['radar_noise']['range_sigma_m']:.0f} cm / "
             f"{s['radar_noise']['azimuth_sigma_deg']:.0f}°"]
    for pose in ("hover", "standing"):
        t = doc["table4"][pose]
        if t is None:
            continue
        lines.append(f"\n{pose}: body origin {t['body_height_m']:.2f} m, camera "
                     f"{t['camera_height_m']:.2f} m, radar {t['radar_height_m']:.2f} m above "
                     "the ground  (scored)")
        lines.append(f"  {'set':>5} {'item':<9}{'measured mm':>12}{'err % mean':>11}"
                     f"{'max':>7}{'signed':>8}   | paper: measured mm  err %")
        for g in t["groups"]:
            d, sm = g["distance_m"], g["summary"]
            paper = PAPER_TABLE4[d]
            for q in QUANTITIES:
                r = sm[q]
                label = "distance*" if q == "distance" else q
                lines.append(f"  {d:>4.0f}m {label:<9}{r['measured_mm_mean']:>12.1f}"
                             f"{r['error_pct_mean']:>11.2f}{r['error_pct_max']:>7.1f}"
                             f"{r['error_pct_signed_mean']:>+8.2f}   | "
                             f"{paper[q][1]:>18.0f}{paper[q][2]:>7.1f}")
            bbox = sm["bbox_error_px_median"]
            lines.append(f"        top in view {sm['top_in_view']}/{sm['scenes']}, fallback "
                         f"width {sm['fallback_width']}, worst undersizing "
                         f"{sm['diameter_undersize_pct_max']:.1f} %")
            lines.append(f"        fused {sm['fused']}/{sm['scenes']}, clipped {sm['clipped']}, "
                         f"bbox error median {'-' if bbox is None else f'{bbox:.0f} px'}, "
                         f"bearing error {sm['azimuth_error_deg_mean']:.2f}° "
                         f"(radar {sm['radar_azimuth_error_deg_mean']:.2f}°)")
    lines.extend(_loop_path_lines(doc))
    ph = doc["photos"]
    if "skipped" in ph:
        lines.append(f"\nReal pole photos: skipped ({ph['skipped']})")
    else:
        lines.append("\nReal pole photos (small/, boxes ÷ 4): hit = ≥ 90 % inside the box "
                     "(±10 px) and ≥ 50 % of its height")
        modes = [m for m in PHOTO_MODES if m in ph["summary"]]
        for r in ph["images"]:
            if "error" in r:
                lines.append(f"  {r['image']}: {r['error']}")
                continue
            cells = "  ".join(f"{m} {'HIT ' if r[m]['hit'] else 'miss'} IoU {r[m]['iou']:.2f}"
                              for m in modes)
            lines.append(f"  {r['image']:<22}{cells}")
        for m, sm in ph["summary"].items():
            lines.append(f"  {m}: {sm['hits']}/{sm['images']} hits, mean IoU "
                         f"{sm['iou_mean']:.2f}")
    sp = doc["speed"]
    lines.append(f"\nSpeed ({sp['image']}, OpenCV threads {sp['opencv_threads']}, "
                 f"{sp['frames']} frames): median {sp['median_ms']:.2f} ms, p90 "
                 f"{sp['p90_ms']:.2f} ms, CPU use {100 * sp['cpu_use']:.0f} % of one core; "
                 f"whole-frame search {sp['full_frame_median_ms']:.2f} ms")
    lp = doc.get("loop")
    if lp is not None:
        lines.append(f"\nFusion loop ({lp['image']}, {lp['seconds']:.1f} s a case, warning "
                     f"distance {lp['warning_distance_m']:.1f} m)")
        lines.extend(_loop_case(name, case) for name, case in lp.get("cases", {"": lp}).items())
        if "jpeg_kb" in lp:
            lines.append(f"  clip: MJPG, {lp['jpeg_kb']:.0f} kB a frame")
        if "cpu_ratio" in lp:
            lines.append(f"  CPU use triggered / baseline: {lp['cpu_ratio']:.2f} "
                         f"(target: triggered and far < {100 * lp['cpu_target']:.0f} % of one "
                         "core)")
    lines.append("  * distance is the radar's range: its error is the injected radar noise, "
                 "not the method's (not a target)")
    lines.append("\nTargets")
    noise = doc.get("radar_noise")
    if noise is not None:
        lines.append(f"  INFO  distance error, worst mean over 3/4/5 m: "
                     f"{noise['distance_error_pct_worst_mean']:.2f} % — the radar's own noise "
                     f"(σ {100 * noise['range_sigma_m']:.0f} cm injected), not a result of the "
                     "method")
    for t in doc["targets"]:
        verdict = "PASS" if t["ok"] else "MISS"
        lines.append(f"  {verdict}  {t['name']}: {t['value']:.2f} {t['unit']} "
                     f"(limit {t['limit']} {t['unit']})")
    lines.extend(f"\nNote: {note}" for note in doc["notes"])
    return "\n".join(lines)
