"""Benchmark: GPS/compass correction from a building mask against a real exported twin.

Seeded simulation (issue 8 item 5). Camera 1.5 m above the twin's DTM, 30-100 m from the
centroid of a target building (not inside or under any building), looking at it (heading
within +-10 deg of the bearing, pitch aiming at mid-height, roll +-2 deg); 1920x1080, f = 1500
px. The observed mask is rendered from the TRUE pose at full resolution (one ray per pixel);
the noisy variant moves the edge by a smooth random displacement (sd 1.5 px, clipped at 3 px,
correlated over about 6 px) and adds two extra blobs (10-40 px) and one missing blob. Sensor
errors: GPS 3-8 m horizontal (uniform magnitude, random direction) and uniform +-2 m vertical,
compass 0-3 deg (random sign), tilt N(0, 0.2 deg) per axis. Stated sigmas: horizontal 4 m,
vertical 2 m, heading 3 deg, tilt 0.5 deg.

Every trial goes through the library end to end: an Observation (yaw/pitch/roll) plus the
mask PNG in a temporary folder -> :func:`pipeline.ar.correct.correct_observation` with the
opened :class:`pipeline.ar.twin.Twin`; the corrected lat/lon/h is compared with the truth.

Make the twin first::

    twin sample /tmp/arB/s --extent-m 200 --seed 3 && twin run /tmp/arB/s/workflow.yaml \
        --out /tmp/arB/out
    python bench/ar_mask.py --twin /tmp/arB/out --trials 60
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from pipeline.ar.camera import Intrinsics, rotation_from_ypr
from pipeline.ar.correct import correct_observation
from pipeline.ar.frames import LocalENU
from pipeline.ar.masks import signed_distance
from pipeline.ar.models import Observation
from pipeline.ar.render import RayScene, render
from pipeline.ar.twin import Twin

INTR = Intrinsics(1920, 1080, 1500.0, 1500.0, 959.5, 539.5)


def _poses(twin: Twin, frame: LocalENU, rng: np.random.Generator, n: int):
    """n true poses (C ENU m in ``frame``, yaw, pitch, roll deg) seeing a target building."""
    mesh = twin.mesh_enu(frame)
    scene = RayScene(mesh.vertices, mesh.triangles)
    bidx = mesh.building_index
    blds = np.unique(bidx[bidx >= 0])
    cents = {}
    for b in blds:
        v = mesh.vertices[np.unique(mesh.triangles[bidx == b])]
        cents[b] = (v[:, :2].mean(0), v[:, 2].min(), v[:, 2].max())
    out = []
    tries = 0
    while len(out) < n and tries < 100 * n:
        tries += 1
        b = blds[rng.integers(len(blds))]
        c, zmin, zmax = cents[b]
        d = rng.uniform(30.0, 100.0)
        a = rng.uniform(0, 2 * np.pi)
        xy = c + d * np.array([np.cos(a), np.sin(a)])
        lon, lat, _ = frame.to_geodetic([xy[0], xy[1], 0.0])
        g = float(twin.ground_h(lon, lat))
        if not np.isfinite(g):
            continue
        C = frame.from_geodetic(lon, lat, g + 1.5).reshape(3)
        t_up, _ = scene.cast(C, np.array([[0.0, 0.0, 1.0]]))
        if np.isfinite(t_up[0]):  # under or inside a building
            continue
        bearing = np.degrees(np.arctan2(c[0] - xy[0], c[1] - xy[1]))  # clockwise from north
        yaw = (bearing + rng.uniform(-10, 10)) % 360.0
        pitch = float(np.clip(np.degrees(np.arctan2((zmin + zmax) / 2 - C[2], d)), -5, 25))
        roll = rng.uniform(-2, 2)
        R = rotation_from_ypr(yaw, pitch, roll)
        rend = render(scene, INTR, R, C, 8)
        if rend.mask.mean() < 0.03 or rend.mask.mean() > 0.85:
            continue
        out.append((C, yaw, pitch, roll))
    return scene, out


def _noisy(mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    h, w = mask.shape
    field = cv2.GaussianBlur(rng.normal(0, 1, (h, w)).astype(np.float32), (0, 0), 6.0)
    field /= field.std() + 1e-9
    # Move the edge by a smooth random displacement: 1.5 px sd, at most 3 px (median 1 px).
    m = (signed_distance(mask) + np.clip(1.5 * field, -3.0, 3.0)) > 0
    m = m.astype(np.uint8)
    for _ in range(2):  # extra blobs (a tree, a car classified as building)
        cv2.ellipse(
            m,
            (int(rng.uniform(0, w)), int(rng.uniform(0, h))),
            (int(rng.uniform(10, 40)), int(rng.uniform(10, 40))),
            rng.uniform(0, 180),
            0,
            360,
            1,
            -1,
        )
    ys, xs = np.nonzero(mask)
    if len(xs):  # a missing blob inside a building (occluded by a tree)
        k = rng.integers(len(xs))
        cv2.circle(m, (int(xs[k]), int(ys[k])), int(rng.uniform(15, 40)), 0, -1)
    return m.astype(bool)


def run(twin_dir: Path, trials: int, seed: int, noisy: bool) -> dict:
    rng = np.random.default_rng(seed)
    twin = Twin.open(twin_dir)
    frame = LocalENU(*twin.center())
    scene, poses = _poses(twin, frame, rng, trials)
    errs, vert, times, refusals, iters, ious, ncorr, hsd = [], [], [], {}, [], [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        for C, yaw, pitch, roll in poses:
            R = rotation_from_ypr(yaw, pitch, roll)
            obs_mask = render(scene, INTR, R, C, 1).mask
            if noisy:
                obs_mask = _noisy(obs_mask, rng)
            cv2.imwrite(str(Path(tmp) / "mask.png"), obs_mask.astype(np.uint8) * 255)
            mag = rng.uniform(3.0, 8.0)
            a = rng.uniform(0, 2 * np.pi)
            C_gps = C + [mag * np.cos(a), mag * np.sin(a), rng.uniform(-2.0, 2.0)]
            lon, lat, h = frame.to_geodetic(C_gps)
            dyaw = rng.uniform(0.0, 3.0) * rng.choice([-1.0, 1.0])
            dp, dr = rng.normal(0.0, 0.2, 2)
            obs = Observation.model_validate(
                {
                    "camera": {"width": 1920, "height": 1080, "fx": 1500.0, "fy": 1500.0,
                               "cx": 959.5, "cy": 539.5},
                    "gps": {"lat": float(lat), "lon": float(lon), "h": float(h),
                            "horizontal_sigma_m": 4.0, "vertical_sigma_m": 2.0},
                    "orientation": {"yaw_deg": yaw + dyaw, "pitch_deg": pitch + dp,
                                    "roll_deg": roll + dr, "heading_sigma_deg": 3.0,
                                    "tilt_sigma_deg": 0.5},
                    "building_mask": "mask.png",
                }
            )  # fmt: skip
            t0 = time.perf_counter()
            res = correct_observation(obs, "auto", base_dir=Path(tmp), twin=twin)
            times.append(time.perf_counter() - t0)
            if res["status"] != "ok":
                refusals[res["refusal"]] = refusals.get(res["refusal"], 0) + 1
                continue
            c = res["corrected"]
            E = frame.from_geodetic(c["lon"], c["lat"], c["h"]).reshape(3)
            errs.append(float(np.linalg.norm(E[:2] - C[:2])))
            vert.append(float(abs(E[2] - C[2])))
            iters.append(res["silhouette"]["iterations"])
            ious.append(res["silhouette"]["mask_iou"])
            ncorr.append(res["n_correspondences"])
            hsd.append(res["uncertainty"]["horizontal_sigma_m"])
    e = np.array(errs)
    n = len(poses)
    return {
        "trials": n,
        "accepted": len(e),
        "refusals": refusals,
        "h_median": float(np.median(e)) if len(e) else None,
        "h_p95": float(np.percentile(e, 95)) if len(e) else None,
        "v_median": float(np.median(vert)) if len(e) else None,
        "within_2sd": float(np.mean(e < 2.0 * np.array(hsd))) if len(e) else None,
        "sd_median": float(np.median(hsd)) if len(e) else None,
        "iters_median": float(np.median(iters)) if len(e) else None,
        "iou_median": float(np.median(ious)) if len(e) else None,
        "ncorr_median": float(np.median(ncorr)) if len(e) else None,
        "time_median_s": float(np.median(times)),
        "time_p95_s": float(np.percentile(times, 95)),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--twin", type=Path, default=Path("/tmp/arB/out"))
    ap.add_argument("--trials", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--variants", default="clean,noisy", help="comma-separated: clean, noisy")
    args = ap.parse_args()
    print(
        "| mask | trials | accepted | refusals | horiz. median / p95 (m) | vert. median (m) "
        "| err < 2 sd | stated sd median (m) | iterations | IoU | corr. | time median / p95 (s) |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for noisy in [v.strip() == "noisy" for v in args.variants.split(",")]:
        r = run(args.twin, args.trials, args.seed, noisy)
        ref = ", ".join(f"{k}: {v}" for k, v in r["refusals"].items()) or "0"

        def f(x, d=3):
            return "-" if x is None else f"{x:.{d}f}"

        print(
            f"| {'noisy' if noisy else 'clean'} | {r['trials']} | {r['accepted']} | {ref} | "
            f"{f(r['h_median'])} / {f(r['h_p95'])} | {f(r['v_median'])} | "
            f"{f(r['within_2sd'], 2)} | {f(r['sd_median'])} | {f(r['iters_median'], 0)} | "
            f"{f(r['iou_median'])} | {f(r['ncorr_median'], 0)} | "
            f"{f(r['time_median_s'], 2)} / {f(r['time_p95_s'], 2)} |"
        )


if __name__ == "__main__":
    main()
