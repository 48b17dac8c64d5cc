/* Hand-written reference of the milli-roller observer step of the committed gain (issue #26),
   C99.

   Written from docs/model.md / models/milliroller (the model's equations), not from the
   generated code: the same f (eqs. (1)-(12): synchronous rolling with step-out, the
   regularised Coulomb friction (6) solved by the model's 6 monotone Newton steps), h
   (eq. (16), 16 sensors x 3 axes), the whitened-jt gain
   L = diag(Lambda) R^-T J_h(x_bar)^T Sigma^-1, R^T R = J_h^T Sigma^-1 J_h (Cholesky, over
   every output, valid or not), the same guards and status bits as milliroller_obs_step
   (docs/codegen.md). One fused pass over the 16 sensors at x_bar forms each sensor's 3x2
   block of J_h in closed form (dipole gradient + D(r) dm/dp, one reciprocal of |r|), and
   from it the sensor's share of J_h^T W e and of Gamma; no work array.

   ref_obs_step(x_hat[2], x_bar[2], u[7], y[48], valid[48], theta[18], dt,
                lam[2], w[48], x_next[2], y_hat[48]) -> status
   theta in the model's order: R m_r m_a R_a M_a eta delta mu_f rho_r rho_f g eps_so z_r z_s
   pitch_x pitch_y eps_f mu0.  Clamp box +-0.05 m (the committed build's clamp_margin 0.5),
   dt_max 0.1 s.  REAL is double unless -DREAL=float. */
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
#define TINY ((real)1e-30)
#define PI_ ((real)3.14159265358979323846)
#define BOX ((real)0.05)
#define DT_MAX ((real)0.1)
#define NEWTON 6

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

/* what the balances (2), (7) share for every spin and contact force */
typedef struct {
  real Fm[2], wB[3], bh[3], cf, ct, f_t, f_r, T_t, T_r, R, c_den;
} Bal;

/* the balances (2), (7) for omega = spin omega_B + c B_hat and an in-plane contact force
   Fc (docs/model.md, "Rolling that obeys its field"): velocity v, magnetic torque Tm and
   the slip sg of the contact point (any of them may be 0: not wanted) */
static void rolling(const Bal* q, real spin, const real* Fc, real* v, real* Tm, real* sg) {
  const real* b = q->bh;
  real Tc[2], v0[2], vc[2], c, om[3], vv[2], k0 = q->cf * q->f_r * q->R * spin;
  real den = q->cf * q->f_t, kv = q->f_r * q->R / q->f_t;
  Tc[0] = q->R * Fc[1]; Tc[1] = -q->R * Fc[0];                    /* (-R N) x F_c */
  v0[0] = -(q->Fm[0] + Fc[0] + k0 * q->wB[1]) / den;           /* planar(omega x N) */
  v0[1] = -(q->Fm[1] + Fc[1] - k0 * q->wB[0]) / den;
  vc[0] = -kv * b[1];                                           /* e3 = (b_y, -b_x) */
  vc[1] = kv * b[0];
  c = -(Tc[0] * b[0] + Tc[1] * b[1] + q->ct * q->T_t * (v0[0] * b[1] - v0[1] * b[0]))
      / q->c_den;
  vv[0] = v0[0] + c * vc[0];
  vv[1] = v0[1] + c * vc[1];
  om[0] = spin * q->wB[0] + c * b[0];
  om[1] = spin * q->wB[1] + c * b[1];
  om[2] = spin * q->wB[2] + c * b[2];
  if (v) { v[0] = vv[0]; v[1] = vv[1]; }
  if (Tm) {                                                     /* N x v = (-v_y, v_x, 0) */
    Tm[0] = -Tc[0] + q->ct * q->T_t * vv[1] - q->ct * q->T_r * q->R * om[0];
    Tm[1] = -Tc[1] - q->ct * q->T_t * vv[0] - q->ct * q->T_r * q->R * om[1];
    Tm[2] = -q->ct * q->T_r * q->R * om[2];
  }
  if (sg) { sg[0] = vv[0] - q->R * om[1]; sg[1] = vv[1] + q->R * om[0]; }
}

/* f(x0): roller velocity (eq. (12)) */
static void velocity(const real* x0, const real* u, const real* th, real kd, real* xdot,
                     real* m) {
  const real R = th[0], m_r = th[1], eta = th[5], delta = th[6], mu_f = th[7];
  const real rho_r = th[8], rho_f = th[9], g = th[10], eps_so = th[11], eps_f = th[16];
  real p[3], B[3], G[3][3], Bn, bb2, Om[3], md[3], Bd[3], ln, e2, a, b, dpos, s;
  real Ts[3], zero[2] = {0, 0}, s0[2], W, muW, mob_a, mob_b, v_mu, w_b, v_eps;
  real ee, es, ss, tau, w_e, bq, r, d1, q[2], Fc[2];
  Bal c;
  int i;
  p[0] = x0[0]; p[1] = x0[1]; p[2] = th[12];
  field_grad(p, u, kd, B, G);
  bb2 = B[0] * B[0] + B[1] * B[1] + B[2] * B[2];
  Bn = SQRT(bb2);
  for (i = 0; i < 3; ++i) { c.bh[i] = B[i] / Bn; m[i] = m_r * c.bh[i]; }
  for (i = 0; i < 2; ++i) c.Fm[i] = G[i][0] * m[0] + G[i][1] * m[1] + G[i][2] * m[2];
  ln = LOG(delta / R);
  c.f_t = (real)(8.0 / 15) * ln - (real)0.9588; c.f_r = (real)(-2.0 / 15) * ln - (real)0.2526;
  c.T_t = (real)-0.1 * ln - (real)0.189; c.T_r = (real)0.4 * ln - (real)0.3817;
  c.cf = 6 * PI_ * eta * R; c.ct = 8 * PI_ * eta * R * R; c.R = R;
  e2 = c.bh[0] * c.bh[0] + c.bh[1] * c.bh[1];                    /* |e3|^2 */
  c.c_den = c.ct * R * (c.T_r - c.T_t * c.f_r * e2 / c.f_t);
  /* rotation rate of the field direction: omega_B = B x B' / |B|^2, B' = B(p, Omega x m_a) */
  for (i = 0; i < 3; ++i) Om[i] = u[6] * u[3 + i];
  md[0] = Om[1] * u[2] - Om[2] * u[1];
  md[1] = Om[2] * u[0] - Om[0] * u[2];
  md[2] = Om[0] * u[1] - Om[1] * u[0];
  field(p, md, kd, Bd);
  c.wB[0] = (B[1] * Bd[2] - B[2] * Bd[1]) / bb2;
  c.wB[1] = (B[2] * Bd[0] - B[0] * Bd[2]) / bb2;
  c.wB[2] = (B[0] * Bd[1] - B[1] * Bd[0]) / bb2;
  /* slip factor of step-out from the torque of full synchronism (no friction) */
  rolling(&c, 1, zero, 0, Ts, 0);
  a = Ts[0] * Ts[0] + Ts[1] * Ts[1] + Ts[2] * Ts[2];
  a += ((real)1e-6 * m_r * Bn) * ((real)1e-6 * m_r * Bn);
  b = (m_r * Bn) * (m_r * Bn);
  dpos = eps_so * eps_so * a / (2 * (SQRT((a - b) * (a - b) + eps_so * eps_so * a * a) + b - a));
  s = 1 - SQRT(dpos);
  /* friction (6): slip without friction, mobilities, Newton on the regularised slip speed */
  rolling(&c, s, zero, 0, 0, s0);
  W = (rho_r - rho_f) * ((real)4 / 3 * PI_ * R * R * R) * g;
  muW = mu_f * W;
  mob_a = -1 / (c.cf * c.f_t);
  mob_b = -(R * R) * (1 + c.f_r / c.f_t) * (1 + 4 * c.T_t / (3 * c.f_t)) / c.c_den;
  v_mu = muW * mob_a;
  w_b = muW * mob_b;
  v_eps = eps_f * v_mu + (real)1e-15;
  {
    const real ex = c.bh[1], ey = -c.bh[0];                      /* e = (B_hat x N)_xy */
    ee = e2;
    es = ex * s0[0] + ey * s0[1];
    ss = s0[0] * s0[0] + s0[1] * s0[1];
    tau = ((real)1e-3 * v_eps) * ((real)1e-3 * v_eps);
    w_e = v_mu + w_b * (es * es + tau * ee) / (ss + tau);
    bq = (real)1.4142135623730951 * w_e - SQRT(ss + tau) - v_eps;
    r = (SQRT(bq * bq + 4 * (real)1.4142135623730951 * v_eps * w_e) - bq)
        / (2 * (real)1.4142135623730951);
    for (i = 0; i <= NEWTON; ++i) {                /* (rI + P)^-1 s0, Sherman-Morrison */
      real id1, iD2, k1, eq, qq, t, S2;
      d1 = r + v_mu;
      id1 = 1 / d1;
      iD2 = 1 / (d1 + w_b * ee);
      k1 = w_b * es * iD2;
      q[0] = (s0[0] - k1 * ex) * id1;
      q[1] = (s0[1] - k1 * ey) * id1;
      if (i == NEWTON) break;
      eq = ex * q[0] + ey * q[1];
      qq = q[0] * q[0] + q[1] * q[1];
      t = (qq - w_b * eq * eq * iD2) * id1;          /* q^T (rI + P)^-1 q */
      S2 = r * r * qq + v_eps * v_eps;              /* |sigma|^2 + v_eps^2 */
      r = r + S2 * (SQRT(S2) - r) / (v_eps * v_eps + r * r * r * t);
    }
    Fc[0] = -muW * q[0];
    Fc[1] = -muW * q[1];
  }
  rolling(&c, s, Fc, xdot, 0, 0);
}

int ref_obs_step(const real* xh, const real* xb, const real* u, const real* y,
                 const real* valid, const real* th, real dt, const real* lam, const real* w,
                 real* x_next, real* y_hat) {
  const real R_ = th[0], m_r = th[1], z_r = th[12], z_s = th[13], px = th[14], py = th[15];
  const real kd = th[17] / (4 * PI_);
  real x0[2], m[3], f0[2], x1[2], x2[2], e[NY];
  int i, j, s, nvalid = 0, x_ok, in_ok, dt_ok, step_ok, taken, clamped;
  real dt0;
  (void)R_;

  /* guards on the inputs */
  x_ok = fin(xh[0]) && fin(xh[1]);
  for (i = 0; i < 2; ++i)
    x0[i] = x_ok ? (xh[i] < -BOX ? -BOX : (xh[i] > BOX ? BOX : xh[i])) : 0;
  clamped = x_ok && (xh[0] < -BOX || xh[0] > BOX || xh[1] < -BOX || xh[1] > BOX);
  in_ok = fin(xb[0]) && fin(xb[1]);
  for (i = 0; i < 7; ++i) in_ok = in_ok && fin(u[i]);
  for (i = 0; i < 18; ++i) in_ok = in_ok && fin(th[i]);
  dt_ok = dt >= TINY && dt <= DT_MAX;
  dt0 = dt_ok && in_ok ? dt : 0;

  velocity(x0, u, th, kd, f0, m);

  /* h(x0), the masked residual W e */
  for (s = 0; s < NS; ++s) {
    real r[3], q, ri, ri2, ri3, sm;
    r[0] = x0[0] - ((s % 4) - (real)1.5) * px;
    r[1] = x0[1] - ((s / 4) - (real)1.5) * py;
    r[2] = z_r - z_s;
    q = r[0] * r[0] + r[1] * r[1] + r[2] * r[2];
    ri = (real)1 / SQRT(q); ri2 = ri * ri; ri3 = ri2 * ri;
    sm = r[0] * m[0] + r[1] * m[1] + r[2] * m[2];
    for (i = 0; i < 3; ++i) {
      const int k = 3 * s + i;
      const real yk = kd * ri3 * (3 * ri2 * sm * r[i] - m[i]);
      const int ok = valid[k] > (real)0.5 && fin(y[k]);
      nvalid += ok;
      e[k] = ok ? (y[k] - yk) * w[k] : 0;
      y_hat[k] = fin(yk) ? yk : 0;
    }
  }

  /* gain at x_bar: one pass over the sensors, J_s = dB_s/dr (m fixed) + D(r) dm/dp */
  {
    real pb[3], Bb[3], Gb[3][3], mb[3], bb[3], Bbn, M[3][2], jt[2] = {0, 0};
    real g00 = 0, g01 = 0, g11 = 0, a, b, c;
    pb[0] = xb[0]; pb[1] = xb[1]; pb[2] = z_r;
    field_grad(pb, u, kd, Bb, Gb);
    Bbn = SQRT(Bb[0] * Bb[0] + Bb[1] * Bb[1] + Bb[2] * Bb[2]);
    for (i = 0; i < 3; ++i) { bb[i] = Bb[i] / Bbn; mb[i] = m_r * bb[i]; }
    for (j = 0; j < 2; ++j) {                  /* dm/dp_j = m_r/|B| (I - bb bb^T) G e_j */
      real t = bb[0] * Gb[0][j] + bb[1] * Gb[1][j] + bb[2] * Gb[2][j];
      for (i = 0; i < 3; ++i) M[i][j] = (Gb[i][j] - bb[i] * t) * (m_r / Bbn);
    }
    for (s = 0; s < NS; ++s) {
      /* J_ij = al_j r_i + c5 m_i r_j + c5 sm d_ij - c3 M_ij, al_j = c5 (m_j - t r_j)
         + 3 c3 ri2 (r . M_j): the dipole gradient at fixed m plus D(r) dm/dp */
      real r[3], q, ri, ri2, c3, c5, sm, t, al0, al1;
      const real* v = &e[3 * s];
      const real* ws = &w[3 * s];
      r[0] = xb[0] - ((s % 4) - (real)1.5) * px;
      r[1] = xb[1] - ((s / 4) - (real)1.5) * py;
      r[2] = z_r - z_s;
      q = r[0] * r[0] + r[1] * r[1] + r[2] * r[2];
      ri = (real)1 / SQRT(q); ri2 = ri * ri; c3 = kd * ri2 * ri; c5 = 3 * c3 * ri2;
      sm = r[0] * mb[0] + r[1] * mb[1] + r[2] * mb[2];
      t = 5 * ri2 * sm;
      al0 = c5 * (mb[0] - t * r[0]) + c5 * (r[0] * M[0][0] + r[1] * M[1][0] + r[2] * M[2][0]);
      al1 = c5 * (mb[1] - t * r[1]) + c5 * (r[0] * M[0][1] + r[1] * M[1][1] + r[2] * M[2][1]);
      for (i = 0; i < 3; ++i) {
        const real cm = c5 * mb[i];
        real J0 = al0 * r[i] + cm * r[0] - c3 * M[i][0];
        real J1 = al1 * r[i] + cm * r[1] - c3 * M[i][1];
        if (i == 0) J0 += c5 * sm;
        if (i == 1) J1 += c5 * sm;
        jt[0] += J0 * v[i];
        jt[1] += J1 * v[i];
        g00 += ws[i] * J0 * J0;
        g01 += ws[i] * J0 * J1;
        g11 += ws[i] * J1 * J1;
      }
    }
    /* R^-T J^T W e, Gamma = R^T R, R = [a b; 0 c] */
    a = SQRT(g00);
    b = g01 / a;
    c = SQRT(g11 - b * b);
    jt[0] = jt[0] / a;
    jt[1] = (jt[1] - b * jt[0]) / c;
    for (j = 0; j < 2; ++j) x1[j] = x0[j] + dt0 * (f0[j] + lam[j] * jt[j]);
  }

  /* guards, clamp, status */
  step_ok = fin(x1[0]) && fin(x1[1]);
  taken = step_ok && in_ok && dt_ok;
  for (i = 0; i < 2; ++i) {
    x2[i] = taken ? x1[i] : x0[i];
    clamped |= x2[i] < -BOX || x2[i] > BOX;
    x_next[i] = x2[i] < -BOX ? -BOX : (x2[i] > BOX ? BOX : x2[i]);
  }
  return (in_ok && !step_ok) * 1 + clamped * 2 + (nvalid < NY) * 4 + (nvalid == 0) * 8
         + (!x_ok) * 16 + (!dt_ok) * 32 + (!in_ok) * 64 + (!taken) * 128;
}
