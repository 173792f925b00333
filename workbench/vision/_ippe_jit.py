"""A square marker's two IPPE poses, compiled (numba): OpenCV's ``SOLVEPNP_IPPE_SQUARE``.

:func:`~workbench.vision.aruco.ippe_candidates` runs for every trusted marker of every frame.
``cv2.solvePnPGeneric(..., SOLVEPNP_IPPE_SQUARE)`` and a ``cv2.Rodrigues`` per solution cost
~30-60 us a marker, nearly all of it the calls' fixed cost (argument conversion, the output
lists), not the few hundred flops of the closed-form solution. :func:`ippe_square` is that
whole call as one compiled kernel, for an ideal (undistorted) pinhole camera.

The method is IPPE, infinitesimal plane-based pose estimation (T. Collins and A. Bartoli,
"Infinitesimal Plane-Based Pose Estimation", IJCV 109(3), 2014): the homography of the plane
to the normalized image, its Jacobian at the plane's origin, and from the Jacobian's 2x2
decomposition the two rotations that are exact to first order there (the plane seen from
either side of the line of sight), each with its least-squares translation. What is
reproduced, step by step, is OpenCV's implementation (``modules/3d/src/ippe.cpp``, formerly
``modules/calib3d/src/ippe.cpp``, by T. Collins; ``solvePnPGeneric`` in ``solvepnp.cpp``), with
the same arithmetic in the same order, so the results agree to the last bits:

- ``undistortPoints`` without distortion: ``x = (u - cx) * (1 / fx)``;
- ``PoseSolver::homographyFromSquarePoints`` (the analytic homography of the square of half
  side ``h`` (its side measured between object points 0 and 1) to the normalized corners; it
  throws when ``|det| < 1e-9``), ``solveCanonicalForm`` (the Jacobian at (0, 0)),
  ``computeRotations`` (with ``rotateVec2ZAxis``; throws when ``gamma^2 < 0`` or
  ``gamma < FLT_EPSILON``) and ``computeTranslation`` (the normal equations, solved by their
  adjugate); a throw is caught by ``solvePnPGeneric``, which then returns no solution;
- ``sortPosesByReprojError``: each pose's error by ``evalReprojError`` (``rot2vec``, then
  ``projectPoints`` with an identity camera, the sum of squares in float32), the smaller first;
  ``solvePnPGeneric`` swaps them again when they are equal, so pose "a" stays first unless
  "b"'s float error is strictly smaller;
- the outputs are rotation vectors by ``PoseSolver::rot2vec`` (:func:`rot2vec`: ``acos`` of
  the trace, and in OpenCV 5.1 ``cv2.Rodrigues`` within 1e-5 of the identity or a half turn),
  which the caller turned back into matrices with ``cv2.Rodrigues`` (:func:`cv_rodrigues` is
  its arithmetic, bit for bit; :func:`cv_rodrigues_vector` the other way, with OpenCV's
  Jacobi SVD, :func:`cv_svd3`). The round trip is kept, so the matrices are OpenCV's, also
  where it loses digits: ``w / sin w`` just outside 1e-5 of a half turn (a marker seen nearly
  head-on) moves the rotation by up to ~1e-5 rad, OpenCV's as well as these;
- ``solvePnPGeneric``'s ``reprojectionError``: ``projectPoints`` with the camera matrix of the
  output vectors, RMS over the 8 coordinates [px];
- then :func:`~workbench.vision.aruco.ippe_candidates`'s own rule: the two swapped when the
  second's pixel error is strictly smaller.

Inputs OpenCV rejects with an exception (collinear or coincident corners: the homography's
determinant) give no solution here too; NaN or inf corners pass OpenCV's checks (comparisons
with NaN are false) and give two all-NaN solutions, here as there.

Against the installed OpenCV 5.1.0 (``tests/test_ippe_jit.py``: ~6000 random poses, head-on,
steep, 1-10 cm at 0.1-2 m, three cameras, 0-0.4 px corner noise, and rotations within 1e-12
to 1e-4 of a half turn) the rotations and translations came out identical to the bit, the
pixel errors within 6e-14 px (``norm``'s summation order), in the same order. Measured per
call (21 Dec, 2-core machine at load 2.5-4): 4-7 us against 48-56 us for
``solvePnPGeneric`` + two ``Rodrigues``.
"""

from __future__ import annotations

import math

import numpy as np

from ._jit import njit

_FLT_EPSILON = 1.1920928955078125e-07  # std::numeric_limits<float>::epsilon()
_DBL_EPSILON = 2.220446049250313e-16


@njit
def cv_rodrigues(v0: float, v1: float, v2: float) -> np.ndarray:
    """``cv2.Rodrigues`` of the rotation vector ``(v0, v1, v2)``: the matrix (3, 3), with
    OpenCV's arithmetic (``c I + (1 - c) r r^T + s [r]_x``, identity below DBL_EPSILON)."""
    R = np.zeros((3, 3))
    th = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    if th < _DBL_EPSILON:
        R[0, 0] = R[1, 1] = R[2, 2] = 1.0
        return R
    c = math.cos(th)
    s = math.sin(th)
    c1 = 1.0 - c
    it = 1.0 / th
    x, y, z = v0 * it, v1 * it, v2 * it
    R[0, 0] = c + c1 * (x * x)
    R[0, 1] = c1 * (x * y) - s * z
    R[0, 2] = c1 * (x * z) + s * y
    R[1, 0] = c1 * (x * y) + s * z
    R[1, 1] = c + c1 * (y * y)
    R[1, 2] = c1 * (y * z) - s * x
    R[2, 0] = c1 * (x * z) - s * y
    R[2, 1] = c1 * (y * z) + s * x
    R[2, 2] = c + c1 * (z * z)
    return R


@njit
def _cv_hypot(a: float, b: float) -> float:
    """OpenCV's ``hypot`` of its SVD (``lapack.cpp``): scaled, ``0`` for two zeros."""
    a = abs(a)
    b = abs(b)
    if a > b:
        b /= a
        return a * math.sqrt(1 + b * b)
    if b > 0:
        a /= b
        return b * math.sqrt(1 + a * a)
    return 0.0


@njit
def cv_svd3(A: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``cv2.SVDecomp`` of a 3x3 ``A``: ``(U, W, Vt)``, OpenCV's one-sided Jacobi
    (``JacobiSVDImpl_`` on the rows of ``A^T``, sweeps until no pair rotates, at most 30;
    singular values sorted down) with its arithmetic in its order: bit for bit
    ``cv2.SVDecomp`` on 2000 random near-rotations (``tests/test_ippe_jit.py``). Assumes
    non-zero singular values (OpenCV replaces a zero one's vector by a random one)."""
    At = A.T.copy()
    W = np.zeros(3)
    Vt = np.eye(3)
    for i in range(3):
        sd = 0.0
        for k in range(3):
            sd += At[i, k] * At[i, k]
        W[i] = sd
    eps = _DBL_EPSILON * 10
    for _ in range(30):
        changed = False
        for i in range(2):
            for j in range(i + 1, 3):
                a = W[i]
                b = W[j]
                p = 0.0
                for k in range(3):
                    p += At[i, k] * At[j, k]
                if abs(p) <= eps * math.sqrt(a * b):
                    continue
                p *= 2
                beta = a - b
                gamma = _cv_hypot(p, beta)
                if beta < 0:
                    delta = (gamma - beta) * 0.5
                    sn = math.sqrt(delta / gamma)
                    cs = p / (gamma * sn * 2)
                else:
                    cs = math.sqrt((gamma + beta) / (gamma * 2))
                    sn = p / (gamma * cs * 2)
                a = 0.0
                b = 0.0
                for k in range(3):
                    t0 = cs * At[i, k] + sn * At[j, k]
                    t1 = -sn * At[i, k] + cs * At[j, k]
                    At[i, k] = t0
                    At[j, k] = t1
                    a += t0 * t0
                    b += t1 * t1
                W[i] = a
                W[j] = b
                changed = True
                for k in range(3):
                    t0 = cs * Vt[i, k] + sn * Vt[j, k]
                    t1 = -sn * Vt[i, k] + cs * Vt[j, k]
                    Vt[i, k] = t0
                    Vt[j, k] = t1
        if not changed:
            break
    for i in range(3):
        sd = 0.0
        for k in range(3):
            sd += At[i, k] * At[i, k]
        W[i] = math.sqrt(sd)
    for i in range(2):
        j = i
        for k in range(i + 1, 3):
            if W[j] < W[k]:
                j = k
        if i != j:
            W[i], W[j] = W[j], W[i]
            for k in range(3):
                At[i, k], At[j, k] = At[j, k], At[i, k]
                Vt[i, k], Vt[j, k] = Vt[j, k], Vt[i, k]
    for i in range(3):
        sc = 1 / W[i]
        for k in range(3):
            At[i, k] *= sc
    return At.T.copy(), W, Vt


@njit
def cv_rodrigues_vector(R: np.ndarray) -> tuple[float, float, float]:
    """``cv2.Rodrigues`` of the rotation matrix ``R`` (3, 3): its rotation vector, with
    OpenCV's arithmetic after its orthonormalization ``U Vt`` (:func:`cv_svd3`): the
    antisymmetric part scaled by ``acos / (2 s)``, and within ``s < 1e-5`` of the identity
    zero, of a half turn the axis from the diagonal."""
    U, _, Vt = cv_svd3(R)
    X = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            X[i, j] = U[i, 0] * Vt[0, j] + U[i, 1] * Vt[1, j] + U[i, 2] * Vt[2, j]
    rx = X[2, 1] - X[1, 2]
    ry = X[0, 2] - X[2, 0]
    rz = X[1, 0] - X[0, 1]
    s = math.sqrt((rx * rx + ry * ry + rz * rz) * 0.25)
    c = (X[0, 0] + X[1, 1] + X[2, 2] - 1) * 0.5
    c = 1.0 if c > 1.0 else (-1.0 if c < -1.0 else c)
    theta = math.acos(c)
    if s < 1e-5:
        if c > 0:
            return 0.0, 0.0, 0.0
        t = (X[0, 0] + 1) * 0.5
        rx = math.sqrt(max(t, 0.0))
        t = (X[1, 1] + 1) * 0.5
        ry = math.sqrt(max(t, 0.0)) * (-1.0 if X[0, 1] < 0 else 1.0)
        t = (X[2, 2] + 1) * 0.5
        rz = math.sqrt(max(t, 0.0)) * (-1.0 if X[0, 2] < 0 else 1.0)
        if abs(rx) < abs(ry) and abs(rx) < abs(rz) and (X[1, 2] > 0) != (ry * rz > 0):
            rz = -rz
        theta /= math.sqrt(rx * rx + ry * ry + rz * rz)
        return rx * theta, ry * theta, rz * theta
    vth = 1 / (2 * s)
    vth *= theta
    return rx * vth, ry * vth, rz * vth


@njit
def rot2vec(R: np.ndarray) -> tuple[float, float, float]:
    """The rotation vector of ``R`` (3, 3) as OpenCV 5.1's ``PoseSolver::rot2vec`` gives it:
    ``acos`` of the trace and the antisymmetric part scaled by ``w / (2 sin w)`` (the source
    in ``ippe.cpp``), except where the antisymmetric part's half norm ``s`` is below 1e-5
    (within ~1e-5 rad of the identity or of a half turn, where ``sin w`` loses the digits),
    whose vectors are ``cv2.Rodrigues``' (:func:`cv_rodrigues_vector`). That switch is not in
    the ``ippe.cpp`` read (it has ``acos`` throughout); it is what the installed OpenCV 5.1.0
    returns, bit for bit, on 16 000 solutions near a half turn (``tests/test_ippe_jit.py``
    compares across it)."""
    c0 = R[2, 1] - R[1, 2]
    c1 = R[0, 2] - R[2, 0]
    c2 = R[1, 0] - R[0, 1]
    if math.sqrt((c0 * c0 + c1 * c1 + c2 * c2) * 0.25) < 1e-5:
        return cv_rodrigues_vector(R)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    x = (tr - 1.0) / 2.0
    w = math.acos(x) if abs(x) <= 1.0 else math.nan  # C's acos: NaN outside [-1, 1]
    if w < _FLT_EPSILON:
        return 0.0, 0.0, 0.0
    d = 1.0 / (2.0 * math.sin(w)) * w
    return d * c0, d * c1, d * c2


@njit
def _project(R: np.ndarray, t: np.ndarray, obj: np.ndarray, i: int) -> tuple[float, float]:
    """``projectPoints``'s ideal (x/z, y/z) of object point ``i`` (no distortion)."""
    X, Y, Z = obj[i, 0], obj[i, 1], obj[i, 2]
    x = R[0, 0] * X + R[0, 1] * Y + R[0, 2] * Z + t[0]
    y = R[1, 0] * X + R[1, 1] * Y + R[1, 2] * Z + t[1]
    z = R[2, 0] * X + R[2, 1] * Y + R[2, 2] * Z + t[2]
    z = 1.0 / z if z != 0.0 else 1.0
    return x * z, y * z


@njit
def _float_error_sum(R: np.ndarray, t: np.ndarray, obj: np.ndarray, nrm: np.ndarray) -> float:
    """``evalReprojError``'s float32 sum of squares (its error is ``sqrt(sum / 8)``, which
    orders the poses as the sum does) in normalized coordinates."""
    v0, v1, v2 = rot2vec(R)
    Rr = cv_rodrigues(v0, v1, v2)
    err = np.float32(0.0)
    for i in range(4):
        x, y = _project(Rr, t, obj, i)
        dx = np.float32(x - nrm[i, 0])
        dy = np.float32(y - nrm[i, 1])
        err = np.float32(err + np.float32(np.float32(dx * dx) + np.float32(dy * dy)))
    return float(err)


@njit
def _translation(R: np.ndarray, obj: np.ndarray, nrm: np.ndarray) -> np.ndarray:
    """``PoseSolver::computeTranslation``: the least-squares translation of rotation ``R``
    for the square's (x, y) ``obj`` and the normalized corners ``nrm``."""
    n = 4.0
    ATA00, ATA02, ATA11, ATA12 = n, 0.0, n, 0.0
    ATA20, ATA21, ATA22 = 0.0, 0.0, 0.0
    ATb0, ATb1, ATb2 = 0.0, 0.0, 0.0
    for i in range(4):
        ox, oy = obj[i, 0], obj[i, 1]
        rx = R[0, 0] * ox + R[0, 1] * oy
        ry = R[1, 0] * ox + R[1, 1] * oy
        rz = R[2, 0] * ox + R[2, 1] * oy
        a2 = -nrm[i, 0]
        b2 = -nrm[i, 1]
        ATA02 = ATA02 + a2
        ATA12 = ATA12 + b2
        ATA20 = ATA20 + a2
        ATA21 = ATA21 + b2
        ATA22 = ATA22 + a2 * a2 + b2 * b2
        bx = -a2 * rz - rx
        by = -b2 * rz - ry
        ATb0 = ATb0 + bx
        ATb1 = ATb1 + by
        ATb2 = ATb2 + a2 * bx + b2 * by
    detAInv = 1.0 / (ATA00 * ATA11 * ATA22 - ATA00 * ATA12 * ATA21 - ATA02 * ATA11 * ATA20)
    S00 = ATA11 * ATA22 - ATA12 * ATA21
    S01 = ATA02 * ATA21
    S02 = -ATA02 * ATA11
    S10 = ATA12 * ATA20
    S11 = ATA00 * ATA22 - ATA02 * ATA20
    S12 = -ATA00 * ATA12
    S20 = -ATA11 * ATA20
    S21 = -ATA00 * ATA21
    S22 = ATA00 * ATA11
    t = np.empty(3)
    t[0] = detAInv * (S00 * ATb0 + S01 * ATb1 + S02 * ATb2)
    t[1] = detAInv * (S10 * ATb0 + S11 * ATb1 + S12 * ATb2)
    t[2] = detAInv * (S20 * ATb0 + S21 * ATb1 + S22 * ATb2)
    return t


@njit
def _rotations(
    j00: float, j01: float, j10: float, j11: float, p: float, q: float
) -> tuple[bool, np.ndarray, np.ndarray]:
    """``PoseSolver::computeRotations`` (with ``rotateVec2ZAxis``): the two rotations of the
    homography's Jacobian ``J`` at the image point ``(p, q)``; False where OpenCV throws."""
    # rotateVec2ZAxis((p, q, 1)), then transposed
    nrm = math.sqrt(p * p + q * q + 1.0 * 1.0)
    ax, ay, az = p / nrm, q / nrm, 1.0 / nrm
    Ra = np.zeros((3, 3))
    if abs(1.0 + az) < _FLT_EPSILON:
        Ra[0, 0] = 1.0
        Ra[1, 1] = 1.0
        Ra[2, 2] = -1.0
    else:
        d = 1.0 / (1.0 + az)
        ax2, ay2, axay = ax * ax, ay * ay, ax * ay
        Ra[0, 0] = -ax2 * d + 1.0
        Ra[0, 1] = -axay * d
        Ra[0, 2] = -ax
        Ra[1, 0] = -axay * d
        Ra[1, 1] = -ay2 * d + 1.0
        Ra[1, 2] = -ay
        Ra[2, 0] = ax
        Ra[2, 1] = ay
        Ra[2, 2] = 1.0 - (ax2 + ay2) * d
    rv00, rv01, rv02 = Ra[0, 0], Ra[1, 0], Ra[2, 0]  # Rv = Ra^T
    rv10, rv11, rv12 = Ra[0, 1], Ra[1, 1], Ra[2, 1]
    rv20, rv21, rv22 = Ra[0, 2], Ra[1, 2], Ra[2, 2]

    b00 = rv00 - p * rv20
    b01 = rv01 - p * rv21
    b10 = rv10 - q * rv20
    b11 = rv11 - q * rv21
    dtinv = 1.0 / (b00 * b11 - b01 * b10)
    binv00 = dtinv * b11
    binv01 = -dtinv * b01
    binv10 = -dtinv * b10
    binv11 = dtinv * b00
    a00 = binv00 * j00 + binv01 * j10
    a01 = binv00 * j01 + binv01 * j11
    a10 = binv10 * j00 + binv11 * j10
    a11 = binv10 * j01 + binv11 * j11

    ata00 = a00 * a00 + a01 * a01
    ata01 = a00 * a10 + a01 * a11
    ata11 = a10 * a10 + a11 * a11
    gamma2 = 0.5 * (
        ata00 + ata11 + math.sqrt((ata00 - ata11) * (ata00 - ata11) + 4.0 * ata01 * ata01)
    )
    R1 = np.zeros((3, 3))
    R2 = np.zeros((3, 3))
    if gamma2 < 0.0:
        return False, R1, R2
    gamma = math.sqrt(gamma2)
    if abs(gamma) < _FLT_EPSILON:
        return False, R1, R2

    r00 = a00 / gamma
    r01 = a01 / gamma
    r10 = a10 / gamma
    r11 = a11 / gamma
    r00_2 = r00 * r00
    r01_2 = r01 * r01
    r10_2 = r10 * r10
    r11_2 = r11 * r11
    # sqrt of a negative number is NaN in C (numba's math.sqrt raises): guard it
    s0 = -r00_2 - r10_2 + 1.0
    s1 = -r01_2 - r11_2 + 1.0
    b0 = math.sqrt(s0) if s0 >= 0.0 else math.nan
    b1 = math.sqrt(s1) if s1 >= 0.0 else math.nan
    sp = -r00 * r01 - r10 * r11
    if sp < 0.0:
        b1 = -b1

    c2 = r00 * r11 - r01 * r10
    R1[0, 0] = (r00) * rv00 + (r10) * rv01 + (b0) * rv02
    R1[0, 1] = (r01) * rv00 + (r11) * rv01 + (b1) * rv02
    R1[0, 2] = (b1 * r10 - b0 * r11) * rv00 + (b0 * r01 - b1 * r00) * rv01 + c2 * rv02
    R1[1, 0] = (r00) * rv10 + (r10) * rv11 + (b0) * rv12
    R1[1, 1] = (r01) * rv10 + (r11) * rv11 + (b1) * rv12
    R1[1, 2] = (b1 * r10 - b0 * r11) * rv10 + (b0 * r01 - b1 * r00) * rv11 + c2 * rv12
    R1[2, 0] = (r00) * rv20 + (r10) * rv21 + (b0) * rv22
    R1[2, 1] = (r01) * rv20 + (r11) * rv21 + (b1) * rv22
    R1[2, 2] = (b1 * r10 - b0 * r11) * rv20 + (b0 * r01 - b1 * r00) * rv21 + c2 * rv22

    R2[0, 0] = (r00) * rv00 + (r10) * rv01 + (-b0) * rv02
    R2[0, 1] = (r01) * rv00 + (r11) * rv01 + (-b1) * rv02
    R2[0, 2] = (b0 * r11 - b1 * r10) * rv00 + (b1 * r00 - b0 * r01) * rv01 + c2 * rv02
    R2[1, 0] = (r00) * rv10 + (r10) * rv11 + (-b0) * rv12
    R2[1, 1] = (r01) * rv10 + (r11) * rv11 + (-b1) * rv12
    R2[1, 2] = (b0 * r11 - b1 * r10) * rv10 + (b1 * r00 - b0 * r01) * rv11 + c2 * rv12
    R2[2, 0] = (r00) * rv20 + (r10) * rv21 + (-b0) * rv22
    R2[2, 1] = (r01) * rv20 + (r11) * rv21 + (-b1) * rv22
    R2[2, 2] = (b0 * r11 - b1 * r10) * rv20 + (b1 * r00 - b0 * r01) * rv21 + c2 * rv22
    return True, R1, R2


@njit
def _homography(nrm: np.ndarray, h: float) -> tuple[bool, np.ndarray]:
    """``PoseSolver::homographyFromSquarePoints``: the homography of the square of half side
    ``h`` to the normalized corners ``nrm`` (4, 2); False where OpenCV throws
    (``|det| < 1e-9``: collinear or coincident corners)."""
    p1x, p1y = -nrm[0, 0], -nrm[0, 1]
    p2x, p2y = -nrm[1, 0], -nrm[1, 1]
    p3x, p3y = -nrm[2, 0], -nrm[2, 1]
    p4x, p4y = -nrm[3, 0], -nrm[3, 1]
    H = np.zeros((3, 3))
    det = h * (
        p1x * p2y
        - p2x * p1y
        - p1x * p4y
        + p2x * p3y
        - p3x * p2y
        + p4x * p1y
        + p3x * p4y
        - p4x * p3y
    )
    if abs(det) < 1e-9:
        return False, H
    di = -1.0 / det
    H[0, 0] = di * (
        p1x * p3x * p2y
        - p2x * p3x * p1y
        - p1x * p4x * p2y
        + p2x * p4x * p1y
        - p1x * p3x * p4y
        + p1x * p4x * p3y
        + p2x * p3x * p4y
        - p2x * p4x * p3y
    )
    H[0, 1] = di * (
        p1x * p2x * p3y
        - p1x * p3x * p2y
        - p1x * p2x * p4y
        + p2x * p4x * p1y
        + p1x * p3x * p4y
        - p3x * p4x * p1y
        - p2x * p4x * p3y
        + p3x * p4x * p2y
    )
    H[0, 2] = (
        di
        * h
        * (
            p1x * p2x * p3y
            - p2x * p3x * p1y
            - p1x * p2x * p4y
            + p1x * p4x * p2y
            - p1x * p4x * p3y
            + p3x * p4x * p1y
            + p2x * p3x * p4y
            - p3x * p4x * p2y
        )
    )
    H[1, 0] = di * (
        p1x * p2y * p3y
        - p2x * p1y * p3y
        - p1x * p2y * p4y
        + p2x * p1y * p4y
        - p3x * p1y * p4y
        + p4x * p1y * p3y
        + p3x * p2y * p4y
        - p4x * p2y * p3y
    )
    H[1, 1] = di * (
        p2x * p1y * p3y
        - p3x * p1y * p2y
        - p1x * p2y * p4y
        + p4x * p1y * p2y
        + p1x * p3y * p4y
        - p4x * p1y * p3y
        - p2x * p3y * p4y
        + p3x * p2y * p4y
    )
    H[1, 2] = (
        di
        * h
        * (
            p1x * p2y * p3y
            - p3x * p1y * p2y
            - p2x * p1y * p4y
            + p4x * p1y * p2y
            - p1x * p3y * p4y
            + p3x * p1y * p4y
            + p2x * p3y * p4y
            - p4x * p2y * p3y
        )
    )
    H[2, 0] = -di * (
        p1x * p3y
        - p3x * p1y
        - p1x * p4y
        - p2x * p3y
        + p3x * p2y
        + p4x * p1y
        + p2x * p4y
        - p4x * p2y
    )
    H[2, 1] = di * (
        p1x * p2y
        - p2x * p1y
        - p1x * p3y
        + p3x * p1y
        + p2x * p4y
        - p4x * p2y
        - p3x * p4y
        + p4x * p3y
    )
    H[2, 2] = 1.0
    return True, H


@njit
def ippe_square(
    obj: np.ndarray, px: np.ndarray, K: np.ndarray
) -> tuple[int, np.ndarray, np.ndarray]:
    """``(n, Ts, errors)``: the two IPPE poses of the square ``obj`` (4, 3) (the marker
    corners in ``SOLVEPNP_IPPE_SQUARE``'s order, :func:`workbench.markers.marker_corners_marker`)
    seen at the undistorted pixels ``px`` (4, 2) by the pinhole ``K`` (3, 3):
    ``Ts_camera_marker`` (2, 4, 4) and their RMS reprojection errors (2,) [px], lowest first,
    as ``cv2.solvePnPGeneric(obj, px, K, None, flags=SOLVEPNP_IPPE_SQUARE)`` followed by
    ``cv2.Rodrigues`` and :func:`~workbench.vision.aruco.ippe_candidates`' ordering gives them.
    ``n`` is 2, or 0 where OpenCV finds no solution (``Ts`` and ``errors`` then zeros), or -1
    when ``K`` is not ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` (not reproduced: the caller
    asks OpenCV). The operations are OpenCV's, in its order (the module's docstring lists
    them)."""
    Ts = np.zeros((2, 4, 4))
    errs = np.zeros(2)
    if K[0, 1] != 0.0 or K[1, 0] != 0.0 or K[2, 0] != 0.0 or K[2, 1] != 0.0 or K[2, 2] != 1.0:
        return -1, Ts, errs
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    ifx, ify = 1.0 / fx, 1.0 / fy
    nrm = np.empty((4, 2))
    for i in range(4):
        nrm[i, 0] = (px[i, 0] - cx) * ifx
        nrm[i, 1] = (px[i, 1] - cy) * ify
    dx = obj[1, 0] - obj[0, 0]
    dy = obj[1, 1] - obj[0, 1]
    side = math.sqrt(dx * dx + dy * dy)
    ok, H = _homography(nrm, side / 2.0)
    if not ok:
        return 0, Ts, errs
    j00 = H[0, 0] - H[2, 0] * H[0, 2]
    j01 = H[0, 1] - H[2, 1] * H[0, 2]
    j10 = H[1, 0] - H[2, 0] * H[1, 2]
    j11 = H[1, 1] - H[2, 1] * H[1, 2]
    ok, Ra, Rb = _rotations(j00, j01, j10, j11, H[0, 2], H[1, 2])
    if not ok:
        return 0, Ts, errs
    ta = _translation(Ra, obj, nrm)
    tb = _translation(Rb, obj, nrm)
    # sortPosesByReprojError, then solvePnPGeneric's own comparison: "a" first unless "b"'s
    # float error is strictly smaller
    if _float_error_sum(Rb, tb, obj, nrm) < _float_error_sum(Ra, ta, obj, nrm):
        Ra, Rb = Rb, Ra
        ta, tb = tb, ta
    for k in range(2):
        R = Ra if k == 0 else Rb
        t = ta if k == 0 else tb
        v0, v1, v2 = rot2vec(R)
        Rc = cv_rodrigues(v0, v1, v2)
        ss = 0.0
        for i in range(4):
            x, y = _project(Rc, t, obj, i)
            ex = x * fx + cx - px[i, 0]
            ey = y * fy + cy - px[i, 1]
            ss += ex * ex + ey * ey
        errs[k] = math.sqrt(ss) / math.sqrt(8.0)
        for r in range(3):
            for c in range(3):
                Ts[k, r, c] = Rc[r, c]
            Ts[k, r, 3] = t[r]
        Ts[k, 3, 3] = 1.0
    if errs[1] < errs[0]:  # ippe_candidates' order: lowest pixel error first
        T0 = Ts[0].copy()
        Ts[0] = Ts[1]
        Ts[1] = T0
        e0 = errs[0]
        errs[0] = errs[1]
        errs[1] = e0
    return 2, Ts, errs
