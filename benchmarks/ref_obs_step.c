/* Hand-written reference of the milli-roller observer step (issue #14), C99.

   Written from docs/model.md / the model's equations, not from the generated code: the
   same f (eqs. (1)-(12) with the synchronous rolling and step-out of docs/model.md), h
   (eq. (16), 16 sensors x 3 axes), the diagonal-jt gain
   L = diag(Lambda) J_h(x_bar)^T Sigma^-1 applied as Lambda o (J_h^T (W e)), the same
   guards and status bits as milliroller_obs_step (docs/codegen.md). Closed-form dipole
   field and gradient, one reciprocal of |r| per dipole; the balances solved in closed
   form as the model states them (v affine in the free spin c, the B_hat row fixes c).

   ref_obs_step(x_hat[2], x_bar[2], u[7], y[48], valid[48], theta[18], dt,
                lam[2], w[48], x_next[2], y_hat[48]) -> status
   theta in the model's order: R m_r m_a R_a M_a eta delta mu_f rho_r rho_f g eps_so z_r z_s
   pitch_x pitch_y eps_v mu0.  REAL is double unless -DREAL=float. */
#include <math.h>

#ifndef REAL
#define REAL double
#endif
#ifdef REF_FLOAT
#define SQRT sqrtf
#define LOG logf
#else
#define SQRT sqrt
#define LOG log
#endif
typedef REAL real;

#define NS 16
#define NY 48
#define BIG ((real)1e30)
#define PI_ ((real)3.14159265358979323846)

static int fin(real v) { return v <= BIG && v >= -BIG; }

/* field B at r of a dipole m */
static void field(const real* r, const real* m, real k, real* B) {
  real q = r[0] * r[0] + r[1] * r[1] + r[2] * r[2];
  real ri = (real)1 / SQRT(q), ri2 = ri * ri, ri3 = ri2 * ri;
  real s = r[0] * m[0] + r[1] * m[1] + r[2] * m[2];
  int i;
  for (i = 0; i < 3; ++i) B[i] = k * ri3 * (3 * ri2 * s * r[i] - m[i]);
}

/* actuator field B at r (dipole m) and its gradient G = dB/dr (symmetric 3x3) */
static void field_grad(const real* r, const real* m, real k, real* B, real G[3][3]) {
  real q = r[0] * r[0] + r[1] * r[1] + r[2] * r[2];
  real ri = (real)1 / SQRT(q), ri2 = ri * ri, ri3 = ri2 * ri, ri5 = ri3 * ri2;
  real s = r[0] * m[0] + r[1] * m[1] + r[2] * m[2];
  int i, j;
  for (i = 0; i < 3; ++i) B[i] = k * ri3 * (3 * ri2 * s * r[i] - m[i]);
  for (i = 0; i < 3; ++i)
    for (j = 0; j < 3; ++j)
      G[i][j] = 3 * k * ri5 * (m[j] * r[i] + m[i] * r[j] + (i == j ? s : 0)
                               - 5 * ri2 * s * r[i] * r[j]);
}

/* the balances (2), (7) for omega = spin omega_B + c B_hat (docs/model.md, "Rolling that
   obeys its field"): in-plane velocity v and the magnetic torque T_m they require */
static void rolling(real spin, const real* F, const real* Tc, const real* wB, const real* bh,
                    real cf, real ct, real f_t, real f_r, real T_t, real T_r, real R, real* v,
                    real* Tm) {
  real v0[2], vc[2], c, om[3], k0 = cf * f_r * R * spin, den = cf * f_t;
  v0[0] = -(F[0] + k0 * wB[1]) / den;                   /* planar(omega x N), N = z */
  v0[1] = -(F[1] - k0 * wB[0]) / den;
  vc[0] = -(f_r * R / f_t) * bh[1];
  vc[1] = (f_r * R / f_t) * bh[0];
  c = -(Tc[0] * bh[0] + Tc[1] * bh[1] + ct * T_t * (v0[0] * bh[1] - v0[1] * bh[0]))
      / (ct * (T_t * (vc[0] * bh[1] - vc[1] * bh[0]) + T_r * R));
  v[0] = v0[0] + c * vc[0];
  v[1] = v0[1] + c * vc[1];
  om[0] = spin * wB[0] + c * bh[0];
  om[1] = spin * wB[1] + c * bh[1];
  om[2] = spin * wB[2] + c * bh[2];
  Tm[0] = -Tc[0] + ct * T_t * v[1] - ct * T_r * R * om[0];    /* N x v = (-v_y, v_x, 0) */
  Tm[1] = -Tc[1] - ct * T_t * v[0] - ct * T_r * R * om[1];
  Tm[2] = -ct * T_r * R * om[2];
}

int ref_obs_step(const real* xh, const real* xb, const real* u, const real* y,
                 const real* valid, const real* th, real dt, const real* lam, const real* w,
                 real* x_next, real* y_hat) {
  const real R = th[0], m_r = th[1], eta = th[5], delta = th[6], mu_f = th[7];
  const real rho_r = th[8], rho_f = th[9], g = th[10], eps_so = th[11], z_r = th[12];
  const real z_s = th[13], px = th[14], py = th[15], eps_v = th[16], mu0 = th[17];
  const real kd = mu0 / (4 * PI_);
  const real lo = (real)-0.05, hi = (real)0.05;
  real x0[2], p[3], B[3], GA[3][3], m[3], bh[3], Bn, F[2], rhs[2], x1[2], x2[2];
  real e[NY], yh[NY];
  int i, j, s, status = 0, nvalid = 0, x_ok, dt_ok, step_ok, clamped;
  real dt0;

  /* guards on the inputs */
  x_ok = fin(xh[0]) && fin(xh[1]);
  for (i = 0; i < 2; ++i)
    x0[i] = x_ok ? (xh[i] < lo ? lo : (xh[i] > hi ? hi : xh[i])) : 0;
  dt_ok = dt > 0 && dt <= (real)0.1;
  dt0 = dt_ok ? dt : 0;

  /* f(x0): field at the roller, force, torque, drag solve */
  p[0] = x0[0]; p[1] = x0[1]; p[2] = z_r;
  field_grad(p, u, kd, B, GA);
  Bn = SQRT(B[0] * B[0] + B[1] * B[1] + B[2] * B[2]);
  for (i = 0; i < 3; ++i) { bh[i] = B[i] / Bn; m[i] = m_r * bh[i]; }
  for (i = 0; i < 2; ++i) F[i] = GA[i][0] * m[0] + GA[i][1] * m[1] + GA[i][2] * m[2];
  {
    real ln = LOG(delta / R);
    real f_t = (real)(8.0 / 15) * ln - (real)0.9588, f_r = (real)(-2.0 / 15) * ln - (real)0.2526;
    real T_t = (real)-0.1 * ln - (real)0.189, T_r = (real)0.4 * ln - (real)0.3817;
    real pn = SQRT(p[0] * p[0] + p[1] * p[1] + p[2] * p[2]), P[3], PO, wv[3], wn, om[3];
    real sx, sy, vn, W, Fc[2], Tc[2], cf, ct, Om[3], md[3], Bd[3], bb2, wB[3];
    real Ts[3], v[2], a, b, dpos, slip;
    for (i = 0; i < 3; ++i) P[i] = p[i] / pn;
    PO = P[0] * u[3] + P[1] * u[4] + P[2] * u[5];
    for (i = 0; i < 3; ++i) wv[i] = (3 * P[i] * PO - 2 * u[3 + i]) / 2;   /* (H - I)/2 Omega */
    wn = SQRT(wv[0] * wv[0] + wv[1] * wv[1] + wv[2] * wv[2]);
    for (i = 0; i < 3; ++i) om[i] = wv[i] / wn;
    W = (rho_r - rho_f) * ((real)4 / 3 * PI_ * R * R * R) * g;
    sx = om[1]; sy = -om[0];                                         /* omega_hat x N */
    vn = SQRT(sx * sx + sy * sy + eps_v * eps_v);
    Fc[0] = -mu_f * W * sx / vn; Fc[1] = -mu_f * W * sy / vn;
    Tc[0] = R * Fc[1]; Tc[1] = -R * Fc[0];                           /* (-R N) x F_c */
    F[0] += Fc[0]; F[1] += Fc[1];
    cf = 6 * PI_ * eta * R; ct = 8 * PI_ * eta * R * R;
    /* rotation rate of the field direction: omega_B = B x B' / |B|^2, B' = B(p, Omega x m_a) */
    for (i = 0; i < 3; ++i) Om[i] = u[6] * u[3 + i];
    md[0] = Om[1] * u[2] - Om[2] * u[1];
    md[1] = Om[2] * u[0] - Om[0] * u[2];
    md[2] = Om[0] * u[1] - Om[1] * u[0];
    field(p, md, kd, Bd);
    bb2 = B[0] * B[0] + B[1] * B[1] + B[2] * B[2];
    wB[0] = (B[1] * Bd[2] - B[2] * Bd[1]) / bb2;
    wB[1] = (B[2] * Bd[0] - B[0] * Bd[2]) / bb2;
    wB[2] = (B[0] * Bd[1] - B[1] * Bd[0]) / bb2;
    /* synchronous rolling at slip 1 (its torque), the slip factor, then at the slip */
    rolling(1, F, Tc, wB, bh, cf, ct, f_t, f_r, T_t, T_r, R, v, Ts);
    a = Ts[0] * Ts[0] + Ts[1] * Ts[1] + Ts[2] * Ts[2];
    a += ((real)1e-6 * m_r * Bn) * ((real)1e-6 * m_r * Bn);
    b = (m_r * Bn) * (m_r * Bn);
    dpos = eps_so * eps_so * a / (2 * (SQRT((a - b) * (a - b) + eps_so * eps_so * a * a) + b - a));
    slip = 1 - SQRT(dpos);
    rolling(slip, F, Tc, wB, bh, cf, ct, f_t, f_r, T_t, T_r, R, v, Ts);
    rhs[0] = v[0];
    rhs[1] = v[1];
  }

  /* h(x0) and the masked residual */
  for (s = 0; s < NS; ++s) {
    real r[3], q, ri, ri2, ri3, sm;
    r[0] = x0[0] - ((s % 4) - (real)1.5) * px;
    r[1] = x0[1] - ((s / 4) - (real)1.5) * py;
    r[2] = z_r - z_s;
    q = r[0] * r[0] + r[1] * r[1] + r[2] * r[2];
    ri = (real)1 / SQRT(q); ri2 = ri * ri; ri3 = ri2 * ri;
    sm = r[0] * m[0] + r[1] * m[1] + r[2] * m[2];
    for (i = 0; i < 3; ++i) yh[3 * s + i] = kd * ri3 * (3 * ri2 * sm * r[i] - m[i]);
  }
  for (j = 0; j < NY; ++j) {
    int ok = valid[j] > (real)0.5 && fin(y[j]);
    nvalid += ok;
    e[j] = ok ? (y[j] - yh[j]) * w[j] : 0;          /* W e */
    y_hat[j] = fin(yh[j]) ? yh[j] : 0;
  }

  /* gain at x_bar: Lambda o (J_h^T (W e)), J_h through r = p - p_s and m(p) */
  {
    real pb[3], Bb[3], Gb[3][3], mb[3], bb[3], Bbn, gsum[3] = {0, 0, 0}, jt[2] = {0, 0};
    real t[3], tt;
    pb[0] = xb[0]; pb[1] = xb[1]; pb[2] = z_r;
    field_grad(pb, u, kd, Bb, Gb);
    Bbn = SQRT(Bb[0] * Bb[0] + Bb[1] * Bb[1] + Bb[2] * Bb[2]);
    for (i = 0; i < 3; ++i) { bb[i] = Bb[i] / Bbn; mb[i] = m_r * bb[i]; }
    for (s = 0; s < NS; ++s) {
      real r[3], q, ri, ri2, ri3, ri5, sm, rv, mv;
      const real* v = &e[3 * s];
      r[0] = xb[0] - ((s % 4) - (real)1.5) * px;
      r[1] = xb[1] - ((s / 4) - (real)1.5) * py;
      r[2] = z_r - z_s;
      q = r[0] * r[0] + r[1] * r[1] + r[2] * r[2];
      ri = (real)1 / SQRT(q); ri2 = ri * ri; ri3 = ri2 * ri; ri5 = ri3 * ri2;
      sm = r[0] * mb[0] + r[1] * mb[1] + r[2] * mb[2];
      rv = r[0] * v[0] + r[1] * v[1] + r[2] * v[2];
      mv = mb[0] * v[0] + mb[1] * v[1] + mb[2] * v[2];
      for (j = 0; j < 2; ++j)                           /* (dB_s/dr m fixed)^T v */
        jt[j] += 3 * kd * ri5 * (mb[j] * rv + sm * v[j] + mv * r[j] - 5 * ri2 * sm * rv * r[j]);
      for (i = 0; i < 3; ++i)                           /* D(r)^T v, D symmetric */
        gsum[i] += kd * ri3 * (3 * ri2 * rv * r[i] - v[i]);
    }
    /* (dm/dp)^T g = Gb (I - bb bb^T) g m_r / |B| */
    tt = bb[0] * gsum[0] + bb[1] * gsum[1] + bb[2] * gsum[2];
    for (i = 0; i < 3; ++i) t[i] = (gsum[i] - bb[i] * tt) * (m_r / Bbn);
    for (j = 0; j < 2; ++j) jt[j] += Gb[j][0] * t[0] + Gb[j][1] * t[1] + Gb[j][2] * t[2];
    for (j = 0; j < 2; ++j) rhs[j] += lam[j] * jt[j];
  }

  /* Euler step, guards, clamp, status */
  for (i = 0; i < 2; ++i) x1[i] = x0[i] + dt0 * rhs[i];
  step_ok = fin(x1[0]) && fin(x1[1]);
  clamped = 0;
  for (i = 0; i < 2; ++i) {
    x2[i] = step_ok ? x1[i] : x0[i];
    clamped |= x2[i] < lo || x2[i] > hi;
    x_next[i] = x2[i] < lo ? lo : (x2[i] > hi ? hi : x2[i]);
  }
  status = (!step_ok) * 1 + clamped * 2 + (nvalid < NY) * 4 + (nvalid == 0) * 8
           + (!x_ok) * 16 + (!dt_ok) * 32;
  return status;
}
