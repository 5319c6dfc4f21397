"""Dense refinement of the video solve: optical flow between the rig's render and the frame.

68 landmarks carry little of what a face does: a landmark detector follows a
blink or a pucker only part of the way, and an expression that moves the skin
between landmarks (cheeks, lids) hardly moves them.  The rig itself says much
more: its texture is the subject's skin.  Per frame, :class:`DenseRefiner`
renders the rig at the landmark solve's pose and the weights so far (grey, at
a reduced scale, only around the face), measures the optical flow from that
render to the frame, and takes one Gauss-Newton step of the pose and the
weights against a thousand or so textured surface points whose projections
should move by the flow, together with the landmark residuals, the eyes'
apertures (the facing lid points' differences, :func:`aperture_rows`) and the
solver's temporal prior.  The pose is eliminated (Schur complement) so that
the weights stay an exact box-constrained QP (:func:`scanrig.retarget.box_qp`).

The weights are the flow's: :class:`scanrig.puppet.VideoPuppeteer` lets the
landmark solve move the pose only, and each frame's step starts from the
previous frame's weights, so the Gauss-Newton iteration goes on from frame to
frame.  Its fixed point is where the render and the frame show the same skin
(zero flow), whatever the flow's shrinkage of small motions; a landmark solve
of the weights first would pull them back every frame towards the tracker's
bias on this face (on the subject-video benchmark's tuning seeds, mean weight
error 0.056 with that solve, 0.046 without, at the same frame rate; two flow
steps per frame after it gave 0.046 at half the frame rate).  A photometric term
(the expressions' texture changes explaining what the flow leaves, in locally
normalised grey) made it worse, 0.039 -> 0.040-0.045 at weights 1-10: the
render's albedo and the frame's lit skin differ by more than a closing lid.

This is analysis by synthesis, with the flow as the data term: unlike the
landmarks, it has no detector bias to calibrate, since the render and the
frame show the same skin.

Where the render cannot show the person's skin, the flow is not read: within a
patch's width of the rig's outline (a patch there sees past the face) and on
the triangles the weights stretch beyond :data:`DENSE_MAX_STRETCH` times their
neutral area (an open mouth spanned by the lips' drawn-out texture, where the
person shows the inside of the mouth).

The same step measures the camera: how the flow's points would move if the
focal length changed (at the frame's scale, the nose against the cheeks), with
the pose and weights solved out, is one frame's evidence on the focal length,
which :class:`scanrig.puppet.FocalEstimate` gathers over the take.

Convention: image coordinates in pixels, ``(x, y) = (col, row)``, pixel
centres at integers; rig coordinates in rig units; :class:`scanrig.retarget.Pose`
maps one to the other.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from ..core import as_unit_float, interpolate, rasterize, rotation_from_vector, sample_texture
from ..correspond import dense_flow, normalised_grey
from ..rig import Rig
from ..scans import uv_to_pixels
from .pose import pose_jacobian, sparse_box_qp

__all__ = ["DENSE_APERTURE_WEIGHT", "DENSE_MAX_STRETCH", "DENSE_PULL_EXPONENT", "DENSE_RELAX", "DENSE_SPARSITY",
           "DenseRefiner", "aperture_rows"]

#: Scale of the flow's robust (Cauchy) weights, frame pixels: a point whose flow is this long
#: counts half.  2, 4 and 8 gave the same mean weight error on the subject-video benchmark's
#: tuning seeds (0.056).
ROBUST_PX = 2.0
#: Variational refinement iterations of the DIS flow (OpenCV's last stage, most of the flow's
#: cost at this size).  On the subject-video benchmark's tuning seeds (rigs with three held-out
#: expressions), mean weight error 0.0451 / 0.0449 / 0.0445 / 0.0448 with 5 / 1 / 2 / 3
#: iterations and 0.0440 with none, the flow 2x faster (15 -> 7 ms on a 190x230 crop).
FLOW_REFINE_ITERATIONS = 0
#: Side of the flow's patches (DIS), render pixels.  The flow is measured only at points at
#: least this far inside the render's outline: a patch across the outline compares the rig's
#: edge with whatever the frame shows beyond it (under the jaw: the neck), and that bias was
#: what made a chin-forward expression fire where none acted.  On the subject-video benchmark's
#: tuning seeds 100-105 (sparsity 0.275), points this far in (8 px) against 2 px (before):
#: moving columns' mean weight error 0.036 -> 0.035, static columns' 0.060 -> 0.039 (5 px 0.051,
#: 10 px 0.044, 12 px 0.045, 16 px 0.052).
FLOW_PATCH_PX = 8
#: The flow solve's sparsity prior and relaxation (``sparsity`` and ``relax`` of
#: :class:`DenseRefiner`; :func:`scanrig.puppet.pose.sparse_box_qp`): the L1 pull chooses which
#: expressions act, and with ``relax`` 1 those are then solved without it (the relaxed lasso: no
#: shrinkage of what acts).  Chosen on the subject-video benchmark's tuning seeds 100-105 (rigs
#: with three held-out expressions, points 8 px inside the outline) by three figures: the mean
#: weight error over the moving columns, over the static ones, and the mean correlation of blink,
#: jawOpen, smile and browsUp (the subjects where one of the four is under 0.8):
#:
#: ======================  ======  ======  ============
#: sparsity, relax         moving  static  r (r < 0.8)
#: ======================  ======  ======  ============
#: 0.1, 0.5 (the landmark   0.041   0.056  0.947 (2)
#: solve's, used before)
#: 0.1, 1                   0.045   0.072  0.947 (2)
#: **0.15, 1**              0.038   0.060  0.954 (1)
#: 0.2, 1                   0.035   0.050  0.939 (3)
#: 0.25, 1                  0.036   0.045  0.926 (4)
#: 0.275, 1                 0.035   0.039  0.914 (4)
#: ======================  ======  ======  ============
#:
#: A stronger pull silences more false firing but delays a blink's onset until it clears the
#: threshold (blink's correlation 0.85 -> 0.65 on seed 102 at 0.275): 0.15 is the strongest that
#: loses no correlation anywhere.
DENSE_SPARSITY = 0.15
DENSE_RELAX = 1.0
#: How the flow solve's L1 pull on each expression follows that expression's evidence in the
#: frame (its information ``a_k``, the pose solved out): the pull is ``sparsity * a_k ** e *
#: mean(a) ** (1 - e)``.  With 1 every expression's pull is relative to its own evidence, so
#: one the camera hardly sees (jawForward: the chin 8 mm forward and 3 mm down; on tuning seed
#: 104 its information is a 45th of jawOpen's, median over the frames) is as free to act as one
#: it sees well, and the rig's mismatch with the person is what it then explains (jawForward
#: firing with jawOpen and puff).  Below 1 a
#: weakly seen expression needs more evidence to act.  On the subject-video benchmark's tuning
#: seeds 100-105 (moving / static columns' MAE, the lowest correlation of blink, jawOpen, smile
#: and browsUp per subject):
#:
#: ========  ======  ======  =====================================
#: exponent  moving  static  lowest r on 100 / 101 / 102 / 103 / 104 / 105
#: ========  ======  ======  =====================================
#: 1         0.031   0.040   0.87 / 0.96 / 0.93 / 0.99 / 0.70 / 0.90
#: 0.9       0.029   0.036   0.90 / 0.96 / 0.87 / 0.98 / 0.70 / 0.91
#: 0.85      0.028   0.033   0.82 / 0.96 / 0.87 / 0.98 / 0.75 / 0.90
#: 0.8       0.028   0.028   0.92 / 0.96 / 0.85 / 0.97 / 0.76 / 0.89
#: 0.75      0.027   0.024   0.91 / 0.96 / 0.71 / 0.97 / 0.61 / 0.89
#: 0.5       0.028   0.008   blink 0.43-0.68 on five of the six
#: ========  ======  ======  =====================================
#:
#: Blink is the other weakly seen expression (the lids are a small part of the face: its
#: information on 104 is about jawForward's): 0.8 was then the lowest exponent that took no
#: subject's four correlations under 0.8.  Since the eyes' apertures have rows of their own
#: (:data:`DENSE_APERTURE_WEIGHT`) blink has evidence besides the lid points' positions, and the
#: exponent was measured again on tuning seeds 100-111 (rigs of the fifth stop of 2026-12-25,
#: three held-out expressions; mean blink correlation, its lowest, the subjects with one of the
#: four under 0.8):
#:
#: ========  ======  ======================  ==================  ====
#: exponent  moving  static (worst subject)  blink mean / lowest  < 0.8
#: ========  ======  ======================  ==================  ====
#: 0.8       0.0226  0.0182 (0.041, 100)     0.914 / 0.83        0
#: **0.7**   0.0222  0.0118 (0.035, 109)     0.902 / 0.81        0
#: 0.65      0.0220  0.0076 (0.028, 109)     0.894 / 0.74        2
#: 0.6       0.0223  0.0059 (0.028, 109)     0.864 / 0.58        2
#: ========  ======  ======================  ==================  ====
#:
#: 0.7 is again the lowest that takes no subject's four correlations under 0.8 (jawForward's
#: false weight on 100 0.107 -> 0.054; 108's blink 0.83 -> 0.82, at 0.65 0.74).
DENSE_PULL_EXPONENT = 0.7
#: The weight of the eyes' apertures in the flow step (:func:`aperture_rows`), times their lid
#: points' own.  The lid points' positions carry a blink, but also whatever the pose and the
#: tracker's coupling move them by; the distance between facing lid points is what a blink
#: changes and little else.  On tuning seed 110 an isolated blink of 0.87 read 0.00 for 12
#: frames, and MediaPipe saw it (the aperture 0.39 -> 0.16 of the eye's width).  On the
#: subject-video benchmark's tuning seeds 100-111 (rigs with three held-out expressions), moving
#: / static columns' weight error and blink's correlation (mean over the subjects where it
#: fires; lowest):
#:
#: ========  ======  ======  ==============================
#: weight    moving  static  blink r (mean, lowest)
#: ========  ======  ======  ==============================
#: 0         0.0256  0.0284  0.870, 0.64 (110; 108 never)
#: 4         0.0241  0.0261  0.900, 0.62 (108)
#: **10**    0.0236  0.0257  0.923, 0.83 (108)
#: 20        0.0240  0.0242  0.910, 0.84 (106: 0.96 -> 0.84)
#: ========  ======  ======  ==============================
#:
#: (these with every pair weighted by the middle lid points' mean confidence; the landed rows
#: take each pair's own, the README's figures).  With 10 one subject has one of blink, jawOpen,
#: smile, browsUp under 0.8 (108's browsUp, 0.70), against three without.
DENSE_APERTURE_WEIGHT = 10.0
#: The flow is not measured on the rig's triangles stretched to more than this many times their
#: area in the neutral by the weights so far.  The build's open mouth spans the lips' gap with
#: such triangles, their texture the lips' drawn out, where the person's mouth shows its dark
#: inside: the flow there says more about the rig than about the face, and on the subject-video
#: benchmark's tuning seeds 100-105 it made jawForward fire with jawOpen and puff.  Mean weight
#: error, moving / static columns: all points 0.032 / 0.045; without those stretched more than
#: 1.5x 0.031 / 0.040, 2x 0.031 / 0.040 (seed 100's static columns 0.045 -> 0.028), 3x
#: 0.032 / 0.043.
DENSE_MAX_STRETCH = 2.0


def _doubled_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) twice the area of each of ``faces`` (F, 3) on ``vertices`` (V, 3) (the cross product's
    length, written out: with ``np.cross`` it takes 2.5 times as long on a rig's 24k triangles)."""
    a = vertices[faces[:, 0]]
    e1, e2 = vertices[faces[:, 1]] - a, vertices[faces[:, 2]] - a
    c0 = e1[:, 1] * e2[:, 2] - e1[:, 2] * e2[:, 1]
    c1 = e1[:, 2] * e2[:, 0] - e1[:, 0] * e2[:, 2]
    c2 = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    return np.sqrt(c0 * c0 + c1 * c1 + c2 * c2)


def _blend(base: np.ndarray, weights: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """``base + sum_k weights[k] * offsets[k]`` over the weights that are not 0, in ``base``'s dtype.

    The relaxed sparsity leaves a few expressions acting at a time: adding those alone is 3x
    faster than a ``tensordot`` over all of them (which also widens float32 textures to float64).
    """
    out = np.array(base, copy=True)
    for k in np.flatnonzero(weights):
        out += offsets[k] * out.dtype.type(weights[k])
    return out


class DenseRefiner:
    """One flow-based Gauss-Newton step per frame on top of :class:`scanrig.retarget.PoseExpressionSolver`.

    Parameters
    ----------
    rig : Rig
        Loaded with textures.
    solver : PoseExpressionSolver
        The landmark solver whose pose, weights and priors are refined
        (its state is updated in place).
    masks : bool
        Render the masked expressions (as the solver does).
    face_px : int
        The face is rendered and the flow measured with the face about this
        many pixels wide (frames with a bigger face are reduced): the cost
        stays fixed whatever the video size.
    samples : int
        Most surface points used per frame.
    dense_weight : float
        Weight of all the flow points together relative to all the landmarks.
    sparsity, relax : float, optional
        The weights' L1 pull towards 0 (as :class:`PoseExpressionSolver`'s ``sparsity``, plus the
        solver's :attr:`~PoseExpressionSolver.combination_pull`; stronger, relative to its
        evidence, on an expression the frame shows less: :data:`DENSE_PULL_EXPONENT`) and how much
        of its shrinkage the expressions that act take back (default :data:`DENSE_SPARSITY`,
        :data:`DENSE_RELAX`).

    Attributes
    ----------
    last_points : int
        Surface points the last refinement measured the flow at.
    last_faces : (last_points,) int64
        The rig's triangle under each of them (none stretched beyond :data:`DENSE_MAX_STRETCH`).
    """

    def __init__(self, rig: Rig, solver, *, masks: bool = True, face_px: int = 160, samples: int = 1500,
                 dense_weight: float = 10.0, texture_size: int = 256, finest_scale: int = 0,
                 sparsity: float | None = None, relax: float | None = None):
        if rig.neutral_texture.size == 0:
            raise ValueError("dense refinement renders the rig: load it with textures")
        self.solver = solver
        self.faces = np.ascontiguousarray(rig.faces, np.int64)
        obs = np.flatnonzero(solver.observable)
        self.obs = obs
        size = int(texture_size)

        def grey(t):
            small = cv2.resize(as_unit_float(t), (size, size), interpolation=cv2.INTER_AREA)
            return cv2.cvtColor(small, cv2.COLOR_RGB2GRAY)

        self.t0 = grey(rig.neutral_texture)
        dt = []
        for k in obs:
            d = grey(rig.textures[k]) - self.t0
            if masks and rig.masks is not None:
                d *= cv2.resize(rig.texture_mask(int(k)), (size, size), interpolation=cv2.INTER_AREA)
            dt.append(d)
        self.dt = np.stack(dt) if dt else np.zeros((0, size, size), np.float32)
        self.uvp = uv_to_pixels(rig.uv, size, size).astype(np.float32)
        self.neutral = rig.neutral.astype(np.float64)
        self.neutral_doubled_areas = _doubled_areas(self.neutral, self.faces)
        dv = rig.deltas[obs].astype(np.float64)
        if masks and rig.masks is not None:
            dv = dv * rig.vertex_masks()[obs][..., None]
        self.dv = dv  # (Ko, V, 3)
        self.face_px, self.samples, self.dense_weight = int(face_px), int(samples), float(dense_weight)
        self.finest_scale = int(finest_scale)
        self.l1 = float(DENSE_SPARSITY if sparsity is None else sparsity) + solver.combination_pull
        self.relax = float(DENSE_RELAX if relax is None else relax)
        self.rng = np.random.default_rng(0)
        self.face_width = 2.5 * solver.iod  # rig units
        self.last_points = 0
        self.last_faces = np.zeros(0, np.int64)

    # ---------------------------------------------------------------- rendering

    def _render(self, pose, w: np.ndarray, frame_shape: tuple[int, int]):
        """Grey render around the face: (image, G-buffer, crop origin (x0, y0), scale, vertices).

        The crop is the landmarks' box (brows to chin, contour to contour)
        grown by a tenth of its size: the skin whose motion the expressions
        make, not the hair or the neck.
        """
        verts = _blend(self.neutral, w, self.dv)
        y = (verts - pose.origin) @ pose.rotation.T
        xy = pose.scale * y[:, :2] / (1.0 + pose.kappa * y[:, 2:3]) + pose.translation
        scale = min(1.0, self.face_px / max(pose.scale * self.face_width, 1.0))
        h, w_img = frame_shape
        box = pose.project(self.solver._shape(w))
        margin = 0.1 * (box.max(0) - box.min(0))
        lo = np.maximum(np.floor(box.min(0) - margin), 0)
        hi = np.minimum(np.ceil(box.max(0) + margin), [w_img - 1, h - 1])
        if np.any(hi - lo < 16):
            return None
        width, height = (int((hi - lo)[0] * scale) + 1, int((hi - lo)[1] * scale) + 1)
        pix = (xy - lo) * scale  # crop pixel = (frame pixel - lo) * scale (pixel centres kept, to 1/2 px)
        near = (pix[:, 0] > -2) & (pix[:, 1] > -2) & (pix[:, 0] < width + 1) & (pix[:, 1] < height + 1)
        inside = near[self.faces].any(axis=1)
        gb = rasterize(pix, y[:, 2], self.faces, width=width, height=height, face_mask=inside)
        tex = _blend(self.t0, w, self.dt)
        img = sample_texture(tex[..., None], interpolate(gb, self.faces, self.uvp))[..., 0]
        return img, gb, lo, scale, verts

    # ---------------------------------------------------------------- refinement

    def refine(self, frame_gray: np.ndarray, landmarks: np.ndarray) -> bool:
        """Refine ``solver.pose`` and ``solver.w_obs`` in place with the flow from render to frame.

        ``frame_gray`` (H, W) uint8; ``landmarks`` (N, 2) the frame's
        (smoothed) landmarks in pixels, as given to the solver.  False when
        there was nothing to measure (no pose yet, the face too small or
        outside the frame): the solver's state is then unchanged.
        """
        s = self.solver
        pose, w_cur = s.pose, s.w_obs.copy()
        if pose is None or len(w_cur) == 0:
            return False
        out = self._render(pose, w_cur, frame_gray.shape)
        if out is None:
            return False
        img, gb, lo, scale, verts = out
        mask = gb.face >= 0
        height, width = mask.shape
        # the frame, cut and scaled into the render's pixels
        m = np.array([[scale, 0, -lo[0] * scale], [0, scale, -lo[1] * scale]], np.float64)
        interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
        frame = cv2.warpAffine(frame_gray, m, (width, height), flags=interp, borderMode=cv2.BORDER_REPLICATE)
        inner = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        if inner.sum() < 200:  # the face (nearly) outside the frame: nothing to measure
            return False
        sigma = max(2.0, 0.03 * width)
        # render and frame differ in exposure and shading: the flow compares their local texture only
        a = normalised_grey(img, inner, inner, sigma)
        b = normalised_grey(frame.astype(np.float32) / 255.0, np.ones(inner.shape, np.float32), np.ones_like(inner), sigma)
        flow = dense_flow(b, a, finest_scale=self.finest_scale, patch_size=FLOW_PATCH_PX, patch_stride=4,
                          refine_iterations=FLOW_REFINE_ITERATIONS)
        # textured points of the render (flow is defined by texture), spread over the face, and
        # far enough inside the rig's outline that no flow patch there sees past it (the jaw line)
        gx = cv2.Sobel(a, cv2.CV_32F, 1, 0, ksize=3)
        gy = cv2.Sobel(a, cv2.CV_32F, 0, 1, ksize=3)
        grad = np.hypot(gx, gy)
        side = 2 * FLOW_PATCH_PX + 1
        deep = cv2.erode(mask.astype(np.uint8), np.ones((side, side), np.uint8)).astype(bool)
        cand = np.flatnonzero(deep.ravel() & (grad.ravel() > np.percentile(grad[inner], 40)))
        if len(cand) < 50:
            return False
        pick = self.rng.choice(cand, size=min(self.samples, len(cand)), replace=False)
        fid = gb.face.ravel()[pick]
        stretch = _doubled_areas(verts, self.faces[fid]) / np.maximum(self.neutral_doubled_areas[fid], 1e-30)
        keep = stretch <= DENSE_MAX_STRETCH
        pick, fid = pick[keep], fid[keep]
        if len(pick) < 50:
            return False
        rows, cols = np.divmod(pick, width)
        bc = gb.bary[rows, cols].astype(np.float64)  # (n, 3)
        tri = self.faces[fid]  # (n, 3)
        pts = np.einsum("nj,njc->nc", bc, verts[tri])
        dpts = np.einsum("nj,knjc->knc", bc, self.dv[:, tri]) if len(w_cur) else np.zeros((0, len(pick), 3))
        r_dense = flow[rows, cols].astype(np.float64) / scale  # frame pixels
        # robust (Cauchy) weights against flow outliers: occlusions, specularities
        mag = np.linalg.norm(r_dense, axis=1)
        c = 1.0 / (1.0 + (mag / ROBUST_PX) ** 2)

        x = np.asarray(landmarks, np.float64)[s.valid]
        lmk = s._shape(w_cur)
        r_lmk = x - pose.project(lmk)
        j_p_d, j_w_d = self._jacobian(pose, pts, dpts)
        j_p_l, j_w_l = self._jacobian(pose, lmk, s.dL)
        cl = np.repeat(s.c, 2)
        cd = np.repeat(c, 2) * self.dense_weight * float(s.c.sum()) / max(float(c.sum()), 1e-9)
        r_ap, j_p_a, j_w_a, c_ap = aperture_rows(s.scheme.lid_pairs, s.valid, s.c, r_lmk, j_p_l, j_w_l)
        jp = np.concatenate([j_p_d, j_p_l, j_p_a])
        jw = np.concatenate([j_w_d, j_w_l, j_w_a])
        r = np.concatenate([r_dense.reshape(-1), r_lmk.reshape(-1), r_ap])
        cw = np.concatenate([cd, cl, DENSE_APERTURE_WEIGHT * c_ap])
        hpp = jp.T @ (jp * cw[:, None])
        hpw = jp.T @ (jw * cw[:, None])
        hww = jw.T @ (jw * cw[:, None])
        gp, gw = jp.T @ (cw * r), jw.T @ (cw * r)
        hpp += np.diag(np.full(len(hpp), 1e-6 * np.diag(hpp).mean() + 1e-12))
        hpp_inv = np.linalg.inv(hpp)
        a_red = hww - hpw.T @ hpp_inv @ hpw
        b_red = gw - hpw.T @ hpp_inv @ gp
        diag = np.maximum(np.diag(a_red), 1e-4 * max(float(np.diag(a_red).mean()), 1e-12))
        lam_t, lam_0 = s.smoothing * diag, s.damping * diag
        if s.focal is not None:
            self._measure_focal(pose, pts, r_dense.reshape(-1), cd, jp[:len(cd)], jw[:len(cd)],
                                hpp, hpw, hww + np.diag(lam_t + lam_0), gp, gw)
        w_prev = s.w_prev
        h = a_red + np.diag(lam_t + lam_0)
        g = b_red + a_red @ w_cur + lam_t * w_prev
        pull = self.l1 * diag ** DENSE_PULL_EXPONENT * float(diag.mean()) ** (1.0 - DENSE_PULL_EXPONENT)
        w_new = sparse_box_qp(h, g, pull, w_cur, relax=self.relax)
        dp = hpp_inv @ (gp - hpw @ (w_new - w_cur))
        rot = rotation_from_vector(dp[:3]) @ pose.rotation
        u, _, vt = np.linalg.svd(rot)
        pose = type(pose)(rotation=u @ vt, scale=float(pose.scale * math.exp(float(np.clip(dp[3], -0.2, 0.2)))),
                          translation=pose.translation + dp[4:6], kappa=pose.kappa, origin=pose.origin)
        s.pose, s.w_obs = pose, w_new
        self.last_points, self.last_faces = len(pick), fid
        return True

    def _measure_focal(self, pose, pts: np.ndarray, r: np.ndarray, cw: np.ndarray, jp: np.ndarray,
                       jw: np.ndarray, hpp: np.ndarray, hpw: np.ndarray, hww: np.ndarray, gp: np.ndarray,
                       gw: np.ndarray) -> None:
        """Add this frame's evidence on the focal length to ``solver.focal``.

        The flow's residuals ``r`` (2n,) at the render's points ``pts`` (n, 3), weights ``cw``
        (2n,), give the Gauss-Newton gradient and information on ``log focal`` (at a fixed
        ``scale``, ``kappa = scale / focal``), with this frame's pose and weights solved out by
        their normal equations (``hpp``, ``hpw``, ``hww``, ``gp``, ``gw``: the whole frame's, the
        landmarks' rows included; ``jp``, ``jw``: the flow's rows).
        """
        _, j7, _ = pose_jacobian(pose, pts, perspective=True)
        jf = -pose.kappa * j7[:, :, 6].reshape(-1)  # d proj / d log focal
        cf = cw * jf
        h_af = np.concatenate([jp.T @ cf, jw.T @ cf])
        h_aa = np.block([[hpp, hpw], [hpw.T, hww]])
        try:
            sol = np.linalg.solve(h_aa, np.stack([h_af, np.concatenate([gp, gw])], axis=1))
        except np.linalg.LinAlgError:
            return
        self.solver.focal.update(float(cf @ r - h_af @ sol[:, 1]), float(cf @ jf - h_af @ sol[:, 0]))

    @staticmethod
    def _jacobian(pose, pts: np.ndarray, dpts: np.ndarray):
        """d proj / d (rotation, log scale, translation) (2n, 6) and d proj / d w (2n, Ko)."""
        _, jp, jx = pose_jacobian(pose, pts, perspective=False)
        jw = np.einsum("nij,knj->nik", jx, dpts)  # (n, 2, Ko)
        return jp.reshape(-1, 6), jw.reshape(-1, dpts.shape[0])


def aperture_rows(lid_pairs: np.ndarray, valid: np.ndarray, confidence: np.ndarray, r_lmk: np.ndarray,
                  j_pose: np.ndarray, j_weights: np.ndarray):
    """The eyes' apertures as rows of the flow step's least squares: for each facing pair of lid
    points (``lid_pairs``, (P, 2) upper, lower, in the tracker's numbering), the residual and
    Jacobians of the lower point less the upper one.

    A common motion of both points (a translation of the face, the tracker's drift) cancels in
    the difference; what remains is the lids' opening, which a blink changes.

    Parameters
    ----------
    valid : (N,) bool
        The tracker's landmarks on the rig; ``confidence``, ``r_lmk``, ``j_pose`` and ``j_weights``
        are over these (n of them).
    confidence : (n,) float
    r_lmk : (n, 2) float
        Landmark residuals, frame pixels.
    j_pose, j_weights : (2n, 6), (2n, K) float
        Their Jacobians (x and y rows interleaved).

    Returns
    -------
    r : (2Q,), j_pose : (2Q, 6), j_weights : (2Q, K), weight : (2Q,)
        Q the pairs with both points valid; the weight is the two points' mean confidence.
    """
    pos = np.full(len(valid), -1, np.int64)
    pos[np.flatnonzero(valid)] = np.arange(int(np.count_nonzero(valid)))
    pairs = pos[np.asarray(lid_pairs, np.int64).reshape(-1, 2)]
    pairs = pairs[(pairs >= 0).all(axis=1)]
    up, down = pairs[:, 0], pairs[:, 1]
    rows_up = np.stack([2 * up, 2 * up + 1], axis=1).ravel()
    rows_down = np.stack([2 * down, 2 * down + 1], axis=1).ravel()
    r = (np.asarray(r_lmk)[down] - np.asarray(r_lmk)[up]).reshape(-1)
    weight = np.repeat(0.5 * (np.asarray(confidence)[up] + np.asarray(confidence)[down]), 2)
    return r, j_pose[rows_down] - j_pose[rows_up], j_weights[rows_down] - j_weights[rows_up], weight
