"""2D-3D correspondences from a building segmentation mask and the twin mesh (issue item 5).

Iterative silhouette alignment (ICP with re-rendering):

1. refuse an empty mask; render the twin from the sensor pose (:mod:`pipeline.ar.render`:
   one ray per ``step``-th pixel, occlusion by first hit), refuse when no building is in view;
2. coarse start (:mod:`pipeline.ar.coarse`): a grid of horizontal GPS offsets, each with the
   image shift maximising mask IoU; refuse when even the best overlaps the mask by IoU < 0.3;
3. predicted silhouette edge samples: found by marching rays across the edge (1/4 px), their
   3D point snapped to the mesh edge the ray grazes, with the image normal;
4. matching tests per sample: the observed edge (zero of the mask's signed distance) along
   the normal within a gate, the same edge orientation (30 deg), and mutual (no other
   predicted edge nearer to the observed point);
5. pose step (:func:`pipeline.ar.edgefit.field_step`): Gauss-Newton on the observed signed
   distance at the projected edge points, Cauchy-weighted, with the compass/IMU priors, in the
   degrees of freedom ``auto`` would pick; re-render and repeat (gate 40 px, then 13 px)
   until the pose moves less than 3 cm / 0.03 deg; refuse if it does not within 20 rounds;
6. ambiguity check: restart 0.5 m to the side and 0.5 m along the view; if either settles
   more than 0.25 m from the first solution the silhouette does not pin the position
   ("degenerate geometry": e.g. one facade filling the frame, two straight edges);
7. final: matches at the converged pose plus silhouette corners (twin vertices on the
   silhouette matched to corners of the mask), solved by
   :func:`pipeline.ar.estimators.estimate` (its gates and refusals); the covariance is
   recomputed from point-to-edge rows (below); then the GPS-prior and geometry gates, the
   final mask IoU and the share of twin edge points that find the mask edge ("poor fit").

Sliding silhouettes. An edge sample is not a fixed 3D point: when the camera moves, the
silhouette slides along the building. Only its distance across the edge is measured (point
to edge, never point to point), its 3D point is taken afresh from each re-rendering, and that
point is snapped onto the mesh edge that forms the silhouette (a face seen at a grazing angle
would otherwise give a hit metres behind the edge, which does not move with the silhouette).
The estimator is handed each edge point as a 2D target on the normal through its prediction;
its tangential residual is zero by construction, which its covariance would count as
information, so the reported covariance comes from the point-to-edge rows instead (corners
give two rows). Corners are true fixed points (``kind == "corner"``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from pipeline.ar.camera import PinholeCamera
from pipeline.ar.coarse import coarse_pose
from pipeline.ar.edgefit import edge_step, field_step
from pipeline.ar.estimators import Method, choose_method, estimate
from pipeline.ar.gating import GAIN_FACTOR, GPS_GATE_CHI2, priors_of
from pipeline.ar.masks import (
    boundary,
    iou,
    outward_normals,
    sample,
    signed_distance,
)
from pipeline.ar.render import RayScene, Rendering, refine_edges, render
from pipeline.ar.results import DOF_OF, PoseEstimate, PoseProblem, Refusal, refused

MIN_MATCHES = 6
# Below this IoU at the best coarse pose the mask is not of the twin's buildings (a right
# mask reaches 0.8-0.95 at 1/16 resolution in the benchmark).
MIN_COARSE_IOU = 0.3
STABILITY_STEP_M = 0.5  # restarts this far to the side / along the view ...
CORR_PX = 12.0  # mask boundary errors are taken as correlated up to this distance
STABILITY_TOL_M = 0.25  # ... must come back within this (horizontal), else ambiguous
COS_ORIENT = np.cos(np.radians(30.0))  # predicted and observed edge normals agree within 30 deg


@dataclass
class SilhouetteMatch:
    """Result of :func:`align_silhouette`.

    Attributes
    ----------
    estimate:
        Final pose estimate (or refusal) from :func:`pipeline.ar.estimators.estimate`.
    pixels, world:
        Final 2D-3D correspondences: observed pixels (N, 2) and twin points (N, 3, ENU m).
    kind:
        (N,) ``"edge"`` (point-to-edge, along the normal) or ``"corner"`` (a twin vertex).
    iterations:
        Render-match-solve iterations.
    iou_initial, iou:
        Mask IoU between rendered and observed silhouettes at the sensor pose and at the final
        pose (rendered on the ``step`` grid).
    edge_sigma_px:
        Pixel sigma used for the final solve (robust spread of the normal residuals).
    edge_fraction:
        Share of the predicted edge samples that find the observed edge at the final pose.
    """

    estimate: PoseEstimate
    pixels: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 2)))
    world: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 3)))
    kind: NDArray[np.str_] = field(default_factory=lambda: np.zeros(0, "<U6"))
    iterations: int = 0
    converged: bool = False
    iou_initial: float = 0.0
    iou: float | None = None
    edge_sigma_px: float | None = None
    edge_fraction: float | None = None
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        """JSON-ready summary (the correspondences themselves are in ``pixels``/``world``)."""
        return {
            "iterations": self.iterations,
            "converged": self.converged,
            "mask_iou_initial": round(self.iou_initial, 4),
            "mask_iou": None if self.iou is None else round(self.iou, 4),
            "n_edge": int(np.count_nonzero(self.kind == "edge")),
            "n_corner": int(np.count_nonzero(self.kind == "corner")),
            "edge_sigma_px": None if self.edge_sigma_px is None else round(self.edge_sigma_px, 3),
            "edge_fraction": None if self.edge_fraction is None else round(self.edge_fraction, 3),
        }


def _refusal(
    method: str, reason: Refusal, detail: str, notes: list[str], **kw: Any
) -> SilhouetteMatch:
    est = PoseEstimate(method=method, refusal=reason, detail=detail, notes=list(notes))
    return SilhouetteMatch(estimate=est, notes=list(notes), **kw)


@dataclass
class _Edges:
    uv: NDArray  # (N, 2) predicted edge pixels (1/4 px)
    normal: NDArray  # (N, 2) outward unit normals
    world: NDArray  # (N, 3) ENU m


def _predicted_edges(
    scene: RayScene, tpl: PoseProblem, R, C, rend: Rendering, max_points: int
) -> _Edges:
    intr = tpl.intrinsics
    bnd = boundary(rend.mask)
    nrm = outward_normals(rend.mask)
    i, j = np.nonzero(bnd & (np.linalg.norm(nrm, axis=-1) > 0.5))
    if len(i) > 2 * max_points:
        # Evenly spaced in raster order (march twice as many as needed: some marches fail);
        # deterministic, so that successive iterations see nearly the same samples.
        k = np.linspace(0, len(i) - 1, 2 * max_points).round().astype(int)
        i, j = i[k], j[k]
    uv0 = np.column_stack((j, i)).astype(float) * rend.step
    n = nrm[i, j]
    uv, P, _, ok = refine_edges(scene, intr, R, C, uv0, n, span_px=rend.step + 1.0)
    inside = (
        (uv[:, 0] >= 0)
        & (uv[:, 0] <= intr.width - 1)
        & (uv[:, 1] >= 0)
        & (uv[:, 1] <= intr.height - 1)
    )
    ok &= inside
    idx = np.flatnonzero(ok)
    if len(idx) > max_points:
        idx = idx[np.linspace(0, len(idx) - 1, max_points).round().astype(int)]
    return _Edges(uv[idx], n[idx], P[idx])


def _match_edges(
    e: _Edges,
    sd_obs: NDArray,
    grad_obs: tuple[NDArray, NDArray],
    sd_pred: NDArray,
    step: int,
    gate_px: float,
) -> tuple[NDArray, NDArray]:
    """Observed edge points along each predicted normal; returns (targets (K, 2), index (K,))."""
    p, n = e.uv, e.normal
    t = p.copy()
    for _ in range(5):  # Newton steps to the zero of the observed signed distance on the normal
        d = sample(sd_obs, t)
        t = t + np.clip(np.nan_to_num(d), -gate_px, gate_px)[:, None] * n
    lam = np.einsum("ij,ij->i", t - p, n)
    t = p + lam[:, None] * n  # exactly on the normal line: point-to-edge, not point-to-point
    d_end = sample(sd_obs, t)
    g = np.column_stack((sample(grad_obs[0], t), sample(grad_obs[1], t)))  # points inward
    gn = np.linalg.norm(g, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        orient = -np.einsum("ij,ij->i", g, n) / gn
    # Mutual: no other predicted silhouette edge nearer to the matched observed point.
    d_pred = np.abs(sample(sd_pred, t / step)) * step
    ok = (
        np.isfinite(d_end)
        & (np.abs(d_end) < 0.75)
        & (np.abs(lam) <= gate_px)
        & (orient > COS_ORIENT)
        & (d_pred >= np.abs(lam) - max(2.0, float(step)))
    )
    return t[ok], np.flatnonzero(ok)


def _corners(
    scene: RayScene,
    tpl: PoseProblem,
    R,
    C,
    vertices: NDArray,
    rend: Rendering,
    observed: NDArray,
    max_px: float = 3.0,
) -> tuple[NDArray, NDArray]:
    """Visible twin vertices on the predicted silhouette matched to observed mask corners."""
    intr = tpl.intrinsics
    Xc = (vertices - C) @ np.asarray(R).T
    front = Xc[:, 2] > 0.5
    if not np.any(front):
        return np.zeros((0, 2)), np.zeros((0, 3))
    V = np.unique(vertices[front].round(3), axis=0)
    uv, z = PinholeCamera(intr, R, C).project(V)
    inb = np.all(np.isfinite(uv), axis=1) & (uv[:, 0] > 2) & (uv[:, 1] > 2)
    inb &= (uv[:, 0] < intr.width - 3) & (uv[:, 1] < intr.height - 3)
    V, uv = V[inb], uv[inb]
    if not len(V):
        return np.zeros((0, 2)), np.zeros((0, 3))
    # Visible: the ray towards the vertex reaches it (first hit within 5 cm of it).
    d = V - C
    rng_m = np.linalg.norm(d, axis=1)
    t, _ = scene.cast(C, d / rng_m[:, None])
    vis = t > rng_m - 0.05
    # On the predicted silhouette: a non-building sample within 1.5 steps.
    sd_pred = signed_distance(rend.mask) * rend.step
    on_sil = np.abs(sample(sd_pred, uv / rend.step)) < 1.5 * rend.step
    V, uv = V[vis & on_sil], uv[vis & on_sil]
    if not len(V):
        return np.zeros((0, 2)), np.zeros((0, 3))
    m8 = observed.astype(np.uint8) * 255
    det = cv2.goodFeaturesToTrack(m8, 400, 0.2, 8, blockSize=5)
    if det is None:
        return np.zeros((0, 2)), np.zeros((0, 3))
    det = det.reshape(-1, 2).astype(float)
    det = (
        cv2.cornerSubPix(
            m8,
            det.astype(np.float32).reshape(-1, 1, 2),
            (3, 3),
            (-1, -1),
            (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 20, 0.05),
        )
        .reshape(-1, 2)
        .astype(float)
    )
    d_to_v, v_of_d = cKDTree(uv).query(det)
    _, d_of_v = cKDTree(det).query(uv)
    j = np.arange(len(det))
    keep = (d_of_v[v_of_d] == j) & (d_to_v < max_px)
    return det[keep], V[v_of_d[keep]]


def _rows(pix_e, n_e, P_e, pix_c, P_c):
    """Point-to-edge rows: edges once along their normal, corners twice (u and v)."""
    ex = np.tile([1.0, 0.0], (len(pix_c), 1))
    ey = np.tile([0.0, 1.0], (len(pix_c), 1))
    return (
        np.vstack((pix_e, pix_c, pix_c)),
        np.vstack((n_e, ex, ey)),
        np.vstack((P_e, P_c, P_c)),
    )


def _restart_spread(
    ctx: _Ctx, R: NDArray, C: NDArray, gates: tuple[float, float], max_iter: int
) -> float:
    """How far (m, horizontal) the alignment settles from (R, C) when restarted
    ``STABILITY_STEP_M`` to the side and along the view (inf if a restart fails).

    A silhouette that pins the position brings both restarts back; one that does not (a single
    facade filling the frame, two straight edges) lets them settle elsewhere: a linearised
    covariance misses that."""
    ax = R[2] - (R[2] @ [0, 0, 1.0]) * np.array([0, 0, 1.0])
    ax /= max(np.linalg.norm(ax), 1e-9)
    side = np.cross(ax, [0, 0, 1.0])
    spread = 0.0
    for d in (side, ax):
        _, C2, _, fail = _icp(ctx, R, C + d * STABILITY_STEP_M, gates, max_iter)
        spread = max(spread, np.inf if fail else float(np.linalg.norm((C2 - C)[:2])))
    return spread


def align_silhouette(
    problem_template: PoseProblem,
    scene: RayScene,
    observed_mask: NDArray[np.bool_],
    *,
    method: Method = "auto",
    step: int = 4,
    max_points: int = 400,
    max_iter: int = 20,
    gate_px: float = 40.0,
    min_gate_px: float = 5.0,
    tol_m: float = 0.03,
    tol_deg: float = 0.03,
    min_iou: float = 0.5,
    min_edge_fraction: float = 0.6,
    use_corners: bool = True,
) -> SilhouetteMatch:
    """Align the rendered twin silhouette to an observed building mask and correct the pose.

    Parameters
    ----------
    problem_template:
        Intrinsics, sensor pose (``R_sensor``, ``C_gps``, ENU m) and sigmas; its pixels and
        world points are ignored. ``pixel_sigma_px`` is the floor of the edge sigma.
    scene:
        The twin mesh (ENU m, same frame as ``C_gps``) as a :class:`RayScene`.
    observed_mask:
        (height, width) bool, building = True, the camera frame's segmentation.
    method:
        Estimator of the final solve (and its degrees of freedom for the iterations).
    step:
        Render one ray every ``step`` pixels (edges are then refined to 1/4 px).
    max_points:
        Edge samples per iteration.
    gate_px, min_gate_px:
        Matching gate along the normal: ``gate_px`` until the pose stops moving, then
        ``gate_px / 3`` until it stops again; the final matches use ``min_gate_px``. (Shrinking
        the gate faster strands a whole edge outside it and converges to a wrong pose.)
    tol_m, tol_deg:
        Convergence: the pose moved less than this in one iteration (the resampling of edge
        points alone moves it by about 1-2 cm; the final solve refines it).
    min_iou, min_edge_fraction:
        Refuse ("poor fit") when the final silhouettes overlap less than ``min_iou``, or fewer
        than ``min_edge_fraction`` of the predicted edge samples find the observed edge within
        ``min_gate_px`` (a wrong local fit, or a twin that does not match the scene).

    Returns
    -------
    SilhouetteMatch
        The correspondences, iterations, IoU and the :class:`PoseEstimate` (or its refusal:
        ``"empty mask"``, ``"no overlap with the twin"``, ``"underdetermined"``, ``"alignment
        did not converge"``, ``"poor fit"``, ``"degenerate geometry"``, ``"inconsistent with
        GPS prior"`` or any other estimator refusal).
    """
    tpl = problem_template
    intr = tpl.intrinsics
    obs = np.asarray(observed_mask, bool)
    notes: list[str] = []
    if obs.shape != (intr.height, intr.width):
        raise ValueError(f"mask shape {obs.shape} != camera {(intr.height, intr.width)}")
    if not obs.any():
        return _refusal(method, "empty mask", "the building mask has no building pixel", notes)
    start = _coarse_start(scene, tpl, obs, method, step, notes)
    if isinstance(start, SilhouetteMatch):
        return start
    sd_obs, grad_obs = _observed_edge_field(obs)
    priors = priors_of(tpl.with_correspondences(np.zeros((0, 2)), np.zeros((0, 3))))
    ctx = _Ctx(scene, tpl, sd_obs, grad_obs, priors, method, step, max_points, tol_m, tol_deg)
    gates = (gate_px, gate_px / 3.0)
    R, C, it, fail = _icp(ctx, start.R, start.C, gates, max_iter)
    if fail is not None:
        return _refusal(
            method, fail[0], fail[1], notes, iou_initial=start.iou_initial, iterations=it
        )
    spread = _restart_spread(ctx, R, C, gates, max_iter)
    if spread > STABILITY_TOL_M:
        return _refusal(
            method,
            "degenerate geometry",
            f"the silhouette does not pin the position: restarted {STABILITY_STEP_M:g} m away "
            f"the alignment settles {spread:.2f} m from its first solution "
            f"(> {STABILITY_TOL_M:g} m); too few distinct building edges in view",
            notes,
            iou_initial=start.iou_initial,
            iterations=it,
        )
    notes.append(f"restarts {STABILITY_STEP_M:g} m away settle within {spread:.3f} m")
    limits = _FitLimits(min_gate_px, min_iou, min_edge_fraction, use_corners)
    return _final(ctx, obs, start, R, C, limits, notes, it)


@dataclass
class _Start:
    """Where the iterations begin: the coarse pose, and the overlap seen at the sensor pose."""

    R: NDArray  # ENU -> camera rotation of the best coarse candidate
    C: NDArray  # its camera centre, ENU m
    obs_s: NDArray[np.bool_]  # observed mask on the render grid (every step-th pixel)
    iou_initial: float  # rendered vs observed silhouette at the GPS/compass pose


@dataclass(frozen=True)
class _FitLimits:
    """The final solve's gate and acceptance limits (the parameters of :func:`align_silhouette`)."""

    min_gate_px: float
    min_iou: float
    min_edge_fraction: float
    use_corners: bool


def _coarse_start(
    scene: RayScene,
    tpl: PoseProblem,
    obs: NDArray[np.bool_],
    method: str,
    step: int,
    notes: list[str],
) -> _Start | SilhouetteMatch:
    """The IoU at the sensor pose and the coarse start, or the refusal when no twin building
    is in view or none of the coarse poses overlaps the mask (IoU < ``MIN_COARSE_IOU``)."""
    rend = render(scene, tpl.intrinsics, tpl.R_sensor, tpl.C_gps, step)
    if not rend.mask.any():
        return _refusal(
            method,
            "no overlap with the twin",
            "no twin building is in view from the GPS/compass pose",
            notes,
        )
    obs_s = obs[::step, ::step][: rend.mask.shape[0], : rend.mask.shape[1]]
    iou0 = iou(rend.mask, obs_s)
    R, C, iou_c, n_cand = coarse_pose(scene, tpl, obs)
    if iou_c < MIN_COARSE_IOU:
        return _refusal(
            method,
            "no overlap with the twin",
            f"the mask does not overlap the twin's silhouette from any of {n_cand} poses "
            f"within the GPS/compass uncertainty (best IoU {iou_c:.3f} < {MIN_COARSE_IOU}): "
            "wrong mask, pose or twin?",
            notes,
            iou_initial=iou0,
        )
    notes.append(
        f"coarse search over {n_cand} positions: start {np.round(C - tpl.C_gps, 1).tolist()} m "
        f"from the GPS fix, IoU {iou0:.3f} -> {iou_c:.3f} (at 1/16 resolution)"
    )
    return _Start(R, C, obs_s, iou0)


def _observed_edge_field(obs: NDArray[np.bool_]) -> tuple[NDArray, tuple[NDArray, NDArray]]:
    """Signed distance to the observed mask edge (px) and its gradient (d/du, d/dv)."""
    sd_obs = signed_distance(obs)
    grad_obs = (  # a 3x3 Sobel is 8 times the derivative
        cv2.Sobel(sd_obs, cv2.CV_32F, 1, 0, ksize=3) / 8.0,
        cv2.Sobel(sd_obs, cv2.CV_32F, 0, 1, ksize=3) / 8.0,
    )
    return sd_obs, grad_obs


@dataclass
class _Ctx:
    scene: RayScene
    tpl: PoseProblem
    sd_obs: NDArray
    grad_obs: tuple[NDArray, NDArray]
    priors: object
    method: str
    step: int
    max_points: int
    tol_m: float
    tol_deg: float


def _icp(ctx: _Ctx, R, C, gates: tuple[float, ...], max_iter: int):
    """Render-match-step rounds; each gate until the pose stops moving.

    Returns (R, C, rounds, None) or (R, C, rounds, (refusal, detail)).
    """
    tpl, intr, step = ctx.tpl, ctx.tpl.intrinsics, ctx.step
    gi = 0
    dC = dA = np.inf
    for it in range(1, max_iter + 1):
        gate = gates[gi]
        rend = render(ctx.scene, intr, R, C, step)
        if not rend.mask.any():
            return R, C, it, ("alignment did not converge", "the twin left the view")
        edges = _predicted_edges(ctx.scene, tpl, R, C, rend, ctx.max_points)
        targets, k = _match_edges(
            edges, ctx.sd_obs, ctx.grad_obs, signed_distance(rend.mask), step, gate
        )
        if len(k) < MIN_MATCHES:
            return (
                R,
                C,
                it,
                (
                    "underdetermined",
                    f"only {len(k)} silhouette edge points matched the mask within {gate:.0f} px "
                    f"(iteration {it}; need {MIN_MATCHES})",
                ),
            )
        lam = np.einsum("ij,ij->i", targets - edges.uv[k], edges.normal[k])
        if ctx.method == "auto":  # the model auto would pick for these matches (their spread)
            sel = tpl.with_correspondences(targets, edges.world[k])
            dof_method = choose_method(sel, len(k))[0]
        else:
            dof_method = ctx.method
        R_new, C_new = field_step(
            edges.world[k],
            intr,
            R,
            C,
            ctx.sd_obs,
            ctx.grad_obs,
            dof=DOF_OF.get(dof_method, "6dof"),
            sigma_px=max(tpl.pixel_sigma_px, float(1.4826 * np.median(np.abs(lam)))),
            priors=ctx.priors,
        )
        dC = float(np.linalg.norm(C_new - C))
        dA = _angle_deg(R_new, R)
        R, C = R_new, C_new
        if it > 1 and dC < ctx.tol_m and dA < ctx.tol_deg:
            if gi == len(gates) - 1:
                return R, C, it, None
            gi += 1
    return (
        R,
        C,
        max_iter,
        (
            "alignment did not converge",
            f"the pose still moved {dC:.3f} m / {dA:.3f} deg after {max_iter} iterations",
        ),
    )


def _correlation_inflation(px: NDArray, res: NDArray) -> float:
    """Variance inflation 1 + rho k for residuals correlated between samples < CORR_PX apart."""
    if len(px) < 10:
        return 1.0
    tree = cKDTree(px)
    d, j = tree.query(px, k=2)
    near = d[:, 1] < CORR_PX
    if near.sum() < 10:
        return 1.0
    a, b = res[near], res[j[near, 1]]
    sa, sb = np.std(a), np.std(b)
    rho = float(np.mean((a - a.mean()) * (b - b.mean())) / (sa * sb)) if sa * sb > 0 else 0.0
    k = float(np.mean([len(x) - 1 for x in tree.query_ball_point(px, CORR_PX)]))
    return 1.0 + max(rho, 0.0) * k


def _angle_deg(Ra: NDArray, Rb: NDArray) -> float:
    cos_a = (np.trace(Ra @ np.asarray(Rb).T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos_a, -1.0, 1.0))))


@dataclass
class _FinalMatches:
    """Correspondences at the converged pose, in the estimator's order: edges, then corners."""

    pixels: NDArray  # (N, 2) observed px: edge targets on the normals, then mask corners
    world: NDArray  # (N, 3) twin points, ENU m
    kind: NDArray[np.str_]  # (N,) "edge" or "corner"
    edge_normals: NDArray  # (n_edge, 2) outward unit normals of the predicted edge points
    edge_residuals_px: NDArray  # (n_edge,) observed - predicted edge along the normal, px
    corner_pixels: NDArray  # (n_corner, 2) px
    corner_world: NDArray  # (n_corner, 3) ENU m
    sigma_px: float  # pixel sigma handed to the estimator

    @property
    def n_edge(self) -> int:
        return len(self.edge_normals)


def _final(
    ctx: _Ctx,
    obs: NDArray[np.bool_],
    start: _Start,
    R: NDArray,
    C: NDArray,
    limits: _FitLimits,
    notes: list[str],
    it: int,
) -> SilhouetteMatch:
    """Final matches at the converged pose, the estimator, the honest covariance and checks."""
    tpl = ctx.tpl
    m = _final_matches(ctx, obs, R, C, limits)
    est = estimate(tpl.with_correspondences(m.pixels, m.world, m.sigma_px), ctx.method)
    est.notes = (
        notes
        + [
            f"silhouette: {m.n_edge} edge points (point-to-edge), {len(m.corner_pixels)} "
            f"corners, edge sigma {m.sigma_px:.2f} px, {it} iterations"
        ]
        + est.notes
    )
    result = SilhouetteMatch(
        estimate=est, pixels=m.pixels, world=m.world, kind=m.kind, iterations=it, converged=True,
        iou_initial=start.iou_initial, edge_sigma_px=m.sigma_px, notes=notes,
    )  # fmt: skip
    if not est.ok:
        return result
    cov = _point_to_edge_covariance(ctx, est, m)
    kw = dict(reprojection_rms_px=est.reprojection_rms_px, inliers=est.inliers, notes=est.notes)
    gated = _precision_refusal(est, cov, tpl, kw)
    if gated is None:
        gated = _gps_refusal(est, tpl, kw)
    if gated is not None:
        result.estimate = gated
        return result
    result.iou, result.edge_fraction = _final_overlap(ctx, est, start.obs_s, limits.min_gate_px)
    if result.iou < limits.min_iou or result.edge_fraction < limits.min_edge_fraction:
        result.estimate = refused(
            est.method,
            "poor fit",
            f"after alignment the silhouettes overlap {result.iou:.2f} (IoU; need "
            f"{limits.min_iou}) and {result.edge_fraction:.0%} of the twin's edge points find "
            f"the mask edge within {limits.min_gate_px:g} px (need "
            f"{limits.min_edge_fraction:.0%}): a wrong fit, or the twin does not match the scene",
            **kw,
        )
    return result


def _final_matches(
    ctx: _Ctx, obs: NDArray[np.bool_], R: NDArray, C: NDArray, limits: _FitLimits
) -> _FinalMatches:
    """Edge points matched within the final gate plus (``use_corners``) silhouette corners."""
    rend = render(ctx.scene, ctx.tpl.intrinsics, R, C, ctx.step)
    edges = _predicted_edges(ctx.scene, ctx.tpl, R, C, rend, ctx.max_points)
    targets, k = _match_edges(
        edges, ctx.sd_obs, ctx.grad_obs, signed_distance(rend.mask), ctx.step, limits.min_gate_px
    )
    lam = np.einsum("ij,ij->i", targets - edges.uv[k], edges.normal[k])
    cpx, cw = np.zeros((0, 2)), np.zeros((0, 3))
    if limits.use_corners:
        cpx, cw = _corners(ctx.scene, ctx.tpl, R, C, ctx.scene.vertices, rend, obs)
    return _FinalMatches(
        pixels=np.vstack((targets, cpx)),
        world=np.vstack((edges.world[k], cw)),
        kind=np.array(["edge"] * len(k) + ["corner"] * len(cpx), "<U6"),
        edge_normals=edges.normal[k],
        edge_residuals_px=lam,
        corner_pixels=cpx,
        corner_world=cw,
        sigma_px=_edge_sigma_px(lam, ctx.tpl.pixel_sigma_px),
    )


def _edge_sigma_px(lam: NDArray, floor_px: float) -> float:
    """RMS of the normal residuals (px) within 3.5 robust sigmas of their median, at least
    ``floor_px``: the mask's own spread, not inflated by the few edges that still miss."""
    mad = 1.4826 * np.median(np.abs(lam - np.median(lam)))
    core = np.abs(lam - np.median(lam)) <= 3.5 * max(mad, 0.1)
    return max(floor_px, float(np.sqrt(np.mean(lam[core] ** 2))))


def _point_to_edge_covariance(ctx: _Ctx, est: PoseEstimate, m: _FinalMatches) -> NDArray:
    """Set ``est``'s position covariance (ENU m^2) and heading sigma from point-to-edge rows;
    returns the full 6 x 6 covariance (position, rotation)."""
    # The estimator saw each edge point as a 2D point, so its covariance counts the tangential
    # component (zero by construction) as information. Recompute it from the point-to-edge
    # rows of its inliers, 6-DoF with the compass/IMU priors (so a rotation held fixed by the
    # method still contributes its stated uncertainty).
    intr = ctx.tpl.intrinsics
    inl = est.inliers
    ne = m.n_edge
    ie, ic = inl[inl < ne], inl[inl >= ne] - ne
    rpx, rn, rP = _rows(
        m.pixels[ie], m.edge_normals[ie], m.world[ie], m.corner_pixels[ic], m.corner_world[ic]
    )
    fit = edge_step(
        rP, intr.undistort_pixels(rpx), rn, est.R, est.position_enu,
        fx=intr.fx, fy=intr.fy, cx=intr.cx, cy=intr.cy, dof="6dof", sigma_px=m.sigma_px,
        priors=ctx.priors, iterations=0,
    )  # fmt: skip
    # Mask errors are smooth along an edge, so neighbouring samples are not independent:
    # inflate by 1 + rho k (rho: correlation of neighbours' residuals, k: neighbours per
    # sample within CORR_PX), the usual effective-sample-size factor.
    lam = m.edge_residuals_px
    infl = _correlation_inflation(m.pixels[ie], lam[ie] if len(ie) else lam[:0])
    cov = fit.covariance * infl
    if infl > 1.05:
        est.notes.append(f"covariance x{infl:.2f} for correlated edge errors")
    est.covariance_enu = cov[:3, :3]
    est.heading_sigma_deg = float(np.degrees(np.sqrt(max(cov[5, 5], 0.0))))
    return cov


def _precision_refusal(
    est: PoseEstimate, cov: NDArray, tpl: PoseProblem, kw: dict[str, Any]
) -> PoseEstimate | None:
    """Refusal when the silhouette fixes the position no better than half the GPS sigma."""
    hsd = est.horizontal_sigma_m
    if not np.all(np.isfinite(cov)) or hsd is None or hsd > GAIN_FACTOR * tpl.horizontal_sigma_m:
        return refused(
            est.method,
            "degenerate geometry",
            f"the silhouette fixes the position only to {hsd:.2f} m (point-to-edge "
            f"covariance), not better than half the GPS sigma {tpl.horizontal_sigma_m:g} m",
            **kw,
        )
    return None


def _gps_refusal(est: PoseEstimate, tpl: PoseProblem, kw: dict[str, Any]) -> PoseEstimate | None:
    """Refusal when the correction is beyond the chi-square gate of the GPS fix (ENU m)."""
    S = est.covariance_enu + np.diag(
        [tpl.horizontal_sigma_m**2, tpl.horizontal_sigma_m**2, tpl.vertical_sigma_m**2]
    )
    d = est.correction_enu
    m2 = float(d @ np.linalg.solve(S, d))
    if m2 > GPS_GATE_CHI2:
        return refused(
            est.method,
            "inconsistent with GPS prior",
            f"correction {np.round(d, 2).tolist()} m is {np.sqrt(m2):.1f} sigma from the GPS fix",
            **kw,
        )
    return None


def _final_overlap(
    ctx: _Ctx, est: PoseEstimate, obs_s: NDArray[np.bool_], min_gate_px: float
) -> tuple[float, float]:
    """Mask IoU (render grid) and share of twin edge points finding the mask edge at ``est``."""
    final = render(ctx.scene, ctx.tpl.intrinsics, est.R, est.position_enu, ctx.step)
    mask_iou = iou(final.mask, obs_s)
    e2 = _predicted_edges(ctx.scene, ctx.tpl, est.R, est.position_enu, final, ctx.max_points)
    _, k2 = _match_edges(
        e2, ctx.sd_obs, ctx.grad_obs, signed_distance(final.mask), ctx.step, min_gate_px
    )
    return mask_iou, len(k2) / max(len(e2.uv), 1)
