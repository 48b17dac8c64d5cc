/* Hand-written reference of the milli-roller actuation (issue #26), C99.

   Written from the model's feed-forward law (Sec. II-E, docs/model.md) and eq. (19), not
   from the generated code: u = U(x, r) with the commanded rate in place of r[2], and the
   coil currents I = B^-1 (2 M_a R_a^2 |Omega|^2 / (5 |m_a|)) m_hat_d, with the guards and
   status bits of milliroller_actuate (docs/codegen.md; rate_max 1e4 rad/s of the
   committed build).

   ref_actuate(x[2], r[3] (heading, phase, -), rate, coil_map[9] (row-major), theta[18],
               u[7], current[3]) -> status
   theta in the model's order (m_a th[2], R_a th[3], M_a th[4], z_r th[12]).
   REAL is double unless -DREAL=float. */
#include <math.h>

#ifndef REAL
#define REAL double
#endif
#ifdef REF_FLOAT
#define SQRT sqrtf
#define SIN sinf
#define COS cosf
#define FABS fabsf
#else
#define SQRT sqrt
#define SIN sin
#define COS cos
#define FABS fabs
#endif
typedef REAL real;

#define BIG ((real)1e30)
#define TINY ((real)1e-30)
#ifndef RATE_MAX
#define RATE_MAX 10000.0
#endif

static int fin(real v) { return v <= BIG && v >= -BIG; }
static int phys(real v) { return v >= TINY && v <= BIG; }

int ref_actuate(const real* x, const real* r, real rate, const real* B, const real* th,
                real* u, real* current) {
  real p[3], pn, P[3], om[2], Pw, w[3], wn, Oh[3], mo[3], mn, c, s, mh[3], mna, ms, k;
  real bc[3], A[9], det, bmax, Ir[3];
  int i, u_ok = 1, m_ok, rate_ok, mag_ok, B_ok = 1, in_ok, I_ok = 1;
  /* U: roll along d = (cos psi, sin psi): omega_hat = N x d, Omega_hat = H omega_hat/|.| */
  p[0] = x[0]; p[1] = x[1]; p[2] = th[12];
  pn = SQRT(p[0] * p[0] + p[1] * p[1] + p[2] * p[2]);
  for (i = 0; i < 3; ++i) P[i] = p[i] / pn;
  om[0] = -SIN(r[0]); om[1] = COS(r[0]);
  Pw = P[0] * om[0] + P[1] * om[1];
  w[0] = 3 * P[0] * Pw - om[0];
  w[1] = 3 * P[1] * Pw - om[1];
  w[2] = 3 * P[2] * Pw;
  wn = SQRT(w[0] * w[0] + w[1] * w[1] + w[2] * w[2]);
  for (i = 0; i < 3; ++i) Oh[i] = w[i] / wn;
  /* m_a = |m_a| (cos phi m_o + sin phi Omega_hat x m_o), m_o: N projected normal to Omega */
  mo[0] = -Oh[0] * Oh[2]; mo[1] = -Oh[1] * Oh[2]; mo[2] = 1 - Oh[2] * Oh[2];
  mn = SQRT(mo[0] * mo[0] + mo[1] * mo[1] + mo[2] * mo[2]);
  for (i = 0; i < 3; ++i) mo[i] /= mn;
  c = COS(r[1]); s = SIN(r[1]);
  mh[0] = c * mo[0] + s * (Oh[1] * mo[2] - Oh[2] * mo[1]);
  mh[1] = c * mo[1] + s * (Oh[2] * mo[0] - Oh[0] * mo[2]);
  mh[2] = c * mo[2] + s * (Oh[0] * mo[1] - Oh[1] * mo[0]);
  for (i = 0; i < 3; ++i) { u[i] = th[2] * mh[i]; u[3 + i] = Oh[i]; }
  u[6] = rate;
  for (i = 0; i < 7; ++i) u_ok = u_ok && fin(u[i]);
  if (!u_ok) for (i = 0; i < 7; ++i) u[i] = 0;
  /* eq. (19) */
  mna = SQRT(u[0] * u[0] + u[1] * u[1] + u[2] * u[2]);
  mag_ok = phys(th[4]) && phys(th[3]) && phys(mna);
  rate_ok = FABS(rate) <= (real)RATE_MAX;
  m_ok = mna > 0;
  ms = m_ok ? mna : 1;
  k = 2 * th[4] * th[3] * th[3] * rate * rate / (5 * ms);
  for (i = 0; i < 3; ++i) bc[i] = k * (u[i] / ms);
  bmax = 0;
  for (i = 0; i < 9; ++i) {
    B_ok = B_ok && fin(B[i]);
    bmax = FABS(B[i]) > bmax ? FABS(B[i]) : bmax;
  }
  A[0] = B[4] * B[8] - B[5] * B[7];                 /* adjugate, row-major */
  A[1] = B[2] * B[7] - B[1] * B[8];
  A[2] = B[1] * B[5] - B[2] * B[4];
  A[3] = B[5] * B[6] - B[3] * B[8];
  A[4] = B[0] * B[8] - B[2] * B[6];
  A[5] = B[2] * B[3] - B[0] * B[5];
  A[6] = B[3] * B[7] - B[4] * B[6];
  A[7] = B[1] * B[6] - B[0] * B[7];
  A[8] = B[0] * B[4] - B[1] * B[3];
  det = B[0] * A[0] + B[1] * A[3] + B[2] * A[6];
  bmax = bmax * bmax * bmax;
  B_ok = B_ok && FABS(det) > (real)1e-12 * (bmax > (real)1e-30 ? bmax : (real)1e-30);
  if (!B_ok) det = 1;
  for (i = 0; i < 3; ++i) {
    Ir[i] = (A[3 * i] * bc[0] + A[3 * i + 1] * bc[1] + A[3 * i + 2] * bc[2]) / det;
    I_ok = I_ok && fin(Ir[i]);
  }
  in_ok = u_ok && m_ok && rate_ok && mag_ok;
  for (i = 0; i < 3; ++i) current[i] = I_ok && in_ok && B_ok ? Ir[i] : 0;
  return (!u_ok) * 1 + (!B_ok) * 2 + (!rate_ok) * 8 + (!mag_ok) * 16
         + (in_ok && B_ok && !I_ok) * 32;
}
