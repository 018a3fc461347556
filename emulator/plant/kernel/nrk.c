/* Compiled solver of the batched phasor plant: see nrk.h. */
#include "nrk.h"

#include <math.h>
#include <stdlib.h>
#include <string.h>

#define NRK_MAXN 4096 /* largest number of nodes (and load phases) */

/* The solver is compiled for baseline x86-64 (or whatever the target is) and, with GCC on x86-64,
 * also for x86-64-v3 (AVX2, FMA) and x86-64-v4 (AVX-512, 512-bit vectors), picked at run time from
 * the CPU's features: the module stays portable, each machine runs its best version. -DNRK_NO_ISA
 * builds the baseline only. */
#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && !defined(NRK_NO_ISA) && \
    (__GNUC__ >= 12)
#define NRK_ISA 1
#else
#define NRK_ISA 0
#endif
#if defined(__GNUC__)
#define NRK_INLINE inline __attribute__((always_inline))
#else
#define NRK_INLINE inline
#endif

/* m = (I + dY Z[K, K])^-1 dY (k x k complex, interleaved) by Gaussian elimination with partial
 * pivoting: the Woodbury core of a fault that changes the admittances among nodes K by dY.
 * z: one network's (n, n) impedance matrix. Returns -1 when the system is singular. */
static int nrk_fault_m(int k, const double *dy, const double *z, int n, const long long *K, double *m)
{
    double a[NRK_KMAX][NRK_KMAX][2], b[NRK_KMAX][NRK_KMAX][2];
    int r, c, q, piv;
    for (r = 0; r < k; r++)
        for (c = 0; c < k; c++) {
            double sr = (r == c), si = 0;
            for (q = 0; q < k; q++) {
                const double yr = dy[2 * (r * k + q)], yi = dy[2 * (r * k + q) + 1];
                const double *zq = z + 2 * ((size_t)K[q] * n + (size_t)K[c]);
                sr += yr * zq[0] - yi * zq[1];
                si += yr * zq[1] + yi * zq[0];
            }
            a[r][c][0] = sr;
            a[r][c][1] = si;
            b[r][c][0] = dy[2 * (r * k + c)];
            b[r][c][1] = dy[2 * (r * k + c) + 1];
        }
    for (q = 0; q < k; q++) {
        double best = -1, pr, pi, den;
        piv = q;
        for (r = q; r < k; r++) {
            const double mag = a[r][q][0] * a[r][q][0] + a[r][q][1] * a[r][q][1];
            if (mag > best) {
                best = mag;
                piv = r;
            }
        }
        if (!(best > 0))
            return -1;
        if (piv != q)
            for (c = 0; c < k; c++) {
                double t0 = a[q][c][0], t1 = a[q][c][1];
                a[q][c][0] = a[piv][c][0];
                a[q][c][1] = a[piv][c][1];
                a[piv][c][0] = t0;
                a[piv][c][1] = t1;
                t0 = b[q][c][0];
                t1 = b[q][c][1];
                b[q][c][0] = b[piv][c][0];
                b[q][c][1] = b[piv][c][1];
                b[piv][c][0] = t0;
                b[piv][c][1] = t1;
            }
        /* row q /= pivot */
        den = a[q][q][0] * a[q][q][0] + a[q][q][1] * a[q][q][1];
        pr = a[q][q][0] / den;
        pi = -a[q][q][1] / den;
        for (c = 0; c < k; c++) {
            double t0 = a[q][c][0] * pr - a[q][c][1] * pi, t1 = a[q][c][0] * pi + a[q][c][1] * pr;
            a[q][c][0] = t0;
            a[q][c][1] = t1;
            t0 = b[q][c][0] * pr - b[q][c][1] * pi;
            t1 = b[q][c][0] * pi + b[q][c][1] * pr;
            b[q][c][0] = t0;
            b[q][c][1] = t1;
        }
        for (r = 0; r < k; r++) {
            double fr, fi;
            if (r == q)
                continue;
            fr = a[r][q][0];
            fi = a[r][q][1];
            for (c = 0; c < k; c++) {
                a[r][c][0] -= fr * a[q][c][0] - fi * a[q][c][1];
                a[r][c][1] -= fr * a[q][c][1] + fi * a[q][c][0];
                b[r][c][0] -= fr * b[q][c][0] - fi * b[q][c][1];
                b[r][c][1] -= fr * b[q][c][1] + fi * b[q][c][0];
            }
        }
    }
    for (r = 0; r < k; r++)
        for (c = 0; c < k; c++) {
            m[2 * (r * k + c)] = b[r][c][0];
            m[2 * (r * k + c) + 1] = b[r][c][1];
        }
    return 0;
}

#define NRK_TARGET
#define NRK_VB 16
#define REAL float
#define NRK_SQRT sqrtf
#define SFX f32
#include "nrk_impl.h"
#undef REAL
#undef NRK_SQRT
#undef SFX
#define REAL double
#define NRK_SQRT sqrt
#define SFX f64
#include "nrk_impl.h"
#undef REAL
#undef NRK_SQRT
#undef SFX
#undef NRK_TARGET
#undef NRK_VB

#if NRK_ISA
#define NRK_TARGET __attribute__((target("arch=x86-64-v3")))
#define NRK_VB 32
#define REAL float
#define NRK_SQRT sqrtf
#define SFX f32_v3
#include "nrk_impl.h"
#undef REAL
#undef NRK_SQRT
#undef SFX
#define REAL double
#define NRK_SQRT sqrt
#define SFX f64_v3
#include "nrk_impl.h"
#undef REAL
#undef NRK_SQRT
#undef SFX
#undef NRK_TARGET

#undef NRK_VB
#define NRK_TARGET __attribute__((target("arch=x86-64-v4,prefer-vector-width=512")))
#define NRK_VB 64
#define REAL float
#define NRK_SQRT sqrtf
#define SFX f32_v4
#include "nrk_impl.h"
#undef REAL
#undef NRK_SQRT
#undef SFX
#define REAL double
#define NRK_SQRT sqrt
#define SFX f64_v4
#include "nrk_impl.h"
#undef REAL
#undef NRK_SQRT
#undef SFX
#undef NRK_TARGET
#undef NRK_VB

static int isa_level(void)
{
    static int level = -1;
    if (level < 0) {
        __builtin_cpu_init();
        if (__builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512vl") &&
            __builtin_cpu_supports("avx512bw") && __builtin_cpu_supports("avx512dq") &&
            __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma"))
            level = 4;
        else if (__builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma"))
            level = 3;
        else
            level = 0;
    }
    return level;
}
#endif

int nrk_isa(void)
{
#if NRK_ISA
    return isa_level();
#else
    return 0;
#endif
}

int nrk_solve(const nrk_problem *p, int single)
{
    if (!p || p->n <= 0 || p->n > NRK_MAXN || p->P <= 0 || p->P > NRK_MAXN || p->nz < 0 || p->ni0 < p->nz ||
        p->ni0 > p->P || p->b < 0 || p->max_iter < 1 || p->k < 0 || p->k > NRK_KMAX || p->R < 0 ||
        p->R > NRK_RMAX || (p->k > 0 && (!p->K || !p->dY || !p->fline)))
        return -1;
    if (p->b == 0)
        return 0;
#if NRK_ISA
    if (isa_level() == 4)
        return single ? solve_f32_v4(p) : solve_f64_v4(p);
    if (isa_level() == 3)
        return single ? solve_f32_v3(p) : solve_f64_v3(p);
#endif
    return single ? solve_f32(p) : solve_f64(p);
}
