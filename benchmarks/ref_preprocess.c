/* Hand-written reference of the milli-roller pre-processing (issue #26), C99.

   Written from docs/codegen.md and the model's actuator map (eq. (1) at every sensor), not
   from the generated code: counts -> field, minus the earth field and the actuator's own
   field at each sensor (a dipole m_a = u[0..2] at the origin), with the guards and status
   bits of milliroller_preprocess: an axis is valid when |counts| < SAT (the committed
   build: full scale 5 mT at 0.16 uT per count = 31250 counts) and every field is finite.

   ref_preprocess(counts[48], b_earth[48], u[7], theta[18], y[48], valid[48]) -> status
   theta in the model's order (pitch_x th[14], pitch_y th[15], z_s th[13], mu0 th[17]).
   REAL is double unless -DREAL=float. */
#include <math.h>

#ifndef REAL
#define REAL double
#endif
#ifdef REF_FLOAT
#define SQRT sqrtf
#else
#define SQRT sqrt
#endif
typedef REAL real;

#define NS 16
#define BIG ((real)1e30)
#define PI_ ((real)3.14159265358979323846)
#ifndef LSB_T
#define LSB_T 1.6e-07
#endif
#ifndef SAT
#define SAT 31250.0
#endif

static int fin(real v) { return v <= BIG && v >= -BIG; }

int ref_preprocess(const real* counts, const real* b_earth, const real* u, const real* th,
                   real* y, real* valid) {
  const real kd = th[17] / (4 * PI_), px = th[14], py = th[15], zs = th[13];
  int s, i, sat = 0, nonfin = 0;
  for (s = 0; s < NS; ++s) {
    real r[3], q, ri, ri2, ri3, sm;
    r[0] = ((s % 4) - (real)1.5) * px;
    r[1] = ((s / 4) - (real)1.5) * py;
    r[2] = zs;
    q = r[0] * r[0] + r[1] * r[1] + r[2] * r[2];
    ri = (real)1 / SQRT(q); ri2 = ri * ri; ri3 = ri2 * ri;
    sm = r[0] * u[0] + r[1] * u[1] + r[2] * u[2];
    for (i = 0; i < 3; ++i) {
      const int k = 3 * s + i;
      const real ba = kd * ri3 * (3 * ri2 * sm * r[i] - u[i]);
      const real f = counts[k] * (real)LSB_T - b_earth[k] - ba;
      const int in_range = (counts[k] < 0 ? -counts[k] : counts[k]) < (real)SAT
                           && fin(counts[k]);
      const int ok_f = fin(f) && fin(ba) && fin(b_earth[k]);
      const int ok = in_range && ok_f;
      sat |= !in_range;
      nonfin |= !ok_f;
      y[k] = ok ? f : 0;
      valid[k] = ok ? 1 : 0;
    }
  }
  return sat * 1 + nonfin * 2;
}
