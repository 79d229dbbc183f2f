r"""Training samples for the posture prior: motion capture seen through random virtual cameras, with 2D errors
like BlazePose's.

**Virtual cameras** (:func:`random_cameras`). Around each sample's person (lab frame, +Y up, metres): yaw uniform
all round, horizontal distance 1.8–7 m, camera height 0.3–2.3 m, aimed at a point on the body's axis with the person
anywhere in the middle of the view, roll ±4°, and a field of view of 45–80° across the long side of a 16:9 image in
landscape or portrait (phones and webcams) — so that the model does not learn one studio's eight cameras.

**Other bodies** (:func:`augment_bodies`): each sample's skeleton is mirrored left/right with probability ½ and
its segments are rescaled by independent factors (pelvis, trunk, each humerus, forearm, femur and tibia: ±6 %
standard deviation, Winter's anthropometric spread), so that three subjects' motion does not teach three bodies.

**New poses** (:func:`recombine_arms`): with some probability a sample gets the arms of another random frame
(relative to its thorax), so that the network sees arm poses with trunks and legs they were not recorded with.
With :func:`flex_hinges` an elbow (or a knee) of a sample is bent or straightened about its own hinge axis (the
normal of the limb's plane, kept), so that flexions are seen in limb positions that were recorded with others.

**BlazePose's error model** (:class:`ErrorModel`, fitted by :func:`fit_error_model` on BlazePose/ground-truth pairs).
BlazePose's landmarks are not motion capture's joint centres, and its errors are smooth in time. Per joint ``j``:

* an offset ``o_j`` (metres) in the frame of its segment ``B_j`` (axis along the segment, lateral from the
  pelvis or shoulder line): ``X̃_j = X_j + B_j·o_j`` — e.g. BlazePose's hip landmarks sit above and outside the
  Vicon hip joint centres. Fitted by least squares on the linearised projection ``Δp ≈ ∂π/∂X · B_j·o_j`` of
  hip-centred 2D residuals (so a calibration's translation error drops out), all joints at once since the hips'
  offsets move the centre;
* a residual 2D noise, per joint, in units of the 2D size ``s`` (:mod:`physiopose.engine.posture_prior.features`):
  standard deviation ``σ_j`` and a first-order autoregression with lag-one correlation ``ρ_j`` at 60 frames/s, so
  that the taps of one sample share most of their error as BlazePose's frames do;
* gross errors: with probability ``p_gross`` a joint of a sample is off by ``N(0, σ_gross²)`` (units of ``s``) on all
  its taps.

The fitted values are stored in the prior's metadata.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from physiopose.engine.posture_prior.features import MIRROR_JOINTS, limb_inclinations, prior_features
from physiopose.engine.skeleton import (
    J_L_HIP,
    J_L_SHOULDER,
    J_R_HIP,
    J_R_SHOULDER,
    JOINT_OF_LANDMARK,
    L_ANKLE,
    L_ELBOW,
    L_KNEE,
    L_WRIST,
    N_JOINTS,
    R_ANKLE,
    R_ELBOW,
    R_KNEE,
    R_WRIST,
    points_from_joints,
)

_J = JOINT_OF_LANDMARK
SEGMENT_OF_JOINT: tuple[tuple[int, int, str], ...] = (
    # (proximal point, distal point, lateral reference) of the segment frame of each joint, in JOINTS order;
    # -1 / -2 stand for the hip / shoulder mid-points.
    (-1, -2, "shoulders"),  # left shoulder: thorax
    (-1, -2, "shoulders"),  # right shoulder
    (J_L_SHOULDER, _J[L_ELBOW], "shoulders"),  # left elbow: upper arm
    (J_R_SHOULDER, _J[R_ELBOW], "shoulders"),
    (_J[L_ELBOW], _J[L_WRIST], "shoulders"),  # left wrist: forearm
    (_J[R_ELBOW], _J[R_WRIST], "shoulders"),
    (-1, -2, "hips"),  # left hip: pelvis
    (-1, -2, "hips"),
    (J_L_HIP, _J[L_KNEE], "hips"),  # left knee: thigh
    (J_R_HIP, _J[R_KNEE], "hips"),
    (_J[L_KNEE], _J[L_ANKLE], "hips"),  # left ankle: shank
    (_J[R_KNEE], _J[R_ANKLE], "hips"),
)


def segment_frames(joints: np.ndarray) -> np.ndarray:
    """``(..., 12, 3)`` joints → ``(..., 12, 3, 3)`` orthonormal frames ``B_j`` (columns: lateral towards the
    person's left, along the segment (proximal → distal; hip → shoulder mid-point for the torso joints), their
    cross product)."""
    pts = points_from_joints(joints)
    hip_mid, sh_mid = pts[..., -1, :], pts[..., -2, :]
    lat = {
        "hips": joints[..., J_L_HIP, :] - joints[..., J_R_HIP, :],
        "shoulders": joints[..., J_L_SHOULDER, :] - joints[..., J_R_SHOULDER, :],
    }
    out = np.empty(joints.shape[:-1] + (3, 3))
    for j, (a, b, ref) in enumerate(SEGMENT_OF_JOINT):
        pa = hip_mid if a == -1 else joints[..., a, :]
        pb = sh_mid if b == -2 else joints[..., b, :]
        ax = pb - pa
        ax = ax / (np.linalg.norm(ax, axis=-1, keepdims=True) + 1e-12)
        lx = lat[ref] - np.sum(lat[ref] * ax, axis=-1, keepdims=True) * ax
        lx = lx / (np.linalg.norm(lx, axis=-1, keepdims=True) + 1e-12)
        out[..., j, :, 0] = lx
        out[..., j, :, 1] = ax
        out[..., j, :, 2] = np.cross(lx, ax)
    return out


@dataclass(frozen=True)
class ErrorModel:
    """BlazePose's 2D errors against motion-capture joint centres (module docstring). Lists are per joint."""

    offsets_m: tuple[tuple[float, float, float], ...]
    """o_j: (lateral, along the segment, forward) metres in the segment frame."""
    noise_std: tuple[float, ...]
    """σ_j, units of the 2D size s."""
    noise_rho: tuple[float, ...]
    """ρ_j, lag-one correlation at 60 frames/s."""
    p_gross: float = 0.02
    gross_std: float = 0.5
    fps: float = 60.0

    @classmethod
    def none(cls) -> ErrorModel:
        """No offsets, a small white noise (for tests and for mocap without BlazePose pairs)."""
        return cls(((0.0, 0.0, 0.0),) * N_JOINTS, (0.03,) * N_JOINTS, (0.9,) * N_JOINTS, 0.0, 0.0)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> ErrorModel:
        return cls(
            tuple(tuple(float(v) for v in o) for o in d["offsets_m"]),  # type: ignore[misc]
            tuple(float(v) for v in d["noise_std"]),
            tuple(float(v) for v in d["noise_rho"]),
            float(d.get("p_gross", 0.02)),
            float(d.get("gross_std", 0.5)),
            float(d.get("fps", 60.0)),
        )


def focal(points_cam: np.ndarray) -> np.ndarray:
    """``(..., 3)`` camera frame → ``(..., 2)`` focal-plane coordinates ``(x/z, y/z)``."""
    return points_cam[..., :2] / points_cam[..., 2:3]


def _two_d_size(p: np.ndarray) -> np.ndarray:
    h = 0.5 * (p[..., J_L_HIP, :] + p[..., J_R_HIP, :])
    return np.sqrt(np.mean(np.sum((p - h[..., None, :]) ** 2, axis=-1), axis=-1))


def _hip_centred_design(xg: np.ndarray) -> np.ndarray:
    """``(T, 12, 3)`` camera-frame joints → ``(T, 24, 36)``: the linearised hip-centred 2D residual of offsets
    ``o`` (36,) in the segment frames, ``r_j = A_j·o_j − ½(A_LH·o_LH + A_RH·o_RH)`` with ``A_j = ∂π/∂X · B_j``."""
    z = xg[..., 2]
    jac = np.zeros(xg.shape[:2] + (2, 3))
    jac[..., 0, 0] = 1 / z
    jac[..., 1, 1] = 1 / z
    jac[..., 0, 2] = -xg[..., 0] / z**2
    jac[..., 1, 2] = -xg[..., 1] / z**2
    a = jac @ segment_frames(xg)  # (T, 12, 2, 3)
    t = len(xg)
    m = np.zeros((t, N_JOINTS, 2, N_JOINTS, 3))
    for j in range(N_JOINTS):
        m[:, j, :, j, :] += a[:, j]
        m[:, j, :, J_L_HIP, :] -= 0.5 * a[:, J_L_HIP]
        m[:, j, :, J_R_HIP, :] -= 0.5 * a[:, J_R_HIP]
    return m.reshape(t, 2 * N_JOINTS, 3 * N_JOINTS)


def fit_error_model(pairs: list[tuple[np.ndarray, np.ndarray]], fps: float = 60.0) -> ErrorModel:
    """Fit :class:`ErrorModel` to BlazePose/ground-truth pairs.

    Args:
        pairs: per camera-sequence ``(blaze_focal (T, 12, 2), gt_cam (T, 12, 3))``: BlazePose's 2D as focal-plane
            coordinates and the time-aligned ground-truth joint centres in that camera's frame (NaN rows skipped).
        fps: their frame rate.
    """
    n_u = 3 * N_JOINTS
    ata = np.zeros((n_u, n_u))
    atb = np.zeros(n_u)
    kept = []
    for pb, xg in pairs:
        ok = np.isfinite(pb).all(axis=(1, 2)) & np.isfinite(xg).all(axis=(1, 2))
        pb, xg = pb[ok], xg[ok]
        if len(pb) < 10:
            continue
        pg = focal(xg)
        hb = 0.5 * (pb[:, J_L_HIP] + pb[:, J_R_HIP])
        hg = 0.5 * (pg[:, J_L_HIP] + pg[:, J_R_HIP])
        r = (pb - hb[:, None]) - (pg - hg[:, None])  # hip-centred residual (T, 12, 2)
        m = _hip_centred_design(xg)  # (T, 24, 36): r ≈ m · o
        big = np.linalg.norm(r, axis=-1) > 3 * _two_d_size(pg)[:, None]
        w = np.repeat((~big).astype(float), 2, axis=1)
        ata += np.einsum("tr,tri,trk->ik", w, m, m)
        atb += np.einsum("tr,tri,tr->i", w, m, r.reshape(len(r), -1))
        kept.append((xg, m, r))
    if not kept:
        raise ValueError("no BlazePose/ground-truth pair with at least 10 valid frames")
    ridge = 1e-6 * np.trace(ata) / n_u
    offsets = np.linalg.solve(ata + ridge * np.eye(n_u), atb).reshape(N_JOINTS, 3)
    res_all, ac_num, ac_den = [], np.zeros(N_JOINTS), np.zeros(N_JOINTS)
    for xg, m, r in kept:
        pred = (m @ offsets.reshape(-1)).reshape(r.shape)
        e = (r - pred) / _two_d_size(focal(xg))[:, None, None]
        e = e - np.median(e, axis=0)  # a camera's own constant bias is not BlazePose's
        res_all.append(e)
        ac_num += np.sum(e[1:] * e[:-1], axis=(0, 2))
        ac_den += np.sum(e * e, axis=(0, 2))
    e_all = np.concatenate(res_all)
    mag = np.linalg.norm(e_all, axis=-1)
    gross = mag > 0.5
    p_gross = float(gross.mean())
    # robust σ per coordinate: 1.4826 · MAD of the non-gross errors
    std = np.array([1.4826 * np.median(np.abs(e_all[~gross[:, j], j])) for j in range(N_JOINTS)])
    rho = np.clip(ac_num / ac_den, 0.0, 0.999)
    gross_std = float(np.sqrt(np.mean(mag[gross] ** 2) / 2)) if gross.any() else 0.5
    return ErrorModel(
        tuple((float(o[0]), float(o[1]), float(o[2])) for o in offsets),
        tuple(float(v) for v in std),
        tuple(float(v) for v in rho),
        p_gross,
        gross_std,
        float(fps),
    )


def random_cameras(rng: np.random.Generator, root_lab: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Random virtual cameras around people at ``root_lab`` ``(N, 3)`` (lab frame, +Y up, floor at Y≈0):
    rotations ``(N, 3, 3)`` and translations ``(N, 3)`` with ``p_cam = R·p_lab + t`` (x right, y down, z forward)."""
    n = len(root_lab)
    yaw = rng.uniform(0, 2 * np.pi, n)
    dist = rng.uniform(1.8, 7.0, n)
    height = rng.uniform(0.3, 2.3, n)
    pos = root_lab + np.stack([dist * np.cos(yaw), np.zeros(n), dist * np.sin(yaw)], axis=1)
    pos[:, 1] = height
    target = root_lab + np.stack([np.zeros(n), rng.uniform(-0.35, 0.45, n), np.zeros(n)], axis=1)
    fwd = target - pos
    fwd /= np.linalg.norm(fwd, axis=1, keepdims=True)
    up = np.array([0.0, 1.0, 0.0])
    x = np.cross(fwd, up)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(fwd, x)
    rot = np.stack([x, y, fwd], axis=1)  # rows
    # off-centre the person (yaw/pitch of the view by up to a third of a ~60° field), roll ±4°
    off_yaw = rng.uniform(-0.35, 0.35, n)
    off_pitch = rng.uniform(-0.25, 0.25, n)
    roll = rng.normal(0.0, np.radians(4.0), n)
    rot = _rot_z(roll) @ _rot_x(off_pitch) @ _rot_y(off_yaw) @ rot
    t = -np.einsum("nij,nj->ni", rot, pos)
    return rot, t


def _rot_x(a):
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


def _rot_y(a):
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def _rot_z(a):
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


_CHAINS = (
    # (parent, child, scale group) in the order the chain is rebuilt; -1 is the hip mid-point
    (-1, J_L_HIP, 0), (-1, J_R_HIP, 0), (-1, J_L_SHOULDER, 1), (-1, J_R_SHOULDER, 1),
    (J_L_SHOULDER, _J[L_ELBOW], 2), (J_R_SHOULDER, _J[R_ELBOW], 3), (_J[L_ELBOW], _J[L_WRIST], 4),
    (_J[R_ELBOW], _J[R_WRIST], 5), (J_L_HIP, _J[L_KNEE], 6), (J_R_HIP, _J[R_KNEE], 7), (_J[L_KNEE], _J[L_ANKLE], 8),
    (_J[R_KNEE], _J[R_ANKLE], 9),
)  # fmt: skip


_GROUPS = np.array([group for _parent, _child, group in _CHAINS])
"""Scale group of each segment of :data:`_CHAINS`."""


def _rescaled(joints: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """``(..., 12, 3)`` joints with each segment of :data:`_CHAINS` scaled by ``scale`` ``(..., 12)`` (one factor
    per segment, broadcast over the leading axes), its direction kept: rebuilt from the hip mid-point outwards."""
    out = joints.copy()
    hip_mid = 0.5 * (joints[..., J_L_HIP, :] + joints[..., J_R_HIP, :])
    for k, (parent, child, _group) in enumerate(_CHAINS):
        p_src = hip_mid if parent == -1 else joints[..., parent, :]
        p_new = hip_mid if parent == -1 else out[..., parent, :]
        out[..., child, :] = p_new + scale[..., k, None] * (joints[..., child, :] - p_src)
    return out


def augment_bodies(rng: np.random.Generator, joints: np.ndarray, scale_std: float = 0.06) -> np.ndarray:
    """``(N, K, 12, 3)`` lab-frame samples (K taps of one body each) → other bodies doing the same: mirrored
    (lab x → −x with left and right exchanged) with probability ½, segments rescaled by ``N(1, scale_std²)``
    factors (one per segment group and sample, the same on every tap), rebuilt from the hip mid-point outwards."""
    n = joints.shape[0]
    out = joints.copy()
    flip = rng.random(n) < 0.5
    out[flip] = out[flip][:, :, MIRROR_JOINTS] * np.array([-1.0, 1.0, 1.0])
    scale = np.clip(rng.normal(1.0, scale_std, (n, 10)), 0.8, 1.2)
    return _rescaled(out, scale[:, None, _GROUPS])


def segment_lengths(joints: np.ndarray) -> np.ndarray:
    """Median length of each segment of :data:`_CHAINS` over a sequence: ``(T, 12, 3)`` → ``(12,)`` metres
    (hip mid-point to each hip and each shoulder, then the upper arms, forearms, thighs and shanks)."""
    hip_mid = 0.5 * (joints[:, J_L_HIP] + joints[:, J_R_HIP])
    out = np.empty(len(_CHAINS))
    for k, (parent, child, _group) in enumerate(_CHAINS):
        p = hip_mid if parent == -1 else joints[:, parent]
        out[k] = np.median(np.linalg.norm(joints[:, child] - p, axis=-1))
    return out


def with_segment_lengths(joints: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """The same motion with other proportions: ``(T, 12, 3)`` joints whose :func:`segment_lengths` are
    ``lengths`` ``(12,)``, each segment's direction kept (rebuilt from the hip mid-point outwards, as in
    :func:`augment_bodies`). The two hips share one scale (the mean of theirs), so that the hip mid-point
    stays where it is. For motion retargeted onto a character whose proportions are not a person's."""
    src = np.asarray(joints, dtype=float)
    scale = np.asarray(lengths, dtype=float) / segment_lengths(src)
    scale[:2] = scale[:2].mean()  # _CHAINS[0], [1]: the hips
    return _rescaled(src, scale)


def _draw_frames(
    rng: np.random.Generator, sequences: list[np.ndarray], fps: list[float], n: int, taps_s: tuple[float, ...]
) -> np.ndarray:
    """``n`` random frames of random sequences (weighted by length) with their taps: ``(n, K, 12, 3)``; taps before
    a sequence's start repeat its first frame."""
    lengths = np.array([len(s) for s in sequences])
    seq = rng.choice(len(sequences), size=n, p=lengths / lengths.sum())
    joints = np.empty((n, len(taps_s), N_JOINTS, 3))
    for i in range(len(sequences)):
        sel = np.flatnonzero(seq == i)
        if not len(sel):
            continue
        t0 = rng.integers(0, lengths[i], len(sel))
        for k, tau in enumerate(taps_s):
            idx = np.maximum(t0 - int(round(tau * fps[i])), 0)
            joints[sel, k] = sequences[i][idx]
    return joints


_ARMS = ((J_L_SHOULDER, _J[L_ELBOW], _J[L_WRIST]), (J_R_SHOULDER, _J[R_ELBOW], _J[R_WRIST]))


def thorax_frames(joints: np.ndarray) -> np.ndarray:
    """``(..., 12, 3)`` joints → ``(..., 3, 3)`` thorax frames (columns: towards the left shoulder; up the trunk,
    from the hip to the shoulder mid-point, made orthogonal to the first; their cross product)."""
    lat = joints[..., J_L_SHOULDER, :] - joints[..., J_R_SHOULDER, :]
    lat = lat / (np.linalg.norm(lat, axis=-1, keepdims=True) + 1e-12)
    sh_mid = 0.5 * (joints[..., J_L_SHOULDER, :] + joints[..., J_R_SHOULDER, :])
    hip_mid = 0.5 * (joints[..., J_L_HIP, :] + joints[..., J_R_HIP, :])
    up = sh_mid - hip_mid
    up = up - np.sum(up * lat, axis=-1, keepdims=True) * lat
    up = up / (np.linalg.norm(up, axis=-1, keepdims=True) + 1e-12)
    return np.stack([lat, up, np.cross(lat, up)], axis=-1)


def recombine_arms(
    joints: np.ndarray, donors: np.ndarray, mask: np.ndarray, sides: tuple[int, ...] = (0, 1)
) -> np.ndarray:
    """New poses from recorded ones: for the samples where ``mask`` ``(N,)`` is set, the arms ``sides`` (0 the
    left, 1 the right; both by default) of ``donors`` ``(N, K, 12, 3)`` (elbows and wrists relative to their
    shoulder, in the donor's thorax frame, :func:`thorax_frames`) on the trunk and legs of ``joints``
    ``(N, K, 12, 3)``, tap by tap.

    Arms move largely independently of the legs and of where the trunk faces, and three subjects' takes hold few of
    their combinations; by default the two arms stay together (their coordination is kept). Returns a new array."""
    out = joints.copy()
    if not mask.any():
        return out
    rec, don = joints[mask], donors[mask]
    r_rec, r_don = thorax_frames(rec), thorax_frames(don)
    to_rec = np.einsum("nkab,nkcb->nkac", r_rec, r_don)  # R_rec · R_donᵀ
    mixed = rec.copy()
    for shoulder, elbow, wrist in (_ARMS[i] for i in sides):
        for j in (elbow, wrist):
            rel = don[:, :, j] - don[:, :, shoulder]
            mixed[:, :, j] = rec[:, :, shoulder] + np.einsum("nkab,nkb->nka", to_rec, rel)
    out[mask] = mixed
    return out


ELBOWS = _ARMS
"""(proximal, hinge, distal) joints of the elbows (left, right): shoulder, elbow, wrist."""
KNEES = ((J_L_HIP, _J[L_KNEE], _J[L_ANKLE]), (J_R_HIP, _J[R_KNEE], _J[R_ANKLE]))
"""(proximal, hinge, distal) joints of the knees (left, right): hip, knee, ankle."""
FLEXION_MAX_DEG = 150.0
"""Largest flexion :func:`flex_hinges` makes (active elbow flexion reaches ~145–150°, the knee's ~140–150°)."""

_MIN_HINGE_DEG = 10.0


def hinge_flexions(joints: np.ndarray, hinges: tuple[tuple[int, int, int], ...] = ELBOWS) -> np.ndarray:
    """``(..., 12, 3)`` joints → ``(..., 2)`` flexions of the two ``hinges`` (left, right), degrees:
    ``θ = ∠(e − s, w − e)`` for (proximal ``s``, hinge ``e``, distal ``w``), 0 for a straight limb. (By the
    arccosine, not :func:`physiopose.engine.angles.vector_angle`'s atan2: the shipped prior's samples were drawn
    with it, and another rounding would not reproduce them.)"""
    out = []
    for prox, hinge, dist in hinges:
        u = joints[..., hinge, :] - joints[..., prox, :]
        f = joints[..., dist, :] - joints[..., hinge, :]
        c = np.sum(u * f, axis=-1) / (np.linalg.norm(u, axis=-1) * np.linalg.norm(f, axis=-1) + 1e-12)
        out.append(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
    return np.stack(out, axis=-1)


def flex_hinges(
    joints: np.ndarray, delta_deg: np.ndarray, hinges: tuple[tuple[int, int, int], ...] = ELBOWS
) -> np.ndarray:
    r"""Other flexions of recorded elbows (or knees, ``hinges=KNEES``): ``(N, K, 12, 3)`` samples (K taps) with each
    hinge's flexion changed by ``delta_deg`` ``(N, 2)`` (left, right; the same on every tap, so the motion stays
    smooth), clipped to ``[0, FLEXION_MAX_DEG]``.

    The distal segment ``f = w − e`` (forearm, shank) turns about the hinge axis ``n = (u × f)/|u × f|``
    (``u = e − s``) by ``δ = θ' − θ``: ``f' = f·cos δ + (n × f)·sin δ`` (Rodrigues; ``n ⟂ f``), so the proximal
    joints stay, the segment keeps its length and the plane of the limb (hence the proximal segment's rotation) is
    kept. A limb that is nearly straight (θ < 10°) on any tap has no defined hinge axis and is left as it was.
    Returns a new array."""
    out = joints.copy()
    theta = hinge_flexions(joints, hinges)  # (N, K, 2)
    for side, (prox, hinge, dist) in enumerate(hinges):
        ok = (theta[:, :, side] >= _MIN_HINGE_DEG).all(axis=1) & (delta_deg[:, side] != 0.0)
        if not ok.any():
            continue
        j = joints[ok]
        u = j[:, :, hinge] - j[:, :, prox]
        f = j[:, :, dist] - j[:, :, hinge]
        n = np.cross(u, f)
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
        t = theta[ok][:, :, side]
        d = np.radians(np.clip(t + delta_deg[ok][:, side, None], 0.0, FLEXION_MAX_DEG) - t)[..., None]
        f_new = f * np.cos(d) + np.cross(n, f) * np.sin(d)
        out[ok, :, dist] = j[:, :, hinge] + f_new
    return out


def synthesize(
    rng: np.random.Generator,
    sequences: list[np.ndarray],
    fps: list[float],
    n: int,
    error_model: ErrorModel,
    taps_s: tuple[float, ...],
    augment: bool = True,
    mix_arms: float = 0.0,
    arm_donors: tuple[list[np.ndarray], list[float]] | None = None,
    scale_std: float = 0.06,
    split_arms: float = 0.0,
    flex_elbows_share: float = 0.0,
    flex_std_deg: float = 30.0,
    flex_knees_share: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """``n`` training samples: features φ ``(n, F)`` (:func:`physiopose.engine.posture_prior.features.prior_features`)
    of a random frame of a random sequence (``(T, 12, 3)`` lab-frame joint centres, +Y up, metres, at ``fps``) seen by a
    random camera with BlazePose-like 2D (with ``augment``, another body: :func:`augment_bodies` with ``scale_std``,
    0 for mirrored bodies of the same proportions; with probability
    ``mix_arms``, the arms of another random frame: :func:`recombine_arms`, drawn from ``arm_donors``' sequences and
    frame rates if given, else from ``sequences``; of those, a share ``split_arms`` with the right arm of a second
    donor, so that the two arms' poses are combined too; with probability ``flex_elbows_share`` per elbow, its
    flexion changed by ``N(0, flex_std_deg²)``: :func:`flex_hinges`; the knees likewise with
    ``flex_knees_share``), and the true limb inclinations ``(n, 13)`` at that frame.

    Taps before a sequence's start repeat its first frame (as the runtime does after a gap)."""
    k_taps = len(taps_s)
    joints = _draw_frames(rng, sequences, fps, n, taps_s)
    if mix_arms > 0.0:
        d_seqs, d_fps = arm_donors if arm_donors is not None else (sequences, fps)
        donors = _draw_frames(rng, d_seqs, d_fps, n, taps_s)
        mask = rng.random(n) < mix_arms
        if split_arms > 0.0:  # (no extra draws without it: the same samples as before for a given seed)
            second = _draw_frames(rng, d_seqs, d_fps, n, taps_s)
            split = rng.random(n) < split_arms
            right = np.where(split[:, None, None, None], second, donors)
            joints = recombine_arms(recombine_arms(joints, donors, mask, (0,)), right, mask, (1,))
        else:
            joints = recombine_arms(joints, donors, mask)
    for share, hinges in ((flex_elbows_share, ELBOWS), (flex_knees_share, KNEES)):
        if share > 0.0:  # (no extra draws without it)
            delta = rng.normal(0.0, flex_std_deg, (n, 2)) * (rng.random((n, 2)) < share)
            joints = flex_hinges(joints, delta, hinges)
    if augment:
        joints = augment_bodies(rng, joints, scale_std)
    root = 0.5 * (joints[:, 0, J_L_HIP] + joints[:, 0, J_R_HIP])
    rot, t = random_cameras(rng, root)
    cam = np.einsum("nij,nkmj->nkmi", rot, joints) + t[:, None, None, :]
    target = limb_inclinations(np.ascontiguousarray(points_from_joints(cam[:, 0])))
    # BlazePose's landmark definitions: offsets in the segment frames
    off = np.asarray(error_model.offsets_m)
    shifted = cam + np.einsum("nkjab,jb->nkja", segment_frames(cam), off)
    ok = shifted[..., 2].min(axis=(1, 2)) > 0.2
    p = focal(shifted)
    s = _two_d_size(p[:, 0])[:, None, None]
    # AR(1) noise over the taps at the error model's frame rate, per joint
    std = np.asarray(error_model.noise_std)[None, :, None]
    rho = np.asarray(error_model.noise_rho)[None, :, None]
    e = rng.normal(size=(n, N_JOINTS, 2)) * std
    noise = np.empty_like(p)
    noise[:, 0] = e
    for k in range(1, k_taps):
        gap = (taps_s[k] - taps_s[k - 1]) * error_model.fps
        r = rho**gap
        e = r * e + np.sqrt(1 - r * r) * std * rng.normal(size=e.shape)
        noise[:, k] = e
    gross = rng.random((n, 1, N_JOINTS, 1)) < error_model.p_gross
    noise = noise + gross * rng.normal(size=(n, 1, N_JOINTS, 2)) * error_model.gross_std
    p = p + noise * s[:, :, None, :]
    feats = prior_features(np.ascontiguousarray(p))
    return feats[ok], target[ok]
