/* Interleaved timing of the generated milliroller_obs_step and the hand-written
   ref_obs_step on the same input vectors (benchmarks/codegen_bench.py --handwritten).
   argv: inputs.bin (N x NIN doubles: x_hat, x_bar, u, y, valid, theta, dt),
         consts.bin (lam[NX], w[NY]), steps per block, blocks.
   Sizes from the model, as -D flags (codegen_bench.py): NX, NY, NIN and OFFSETS (the
   offsets of the seven inputs in one input row, a braced list). */
/* Prints one line per block: generated ns/step, hand-written ns/step. */
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "milliroller_funcs.h"

int ref_obs_step(const double* xh, const double* xb, const double* u, const double* y,
                 const double* valid, const double* th, double dt, const double* lam,
                 const double* w, double* x_next, double* y_hat);

static double now(void) {
  struct timespec t;
  clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &t);
  return t.tv_sec * 1e9 + t.tv_nsec;
}

int main(int argc, char** argv) {
  static const int off[7] = OFFSETS;
  static casadi_real wk[1024];
  double *in, c[NX + NY], x[NX], yh[NY], st, sink = 0;
  long n, nb, k, b, N;
  FILE* f;
  if (argc < 5) return 2;
  f = fopen(argv[1], "rb");
  fseek(f, 0, SEEK_END); N = ftell(f) / (NIN * sizeof(double)); fseek(f, 0, SEEK_SET);
  in = malloc(N * NIN * sizeof(double));
  if (fread(in, sizeof(double), N * NIN, f) != (size_t)(N * NIN)) return 3;
  fclose(f);
  f = fopen(argv[2], "rb");
  if (fread(c, sizeof(double), NX + NY, f) != NX + NY) return 4;
  fclose(f);
  n = atol(argv[3]); nb = atol(argv[4]);
  for (b = 0; b < nb; ++b) {
    double t0, tg, tr;
    const casadi_real* arg[7];
    casadi_real* res[3];
    res[0] = x; res[1] = yh; res[2] = &st;
    t0 = now();
    for (k = 0; k < n; ++k) {
      const double* v = in + (k % N) * NIN;
      int i;
      for (i = 0; i < 7; ++i) arg[i] = v + off[i];
      milliroller_obs_step(arg, res, 0, wk, 0);
      sink += x[0];
    }
    tg = (now() - t0) / n;
    t0 = now();
    for (k = 0; k < n; ++k) {
      const double* v = in + (k % N) * NIN;
      sink += ref_obs_step(v + off[0], v + off[1], v + off[2], v + off[3], v + off[4],
                           v + off[5], v[off[6]], c, c + NX, x, yh);
      sink += x[0];
    }
    tr = (now() - t0) / n;
    printf("%.2f %.2f\n", tg, tr);
  }
  return sink == 12345.0;
}
