// Lane-generic kinematics: templates on lane traits L (see kinematics.hpp). Deliberately no
// include guard and no namespace: kernels/kinematics.hpp includes it into pilekit::kernels and
// the CPU backend includes it again inside each Highway target namespace, so each target gets
// its own instruction set (GCC takes a template's target attributes from where it is defined).
// Memory is structure-of-arrays: element k of lane i is at ptr[k * stride + i]; the caller
// passes pointers already offset to its first lane.

/// Pose and joint frames of the chain at q (one lane or one vector of lanes).
template <class L>
struct ChainFrames {
  typename L::V R[9], p[3];          // T_base_tool
  typename L::V z[kMaxChainDof][3];  // joint axes in the base frame
  typename L::V o[kMaxChainDof][3];  // joint origins in the base frame
};

/// Forward kinematics with joint frames for the Jacobian. q: dof values at q[j * stride].
template <class L>
PK_HD void chain_frames(const ChainParams& c, const double* q, std::int64_t stride,
                        ChainFrames<L>* f) {
  using V = typename L::V;
  V R[9], p[3];
  for (int k = 0; k < 9; ++k) R[k] = L::set((k % 4) == 0 ? 1.0 : 0.0);
  for (int k = 0; k < 3; ++k) p[k] = L::set(0.0);
  for (int j = 0; j < c.dof; ++j) {
    // T = T * origin_j.
    V nR[9], np[3];
    for (int r = 0; r < 3; ++r) {
      for (int col = 0; col < 3; ++col)
        nR[3 * r + col] = R[3 * r] * L::set(c.origin_r[j][col]) +
                          R[3 * r + 1] * L::set(c.origin_r[j][3 + col]) +
                          R[3 * r + 2] * L::set(c.origin_r[j][6 + col]);
      np[r] = R[3 * r] * L::set(c.origin_p[j][0]) + R[3 * r + 1] * L::set(c.origin_p[j][1]) +
              R[3 * r + 2] * L::set(c.origin_p[j][2]) + p[r];
    }
    // Joint axis and origin in the base frame (before the joint's own motion).
    const double* a = c.axis[j];
    for (int r = 0; r < 3; ++r) {
      f->z[j][r] = c.axis_is_z[j] ? nR[3 * r + 2]
                                  : nR[3 * r] * L::set(a[0]) + nR[3 * r + 1] * L::set(a[1]) +
                                        nR[3 * r + 2] * L::set(a[2]);
      f->o[j][r] = np[r];
    }
    const V qj = L::load(q + j * stride);
    if (c.prismatic[j]) {
      for (int r = 0; r < 3; ++r) np[r] = np[r] + f->z[j][r] * qj;
      for (int k = 0; k < 9; ++k) R[k] = nR[k];
    } else if (c.axis_is_z[j]) {
      V s, co;
      L::sincos(qj, &s, &co);
      for (int r = 0; r < 3; ++r) {
        R[3 * r] = nR[3 * r] * co + nR[3 * r + 1] * s;
        R[3 * r + 1] = nR[3 * r + 1] * co - nR[3 * r] * s;
        R[3 * r + 2] = nR[3 * r + 2];
      }
    } else {
      // Rodrigues: M = c I + s [a]x + (1 - c) a a^T, then R = nR * M.
      V s, co;
      L::sincos(qj, &s, &co);
      const V one_c = L::set(1.0) - co;
      V M[9];
      for (int r = 0; r < 3; ++r)
        for (int col = 0; col < 3; ++col) M[3 * r + col] = one_c * L::set(a[r] * a[col]);
      M[0] = M[0] + co, M[4] = M[4] + co, M[8] = M[8] + co;
      M[1] = M[1] - s * L::set(a[2]), M[2] = M[2] + s * L::set(a[1]);
      M[3] = M[3] + s * L::set(a[2]), M[5] = M[5] - s * L::set(a[0]);
      M[6] = M[6] - s * L::set(a[1]), M[7] = M[7] + s * L::set(a[0]);
      for (int r = 0; r < 3; ++r)
        for (int col = 0; col < 3; ++col)
          R[3 * r + col] =
              nR[3 * r] * M[col] + nR[3 * r + 1] * M[3 + col] + nR[3 * r + 2] * M[6 + col];
    }
    for (int r = 0; r < 3; ++r) p[r] = np[r];
  }
  // T_base_tool = T * tip.
  for (int r = 0; r < 3; ++r) {
    for (int col = 0; col < 3; ++col)
      f->R[3 * r + col] = R[3 * r] * L::set(c.tip_r[col]) +
                          R[3 * r + 1] * L::set(c.tip_r[3 + col]) +
                          R[3 * r + 2] * L::set(c.tip_r[6 + col]);
    f->p[r] = R[3 * r] * L::set(c.tip_p[0]) + R[3 * r + 1] * L::set(c.tip_p[1]) +
              R[3 * r + 2] * L::set(c.tip_p[2]) + p[r];
  }
}

/// Jacobian column j: (v; w) of the tool frame in the base frame.
template <class L>
PK_HD void jacobian_column(const ChainParams& c, const ChainFrames<L>& f, int j,
                           typename L::V* col) {
  if (c.prismatic[j]) {
    for (int r = 0; r < 3; ++r) col[r] = f.z[j][r], col[3 + r] = L::set(0.0);
    return;
  }
  const typename L::V dx = f.p[0] - f.o[j][0], dy = f.p[1] - f.o[j][1], dz = f.p[2] - f.o[j][2];
  col[0] = f.z[j][1] * dz - f.z[j][2] * dy;
  col[1] = f.z[j][2] * dx - f.z[j][0] * dz;
  col[2] = f.z[j][0] * dy - f.z[j][1] * dx;
  for (int r = 0; r < 3; ++r) col[3 + r] = f.z[j][r];
}

/// Batched FK: position (3 rows), rotation (9 rows) and, when jac != nullptr, the Jacobian
/// (6*dof rows, row 6 j + r = J(r, j)); each array has its own row stride.
template <class L>
PK_HD void fk_lanes(const ChainParams& c, const double* q, std::int64_t qs, double* pos,
                    std::int64_t ps, double* rot, std::int64_t rs, double* jac, std::int64_t js) {
  ChainFrames<L> f;
  chain_frames<L>(c, q, qs, &f);
  for (int r = 0; r < 3; ++r) L::store(f.p[r], pos + r * ps);
  for (int k = 0; k < 9; ++k) L::store(f.R[k], rot + k * rs);
  if (!jac) return;
  for (int j = 0; j < c.dof; ++j) {
    typename L::V col[6];
    jacobian_column<L>(c, f, j, col);
    for (int r = 0; r < 6; ++r) L::store(col[r], jac + (6 * j + r) * js);
  }
}

/// In-place Cholesky of a 6x6 SPD matrix (lower triangle used) and solve A x = b for `nrhs`
/// right-hand sides b[k][0..5] (overwritten with x). Returns log-free det = prod L_ii^2 via *det.
template <class L>
PK_HD void cholesky6_solve(typename L::V A[6][6], typename L::V b[][6], int nrhs,
                           typename L::V* det) {
  using V = typename L::V;
  V d = L::set(1.0);
  for (int i = 0; i < 6; ++i) {
    for (int k = 0; k < i; ++k) A[i][i] = A[i][i] - A[i][k] * A[i][k];
    // A pivot <= 0 (a rank-deficient matrix: J J^T of a chain of fewer than 6 joints, or at a
    // singularity) makes the determinant 0 for good. (Multiplying in the raw pivot, a negative
    // round-off times the next pivot, itself huge and negative after the clamp below, gave a
    // huge positive det, and so no damping; found by a review.)
    d = d * L::max(A[i][i], L::set(0.0));
    const V lii = L::sqrt(L::max(A[i][i], L::set(1e-300)));
    const V inv = L::set(1.0) / lii;
    A[i][i] = lii;
    for (int r = i + 1; r < 6; ++r) {
      V s = A[r][i];
      for (int k = 0; k < i; ++k) s = s - A[r][k] * A[i][k];
      A[r][i] = s * inv;
    }
  }
  if (det) *det = d;
  for (int n = 0; n < nrhs; ++n) {
    for (int i = 0; i < 6; ++i) {  // L y = b
      V s = b[n][i];
      for (int k = 0; k < i; ++k) s = s - A[i][k] * b[n][k];
      b[n][i] = s / A[i][i];
    }
    for (int i = 5; i >= 0; --i) {  // L^T x = y
      V s = b[n][i];
      for (int k = i + 1; k < 6; ++k) s = s - A[k][i] * b[n][k];
      b[n][i] = s / A[i][i];
    }
  }
}

/// Position error norm and rotation error of a lane, and the clipped 6-D error to correct
/// (translation in the base frame; rotation in the tool frame, its z part zeroed when the
/// tool's rotation about z is free).
template <class L>
PK_HD void pose_error(const IkStepParams& o, const ChainFrames<L>& f, const typename L::V* Rt,
                      const typename L::V* pt, typename L::V* err_pos, typename L::V* err_rot,
                      typename L::V e[6]) {
  using V = typename L::V;
  V ep[3];
  for (int r = 0; r < 3; ++r) ep[r] = pt[r] - f.p[r];
  const V np = L::sqrt(ep[0] * ep[0] + ep[1] * ep[1] + ep[2] * ep[2]);
  // Rotation error in the tool frame: Re = R^T Rt, angle-axis from its skew part.
  V Re[9];
  for (int r = 0; r < 3; ++r)
    for (int col = 0; col < 3; ++col)
      Re[3 * r + col] = f.R[r] * Rt[col] + f.R[3 + r] * Rt[3 + col] + f.R[6 + r] * Rt[6 + col];
  V w[3], s, c;
  if (o.free_tool_z) {
    // Only the tool z axis must align: rotate z = (0,0,1) onto z_t = Re[:,2] about z x z_t.
    w[0] = L::set(0.0) - Re[5];
    w[1] = Re[2];
    w[2] = L::set(0.0);
    s = L::sqrt(w[0] * w[0] + w[1] * w[1]);
    c = Re[8];
  } else {
    w[0] = (Re[7] - Re[5]) * L::set(0.5);
    w[1] = (Re[2] - Re[6]) * L::set(0.5);
    w[2] = (Re[3] - Re[1]) * L::set(0.5);
    s = L::sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2]);
    c = (Re[0] + Re[4] + Re[8] - L::set(1.0)) * L::set(0.5);
  }
  // angle = atan2(s, c) for s >= 0 without an atan2: atan(s/c) when c >= s, else pi/2 - atan(c/s).
  const typename L::M c_ge_s = L::le(s, c);
  const V small = L::set(1e-300);
  const V angle = L::select(c_ge_s, L::atan(s / L::max(c, small)),
                            L::set(1.5707963267948966) - L::atan(c / L::max(s, small)));
  const V scale = L::select(L::lt(s, L::set(1e-12)), L::set(1.0), angle / L::max(s, small));
  *err_pos = np;
  *err_rot = angle;
  // Beyond pi/2 (c < 0) the skew part w = sin(angle) u loses the axis u as the angle nears pi
  // (at pi it is rounding noise, and IK never turned: a review found it), so the axis comes from
  // the symmetric part there: Sym(Re) = c I + (1 - c) u u^T, its column of the largest diagonal
  // is (1 - c) u_i u, the sign of u is that of w (either is right at pi) (ours).
  V u[3];
  if (o.free_tool_z) {
    // z_t = -z: any axis perpendicular to z turns it; (x + y) / sqrt 2 is taken, so that a
    // chain that can turn the tool about only one of x and y still starts (a review found x
    // alone left a chain turning about y stuck)
    const typename L::M tiny = L::lt(s, L::set(1e-12));
    const V inv = L::set(1.0) / L::max(s, small);
    u[0] = L::select(tiny, L::set(0.7071067811865476), w[0] * inv);
    u[1] = L::select(tiny, L::set(0.7071067811865476), w[1] * inv);
    u[2] = L::set(0.0);
  } else {
    const V d0 = Re[0] - c, d1 = Re[4] - c, d2 = Re[8] - c;
    const V s01 = (Re[1] + Re[3]) * L::set(0.5), s02 = (Re[2] + Re[6]) * L::set(0.5),
            s12 = (Re[5] + Re[7]) * L::set(0.5);
    const typename L::M m0 = L::land(L::le(d1, d0), L::le(d2, d0)), m1 = L::le(d2, d1);
    V col[3];
    col[0] = L::select(m0, d0, L::select(m1, s01, s02));
    col[1] = L::select(m0, s01, L::select(m1, d1, s12));
    col[2] = L::select(m0, s02, L::select(m1, s12, d2));
    const V n = L::sqrt(col[0] * col[0] + col[1] * col[1] + col[2] * col[2]);
    const V dot = col[0] * w[0] + col[1] * w[1] + col[2] * w[2];
    const V inv = L::select(L::lt(dot, L::set(0.0)), L::set(-1.0), L::set(1.0)) / L::max(n, small);
    for (int r = 0; r < 3; ++r) u[r] = col[r] * inv;
  }
  const typename L::M back = L::lt(c, L::set(0.0));
  const V turn = L::min(angle, L::set(o.max_rotation_step));
  // Clip the steps.
  const V kp = L::min(L::set(1.0), L::set(o.max_position_step) / L::max(np, small));
  const V kr = L::min(scale, L::set(o.max_rotation_step) / L::max(s, small));
  for (int r = 0; r < 3; ++r) e[r] = ep[r] * kp, e[3 + r] = L::select(back, u[r] * turn, w[r] * kr);
}

/// One iteration of the authors' weighted SR-inverse IK for a lane: evaluates the error at q
/// (written to err[0] = position [m], err[1] = rotation [rad]); when it is not yet within the
/// tolerances, q += W J^T (J W J^T + k I)^-1 e - gain (I - J# J) g, clamped to the limits
/// (wrapped by whole turns for ChainParams::wrap joints).
/// target: 12 x stride (row-major R, then p). prev_off: |q - centre of the shrunk limits| of the
/// previous iteration (0 before the first).
/// may_update: 1 where q may take the step, 0 where only the error is wanted (last evaluation).
template <class L>
PK_HD void ik_step_lanes(const ChainParams& c, const IkStepParams& o, const double* target,
                         double* q, double* prev_off, double* err, const double* may_update,
                         std::int64_t stride) {
  using V = typename L::V;
  using M = typename L::M;
  ChainFrames<L> f;
  chain_frames<L>(c, q, stride, &f);
  V Rt[9], pt[3];
  for (int k = 0; k < 9; ++k) Rt[k] = L::load(target + k * stride);
  for (int k = 0; k < 3; ++k) pt[k] = L::load(target + (9 + k) * stride);
  V ep, er, e[6];
  pose_error<L>(o, f, Rt, pt, &ep, &er, e);
  L::store(ep, err);
  L::store(er, err + stride);
  const M done =
      L::land(L::lt(ep, L::set(o.position_tolerance)), L::lt(er, L::set(o.rotation_tolerance)));
  // q stays where the error was measured when it converged or may not move (out of iterations).
  const M keep = L::lor(done, L::lt(L::load(may_update), L::set(0.5)));

  // Jacobian with angular rows in the tool frame (the error's frame).
  V J[6][kMaxChainDof];
  for (int j = 0; j < c.dof; ++j) {
    V col[6];
    jacobian_column<L>(c, f, j, col);
    for (int r = 0; r < 3; ++r) J[r][j] = col[r];
    for (int r = 0; r < 3; ++r)
      J[3 + r][j] = f.R[r] * col[3] + f.R[3 + r] * col[4] + f.R[6 + r] * col[5];
    if (o.free_tool_z) J[5][j] = L::set(0.0);
  }
  // Joint-limit weights (Chan and Dubey): H = sum (u-l)^2 / (4 (u-q)(q-l)); a joint moving
  // towards a limit (|dH/dq| growing) gets weight 1 / (1 + |dH/dq|), otherwise 1. Within the
  // (shrunk) limits |dH/dq| grows exactly when |q - centre| does, and that is what we compare:
  // beyond them (q may lie between the shrunk and the real limits) |dH/dq| of the clamped
  // distances grew as the joint came back, so it was frozen there (ours). Both the
  // weights and the null-space motion fade out as the pose converges (full strength beyond
  // 1 cm / 0.1 rad): they serve the path from the seed, and near the solution they would stall
  // the last iterations against a limit or keep them from converging quadratically (ours).
  const V fade = L::min(L::set(1.0), ep * L::set(100.0) + er * L::set(10.0));
  V qv[kMaxChainDof], wgt[kMaxChainDof], g[kMaxChainDof];
  for (int j = 0; j < c.dof; ++j) {
    qv[j] = L::load(q + j * stride);
    const double range = c.upper[j] - c.lower[j];
    const V du = L::max(L::set(c.upper[j]) - qv[j], L::set(1e-9 * range));
    const V dl = L::max(qv[j] - L::set(c.lower[j]), L::set(1e-9 * range));
    const V dh = L::set(range * range) * (qv[j] + qv[j] - L::set(c.upper[j] + c.lower[j])) /
                 (L::set(4.0) * du * du * dl * dl);
    const V adh = L::abs(dh);
    const V off = L::abs(qv[j] - L::set(0.5 * (c.upper[j] + c.lower[j])));
    const V prev = L::load(prev_off + j * stride);
    const V w_limit = L::set(1.0) - fade * (L::set(1.0) - L::set(1.0) / (L::set(1.0) + adh));
    wgt[j] = L::select(L::lt(prev, off), w_limit, L::set(1.0));
    L::store(off, prev_off + j * stride);
    g[j] = dh / (L::set(1.0) + adh);  // bounded gradient for the null-space term (ours)
    if (c.wrap[j]) wgt[j] = L::set(1.0), g[j] = L::set(0.0);  // no limits on a wrapping joint
  }
  // A = J W J^T (+ k I); manipulability from J J^T.
  V A[6][6], A0[6][6];
  for (int r = 0; r < 6; ++r)
    for (int k = 0; k <= r; ++k) {
      V s = L::set(0.0), s0 = L::set(0.0);
      for (int j = 0; j < c.dof; ++j) {
        const V jj = J[r][j] * J[k][j];
        s = s + jj * wgt[j];
        s0 = s0 + jj;
      }
      A[r][k] = s, A0[r][k] = s0;
    }
  if (o.free_tool_z) A[5][5] = L::set(1.0), A0[5][5] = L::set(1.0);  // the free row solves to 0
  V det0;
  V none[1][6];
  cholesky6_solve<L>(A0, none, 0, &det0);
  const V m = L::sqrt(L::max(det0, L::set(0.0)));
  const V t = L::set(1.0) - m / L::set(o.manipulability_limit);
  const V k = L::select(L::lt(m, L::set(o.manipulability_limit)), L::set(o.damping_gain) * t * t,
                        L::set(0.0));
  for (int r = 0; r < 6; ++r) A[r][r] = A[r][r] + k + L::set(1e-12);
  // Two right-hand sides: the error, and J g for the null-space projection.
  V rhs[2][6];
  for (int r = 0; r < 6; ++r) {
    rhs[0][r] = e[r];
    V s = L::set(0.0);
    for (int j = 0; j < c.dof; ++j) s = s + J[r][j] * g[j];
    rhs[1][r] = s;
  }
  if (o.free_tool_z) rhs[0][5] = L::set(0.0), rhs[1][5] = L::set(0.0);
  cholesky6_solve<L>(A, rhs, 2, nullptr);
  const V ns_gain = L::set(o.null_space_gain) * fade;
  for (int j = 0; j < c.dof; ++j) {
    V a = L::set(0.0), b = L::set(0.0);
    for (int r = 0; r < 6; ++r) a = a + J[r][j] * rhs[0][r], b = b + J[r][j] * rhs[1][r];
    const V dq = wgt[j] * a - ns_gain * (g[j] - wgt[j] * b);
    V qn;
    if (c.wrap[j]) {
      // Whole turns back only when the iterate leaves the range (a range wider than a turn keeps
      // the iterate where it is), then clamped against the rounding of the shift.
      const double turn = 6.283185307179586;
      const V x = qv[j] + dq;
      const V above = L::max(L::set(0.0), x - L::set(c.q_max[j]));
      const V below = L::max(L::set(0.0), L::set(c.q_min[j]) - x);
      const V up = L::set(0.0) - L::floor(L::set(0.0) - above * L::set(1.0 / turn));  // ceil
      const V down = L::set(0.0) - L::floor(L::set(0.0) - below * L::set(1.0 / turn));
      qn = x + (down - up) * L::set(turn);
      qn = L::min(L::max(qn, L::set(c.q_min[j])), L::set(c.q_max[j]));
    } else {
      qn = L::min(L::max(qv[j] + dq, L::set(c.q_min[j])), L::set(c.q_max[j]));
    }
    L::store(L::select(keep, qv[j], qn), q + j * stride);
  }
}
