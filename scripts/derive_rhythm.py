"""Derive the scapulohumeral-rhythm polynomials of physiopose.engine.scapulohumeral from a clavicle kinematic model.

Model (all lengths as fractions of the summed fixed bone length S, see physiopose.engine.skeleton.INITIAL_RATIOS):
* The glenohumeral centre (BlazePose's shoulder landmark) moves with the distal clavicle, which rotates about the
  sternoclavicular joint. Clavicle length 0.048·S (= 0.085·stature, Winter 2009, with S = 1.775·stature).
* At rest (arms hanging, humerothoracic elevation beta = 5°) the clavicle is elevated 5° and retracted 20°.
* With arm elevation the clavicle elevates by 0.10° and retracts by 0.16° per degree of humerothoracic
  elevation above 20° (clavicle elevation ≈ +10° and retraction ≈ +16° between 20° and 120° of elevation in
  Ludewig et al. 2009, J Bone Joint Surg Am 91:378-389, scapular-plane elevation).
* Rest geometry from the paper's initial ratios: shoulder width 0.1260, pelvis 0.0728, spine 0.1859.
Prints the cubic coefficients (highest power first, beta in radians) of the three relative factors.
"""

import numpy as np

LC = 0.048
EPS0, RHO0 = np.radians(5.0), np.radians(20.0)
BETA_REST = np.radians(5.0)
HALF_SW, HALF_PELVIS, SPINE = 0.1260 / 2, 0.0728 / 2, 0.1859


def clavicle(beta):
    ramp = np.maximum(np.degrees(beta) - 20.0, 0.0)
    eps = EPS0 + np.radians(0.10 * ramp)
    rho = RHO0 + np.radians(0.16 * ramp)
    lateral = LC * np.cos(eps) * np.cos(rho)
    posterior = LC * np.cos(eps) * np.sin(rho)
    up = LC * np.sin(eps)
    return lateral, posterior, up


lat0, post0, up0 = clavicle(BETA_REST)
c_sc = HALF_SW - lat0


def factors(beta):
    lat, post, up = clavicle(beta)
    half = c_sc + lat
    dz, dp = up - up0, post - post0
    sw = half / HALF_SW
    lt0 = np.hypot(HALF_SW - HALF_PELVIS, SPINE)
    lt = np.sqrt((half - HALF_PELVIS) ** 2 + (SPINE + dz) ** 2 + dp**2) / lt0
    sp = np.hypot(SPINE + dz, dp) / SPINE
    return sw, sp, lt


beta = np.radians(np.linspace(0, 180, 181))
sw, sp, lt = factors(beta)
for name, y in (("shoulder_width", sw), ("spine", sp), ("lateral_trunk", lt)):
    c = np.polyfit(beta, y, 3)
    fit = np.polyval(c, beta)
    print(
        f'"{name}": ({", ".join(f"{v:+.6f}" for v in c)}),  # max fit error {np.abs(fit - y).max():.4f}, '
        f"factor at 90° {np.polyval(c, np.pi / 2):.4f}, at 180° {np.polyval(c, np.pi):.4f}"
    )
