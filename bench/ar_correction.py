"""Seeded simulation of AR camera-position correction (issue 8, "Accuracy and speed").

Camera 1.5 m above flat ground, box-shaped buildings 30-100 m away, 1920x1080 at f = 1500 px,
GPS error 3-8 m horizontal (uniform magnitude, random direction) and +-2 m vertical (uniform),
pixel noise 1 px, compass error 0-3 deg (uniform magnitude, random sign) or exactly 3 deg,
4/10/50 correspondences on one building or spread over three, and variants with 20 % gross
outliers (pixels moved 30-300 px) and with IMU tilt error. Correspondences are points sampled
uniformly on the building faces that face the camera (occlusion between buildings is not
modelled). Stated sensor sigmas given to the estimators: GPS 4 m per horizontal axis, 1.5 m
vertical, compass 3 deg, tilt 0.5 deg, pixels 1 px.

Prints per scenario and method: median and 95th-percentile horizontal error (m) of the accepted
estimates, and the refusal rate; then the solve time with 50 correspondences.

Usage: ``python bench/ar_correction.py [--trials 150] [--seed 0]`` (about 2 minutes on 2 cores)
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from pipeline.ar.camera import Intrinsics, PinholeCamera, rotation_from_ypr
from pipeline.ar.estimators import estimate
from pipeline.ar.results import PoseProblem

INTR = Intrinsics(1920, 1080, 1500.0, 1500.0, 959.5, 539.5)
METHODS = ("paper", "known-rotation", "4dof", "pnp", "auto")


def _box_faces(center: np.ndarray, size: np.ndarray, yaw: float):
    """Four vertical faces of a box as (origin, u-edge, v-edge, outward normal)."""
    w, d, h = size
    c, s = np.cos(yaw), np.sin(yaw)
    ex, ey = np.array([c, s, 0.0]), np.array([-s, c, 0.0])
    up = np.array([0.0, 0.0, h])
    faces = []
    for sign in (-1, 1):
        o = center + sign * ey * d / 2 - ex * w / 2
        faces.append((o, ex * w, up, sign * ey))
        o = center + sign * ex * w / 2 - ey * d / 2
        faces.append((o, ey * d, up, sign * ex))
    return faces


def make_scene(
    rng: np.random.Generator,
    n: int,
    n_buildings: int,
    compass: str,
    outliers: float,
    tilt_err_deg: float,
):
    C_true = np.array([0.0, 0.0, 1.5])
    heading = rng.uniform(0, 360)
    pitch, roll = rng.uniform(0, 5), rng.uniform(-1, 1)
    R_true = rotation_from_ypr(heading, pitch, roll)
    cam = PinholeCamera(INTR, R_true, C_true)
    offsets = [0.0] if n_buildings == 1 else [-20.0, 0.0, 20.0]
    per = np.full(n_buildings, n // n_buildings)
    per[: n % n_buildings] += 1
    pts, uvs = [], []
    for off, k in zip(offsets, per, strict=True):
        for _ in range(50):  # resample a building until enough of it is in view
            bearing = np.radians(heading + off + rng.uniform(-5, 5))
            dist = rng.uniform(30, 100)
            size = np.array([rng.uniform(10, 30), rng.uniform(10, 20), rng.uniform(6, 30)])
            center = np.array([dist * np.sin(bearing), dist * np.cos(bearing), 0.0])
            faces = [
                f
                for f in _box_faces(center, size, rng.uniform(0, np.pi))
                if f[3] @ (C_true - (f[0] + 0.5 * f[1])) > 0
            ]
            cand = []
            for o, u, v, _ in faces:
                a, b = rng.random((2, 200))
                cand.append(o + a[:, None] * u + b[:, None] * v)
            cand = np.vstack(cand)
            uv, z = cam.project(cand)
            inside = (
                (z > 0) & (uv[:, 0] > 0) & (uv[:, 0] < 1919) & (uv[:, 1] > 0) & (uv[:, 1] < 1079)
            )
            if inside.sum() >= k:
                sel = rng.choice(np.flatnonzero(inside), k, replace=False)
                pts.append(cand[sel])
                uvs.append(uv[sel])
                break
        else:
            raise RuntimeError("could not place a building in view")
    P = np.vstack(pts)
    uv = np.vstack(uvs) + rng.normal(0, 1.0, (n, 2))
    n_out = int(round(outliers * n))
    if n_out:
        bad = rng.choice(n, n_out, replace=False)
        ang = rng.uniform(0, 2 * np.pi, n_out)
        mag = rng.uniform(30, 300, n_out)
        uv[bad] += np.column_stack((np.cos(ang), np.sin(ang))) * mag[:, None]
    gps_mag, gps_dir = rng.uniform(3, 8), rng.uniform(0, 2 * np.pi)
    C_gps = C_true + np.array(
        [gps_mag * np.cos(gps_dir), gps_mag * np.sin(gps_dir), rng.uniform(-2, 2)]
    )
    dh = 3.0 if compass == "3" else rng.uniform(0, 3)
    dh *= rng.choice([-1, 1])
    tilt_err = rng.normal(0.0, tilt_err_deg, 2) if tilt_err_deg else np.zeros(2)
    R_sensor = rotation_from_ypr(heading + dh, pitch + tilt_err[0], roll + tilt_err[1])
    prob = PoseProblem(
        INTR,
        uv,
        P,
        R_sensor,
        C_gps=C_gps,
        pixel_sigma_px=1.0,
        horizontal_sigma_m=4.0,
        vertical_sigma_m=1.5,
        heading_sigma_deg=3.0,
        tilt_sigma_deg=0.5,
    )
    return prob, C_true


def run(trials: int, seed: int) -> None:
    scenarios = []
    for outl in (0.0, 0.2):
        for nb in (1, 3):
            for n in (4, 10, 50):
                for compass in ("0-3", "3"):
                    scenarios.append((n, nb, compass, outl, 0.0))
    scenarios += [(10, 3, "3", 0.0, 0.3), (50, 3, "3", 0.0, 0.3)]
    print(f"trials per scenario: {trials}, seed {seed}")
    print("horizontal error (m) of accepted estimates: median / p95 [refused %]")
    hdr = f"{'n':>3} {'bldg':>4} {'compass':>7} {'outl':>4} {'tilt':>4} | " + " | ".join(
        f"{m:^22}" for m in METHODS
    )
    print(hdr)
    print("-" * len(hdr))
    for sc_i, (n, nb, compass, outl, tilt) in enumerate(scenarios):
        rng = np.random.default_rng([seed, sc_i])
        errs = {m: [] for m in METHODS}
        refused = dict.fromkeys(METHODS, 0)
        for _ in range(trials):
            prob, C_true = make_scene(rng, n, nb, compass, outl, tilt)
            for m in METHODS:
                est = estimate(prob, m, rng=np.random.default_rng(1))
                if est.ok:
                    errs[m].append(np.linalg.norm(est.position_enu[:2] - C_true[:2]))
                else:
                    refused[m] += 1
        cells = []
        for m in METHODS:
            e = np.array(errs[m])
            if len(e):
                pct = 100 * refused[m] / trials
                cells.append(f"{np.median(e):6.3f} /{np.percentile(e, 95):6.3f} [{pct:3.0f}%]")
            else:
                cells.append(f"{'-':>14} [{100:3.0f}%]")
        print(
            f"{n:>3} {nb:>4} {compass:>7} {outl:>4.1f} {tilt:>4.1f} | "
            + " | ".join(f"{c:^22}" for c in cells)
        )

    print("\nsolve time, 50 correspondences on 3 buildings, compass 3 deg (ms, median / p95)")
    rng = np.random.default_rng([seed, 999])
    probs = [make_scene(rng, 50, 3, "3", 0.0, 0.0)[0] for _ in range(50)]
    probs_o = [make_scene(rng, 50, 3, "3", 0.2, 0.0)[0] for _ in range(50)]
    for m in METHODS:
        for label, robust, ps in (("plain", False, probs), ("robust", True, probs_o)):
            if m == "paper" and robust:
                continue
            t = []
            for p in ps:
                t0 = time.perf_counter()
                estimate(
                    p, m, robust=robust if m != "paper" else None, rng=np.random.default_rng(1)
                )
                t.append(1e3 * (time.perf_counter() - t0))
            print(f"  {m:>15} {label:>6}: {np.median(t):6.2f} / {np.percentile(t, 95):6.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=150)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    run(a.trials, a.seed)


if __name__ == "__main__":
    main()
