/* One precision and instruction set of the solver: included by nrk.c with REAL (iteration element
 * type), SFX (name suffix) and NRK_TARGET (function attribute, possibly empty) defined. */

#define CAT_(a, b) a##b
#define CAT(a, b) CAT_(a, b)
#define ROW (2 * NRK_L)

/* native SIMD vectors (NRK_VB bytes, unaligned) of REAL and of double; NH, NHD: vectors per NRK_L lanes */
typedef REAL CAT(vraw_, SFX) __attribute__((vector_size(NRK_VB)));
typedef CAT(vraw_, SFX) CAT(vec_, SFX) __attribute__((aligned(sizeof(REAL)), may_alias));
typedef double CAT(vrawd_, SFX) __attribute__((vector_size(NRK_VB)));
typedef CAT(vrawd_, SFX) CAT(vecd_, SFX) __attribute__((aligned(sizeof(double)), may_alias));
#define VEC CAT(vec_, SFX)
#define NH ((int)(NRK_L * sizeof(REAL) / NRK_VB))
#define NHD ((int)(NRK_L * sizeof(double) / NRK_VB))

#define NRK_T REAL
#define NRK_V CAT(vec_, SFX)
#define NRK_NH NH
#define NRK_LU CAT(lu_, SFX)
#define NRK_INJ CAT(inject_, SFX)
#include "nrk_lu.h"
#undef NRK_T
#undef NRK_V
#undef NRK_NH
#undef NRK_LU
#undef NRK_INJ
#define NRK_T double
#define NRK_V CAT(vecd_, SFX)
#define NRK_NH NHD
#define NRK_LU CAT(lud_, SFX)
#define NRK_INJ CAT(injectd_, SFX)
#include "nrk_lu.h"
#undef NRK_T
#undef NRK_V
#undef NRK_NH
#undef NRK_LU
#undef NRK_INJ

/* Working set of one block of lanes; every array is rows of ROW (lane vectors). */
typedef struct {
    REAL *x;            /* (P) deviation currents */
    REAL *u[2];         /* (P) load-phase voltages: this and the previous iteration */
    REAL *us;           /* (P) source (and fault) part of u */
    REAL *v;            /* (n) node voltages of the deviation currents, by elimination position */
    REAL *cz;           /* (nz) constant Z phases: (s - m) * Yeq * vbase */
    REAL *km;           /* (P - nz) PQ / constant |I| phases: m * S* / vbase */
    REAL *ak;           /* (P, k) fault: (A^T Z[:, K]) / vbase */
    REAL *mm;           /* (k, k) fault: M = (I + dY Z[K, K])^-1 dY */
    double *xd, *vd, *bd, *md; /* (P), (n), (n), (k, k): the same in double for the outputs */
    int *iptr, *iidx;   /* (n + 1), (2 P): the load phases at each elimination position (inject) */
    REAL act[NRK_L];    /* 1 while the lane iterates */
    int kpos[NRK_KMAX][NRK_L]; /* fault nodes by elimination position */
    long long ep[NRK_L];
    int it[NRK_L];
} CAT(ws_, SFX);

/* Start fetching episode e's input rows: episodes come in network order, scattered through memory,
 * and each row is a cache miss that the lane set-up would otherwise wait for */
static NRK_INLINE void CAT(prefetch_, SFX)(const nrk_problem *p, long long e)
{
    size_t i;
    const size_t nw = 2 * sizeof(REAL) * (size_t)p->P, nl = 8 * (size_t)p->n_loads, ny = 16 * (size_t)p->k * p->k;
    if (p->warm)
        for (i = 0; i < nw; i += 64)
            __builtin_prefetch((const char *)((const REAL *)p->warm + 2 * (size_t)e * p->P) + i);
    for (i = 0; i < nl; i += 64)
        __builtin_prefetch((const char *)(p->lm + (size_t)e * p->n_loads) + i);
    for (i = 0; i < ny; i += 64)
        __builtin_prefetch((const char *)(p->dY + 2 * (size_t)e * p->k * p->k) + i);
    if (p->k > 0) {
        __builtin_prefetch(p->K + (size_t)e * p->k);
        __builtin_prefetch(p->fline + e);
    }
    __builtin_prefetch(p->open + (size_t)e * p->R);
}

/* Start fetching the network rows episode e's fault set-up reads (its K: fetched a block earlier):
 * the rows of (A^T Z)[g] at the fault nodes and Z[g][K, K] */
static NRK_INLINE void CAT(prefetch_fault_, SFX)(const nrk_problem *p, long long e)
{
    const long long g = p->gid[e];
    const long long *K = p->K + (size_t)e * p->k;
    const size_t nz = 16 * (size_t)p->P * (size_t)p->za_p;
    int r;
    size_t i;
    for (r = 0; r < p->k; r++) {
        const char *a = (const char *)(p->za + 2 * (g * p->za_g + K[r] * p->za_k));
        const char *z = (const char *)(p->z + 2 * ((size_t)g * p->n * p->n + (size_t)K[r] * p->n + K[0]));
        for (i = 0; i < nz; i += 64)
            __builtin_prefetch(a + i);
        __builtin_prefetch(z);
        __builtin_prefetch(z + 64);
    }
}

/* Lanes [0, nl) of block w start episodes ep[0..nl): load coefficients, start point, fault set-up
 * (double), with every working-set row written once for all lanes (the rows of a block do not
 * fit in L1: lane-by-lane stores miss it once per lane and row). Lanes [nl, NRK_L) repeat lane 0's episode, inactive. Returns -1 on a
 * singular fault system, else whether any lane is faulted. */
NRK_TARGET static int CAT(fill_block_, SFX)(const nrk_problem *p, CAT(ws_, SFX) *w, int nl, const long long *ep,
                                             long long g)
{
    const int P = p->P, nz = p->nz, k = p->k;
    const double sg = p->gscale[g];
    const double *us = p->us + 2 * (size_t)g * P;
    const double *lmr[NRK_L];
    const REAL *wmr[NRK_L];
    const double *zar[NRK_KMAX][NRK_L];
    double t0r[NRK_KMAX][NRK_L], t0i[NRK_KMAX][NRK_L], fl[NRK_L];
    int i, r, c, l, anyf = 0;
    for (l = 0; l < NRK_L; l++) {
        const long long e = ep[l < nl ? l : 0];
        w->ep[l] = e;
        w->act[l] = l < nl;
        w->it[l] = 0;
        lmr[l] = p->lm + (size_t)e * p->n_loads;
        wmr[l] = p->warm ? (const REAL *)p->warm + 2 * (size_t)e * P : NULL;
        fl[l] = 0;
    }
    if (k > 0)
        for (l = 0; l < NRK_L; l++) {
            const long long e = w->ep[l];
            const double *dy = p->dY + 2 * (size_t)e * k * k;
            double m[NRK_KMAX * NRK_KMAX * 2];
            int faulted = 0;
            for (i = 0; i < 2 * k * k; i++)
                faulted |= dy[i] != 0.0;
            for (r = 0; r < k; r++) {
                w->kpos[r][l] = p->iperm[p->K[(size_t)e * k + r]];
                zar[r][l] = p->za + 2 * (g * p->za_g + p->K[(size_t)e * k + r] * p->za_k);
                t0r[r][l] = t0i[r][l] = 0;
            }
            if (faulted && nrk_fault_m(k, dy, p->z + 2 * (size_t)g * p->n * p->n, p->n, p->K + (size_t)e * k, m) != 0)
                return -1;
            if (!faulted)
                for (i = 0; i < 2 * k * k; i++)
                    m[i] = 0;
            fl[l] = faulted && l < nl;
            anyf |= faulted && l < nl;
            /* t0 = M vs[K]: the fault's current from the source alone */
            for (r = 0; r < k; r++) {
                double tr = 0, ti = 0;
                for (c = 0; c < k; c++) {
                    const double *vk = p->vs + 2 * ((size_t)g * p->n + p->K[(size_t)e * k + c]);
                    const double mr = m[2 * (r * k + c)], mi = m[2 * (r * k + c) + 1];
                    tr += mr * vk[0] - mi * vk[1];
                    ti += mr * vk[1] + mi * vk[0];
                    w->mm[(size_t)(r * k + c) * ROW + l] = (REAL)mr;
                    w->mm[(size_t)(r * k + c) * ROW + NRK_L + l] = (REAL)mi;
                    w->md[(size_t)(r * k + c) * ROW + l] = mr;
                    w->md[(size_t)(r * k + c) * ROW + NRK_L + l] = mi;
                }
                t0r[r][l] = tr;
                t0i[r][l] = ti;
            }
        }
    for (i = 0; i < nz; i++) {
        const long long bl = p->br_load[i];
        const double yr = p->yv[2 * i], yi = p->yv[2 * i + 1];
        REAL *cz = w->cz + (size_t)i * ROW;
        for (l = 0; l < NRK_L; l++) {
            const double a = sg - lmr[l][bl];
            cz[l] = (REAL)(a * yr);
            cz[NRK_L + l] = (REAL)(a * yi);
        }
    }
    for (i = nz; i < P; i++) {
        const long long bl = p->br_load[i];
        const double kr = p->ks[2 * i], ki = p->ks[2 * i + 1];
        REAL *km = w->km + (size_t)(i - nz) * ROW;
        for (l = 0; l < NRK_L; l++) {
            const double mu = lmr[l][bl];
            km[l] = (REAL)(mu * kr);
            km[NRK_L + l] = (REAL)(mu * ki);
        }
    }
    for (i = 0; i < P; i++) {
        REAL *x = w->x + (size_t)i * ROW;
        if (p->warm)
            for (l = 0; l < NRK_L; l++) {
                x[l] = wmr[l][2 * i];
                x[NRK_L + l] = wmr[l][2 * i + 1];
            }
        else
            for (l = 0; l < ROW; l++)
                x[l] = 0;
    }
    for (i = 0; i < P; i++) {
        const double ivb = p->ivb[i];
        const size_t off = 2 * (size_t)i * p->za_p;
        double sr[NRK_L], si[NRK_L];
        REAL *u = w->us + (size_t)i * ROW;
        for (l = 0; l < NRK_L; l++)
            sr[l] = si[l] = 0;
        if (anyf)
            for (r = 0; r < k; r++) {
                REAL *ak = w->ak + (size_t)(i * k + r) * ROW;
                for (l = 0; l < NRK_L; l++) {
                    const double *a = zar[r][l] + off;
                    const double ar = fl[l] != 0 ? a[0] * ivb : 0, ai = fl[l] != 0 ? a[1] * ivb : 0;
                    ak[l] = (REAL)ar;
                    ak[NRK_L + l] = (REAL)ai;
                    sr[l] += ar * t0r[r][l] - ai * t0i[r][l];
                    si[l] += ar * t0i[r][l] + ai * t0r[r][l];
                }
            }
        for (l = 0; l < NRK_L; l++) {
            u[l] = (REAL)(us[2 * i] - sr[l]);
            u[NRK_L + l] = (REAL)(us[2 * i + 1] - si[l]);
        }
    }
    return anyf;
}

/* u = us + A^T v / vb, minus the fault's correction aK^T (M v[K]) when the block has a fault */
static NRK_INLINE void CAT(voltages_, SFX)(const nrk_problem *p, CAT(ws_, SFX) *w, int anyf, REAL *restrict u)
{
    const int P = p->P, k = p->k;
    REAL tr[NRK_KMAX][NRK_L], ti[NRK_KMAX][NRK_L];
    int i, r, c, l;
    for (i = 0; i < P; i++) {
        const REAL s = (REAL)p->ivb[i];
        const VEC *us = (const VEC *)(w->us + (size_t)i * ROW);
        const VEC *va = p->pa[i] >= 0 ? (const VEC *)(w->v + (size_t)p->pa[i] * ROW) : NULL;
        const VEC *vb = p->pb[i] >= 0 ? (const VEC *)(w->v + (size_t)p->pb[i] * ROW) : NULL;
        VEC *ui = (VEC *)(u + (size_t)i * ROW);
        int h;
        for (h = 0; h < 2 * NH; h++) {
            VEC dd = us[h] - us[h];
            if (va)
                dd = va[h];
            if (vb)
                dd -= vb[h];
            ui[h] = dd * s + us[h];
        }
    }
    if (!anyf)
        return;
    for (r = 0; r < k; r++)
        for (l = 0; l < NRK_L; l++) {
            const REAL *vk = w->v + (size_t)w->kpos[r][l] * ROW;
            tr[r][l] = vk[l];
            ti[r][l] = vk[NRK_L + l];
        }
    {
        REAL sr[NRK_KMAX][NRK_L], si[NRK_KMAX][NRK_L];
        for (r = 0; r < k; r++) {
            for (l = 0; l < NRK_L; l++)
                sr[r][l] = si[r][l] = 0;
            for (c = 0; c < k; c++) {
                const REAL *m = w->mm + (size_t)(r * k + c) * ROW;
                for (l = 0; l < NRK_L; l++) {
                    sr[r][l] += m[l] * tr[c][l] - m[NRK_L + l] * ti[c][l];
                    si[r][l] += m[l] * ti[c][l] + m[NRK_L + l] * tr[c][l];
                }
            }
        }
        for (i = 0; i < P; i++) {
            VEC *ui = (VEC *)(u + (size_t)i * ROW);
            int h;
            for (h = 0; h < NH; h++) {
                VEC ur = ui[h], uim = ui[NH + h];
                for (r = 0; r < k; r++) {
                    const VEC *a = (const VEC *)(w->ak + (size_t)(i * k + r) * ROW);
                    const VEC tr_ = ((const VEC *)sr[r])[h], ti_ = ((const VEC *)si[r])[h];
                    ur -= a[h] * tr_ - a[NH + h] * ti_;
                    uim -= a[h] * ti_ + a[NH + h] * tr_;
                }
                ui[h] = ur;
                ui[NH + h] = uim;
            }
        }
    }
}

/* x = loads(u) of the PQ (pq != 0) or constant |I| phases [i0, i1) on the iterating lanes. Branch-free
 * (both sides of every choice computed on every lane, then selected; every load unconditional) so that
 * the lane loop vectorises as blends, with pq a constant at each call; a lane's arithmetic is the
 * model's, operation for operation. */
static NRK_INLINE void CAT(nonlinear_, SFX)(const nrk_problem *p, CAT(ws_, SFX) *w, double sg, const REAL *restrict u,
                                            int i0, int i1, int pq)
{
    const REAL *restrict act = w->act;
    int i, l;
    for (i = i0; i < i1; i++) {
        const REAL *restrict c = w->km + (size_t)(i - p->nz) * ROW, *restrict ui = u + (size_t)i * ROW;
        const REAL c0r = (REAL)(sg * p->yv[2 * i]), c0i = (REAL)(sg * p->yv[2 * i + 1]);
        const REAL lo = (REAL)p->lo[i], hi = (REAL)p->hi[i], vm = (REAL)p->vmin[i];
        const REAL la = (REAL)p->la[i], lb = (REAL)p->lb[i];
        REAL *restrict x = w->x + (size_t)i * ROW;
        for (l = 0; l < NRK_L; l++) {
            const REAL ur = ui[l], um = ui[NRK_L + l], xr0 = x[l], xi0 = x[NRK_L + l];
            const REAL s = NRK_SQRT(ur * ur + um * um);
            const REAL q0 = s < lo ? lo : s, q = q0 > hi ? hi : q0;
            const REAL t = (REAL)1 / q;
            const REAL nom = pq ? t * t : t, low = la + lb * t;
            const REAL f = s > vm ? nom : low;
            const REAL wr = c0r - c[l] * f, wi = c0i - c[NRK_L + l] * f;
            const REAL xr = wr * ur - wi * um, xi = wr * um + wi * ur;
            x[l] = act[l] != 0 ? xr : xr0;
            x[NRK_L + l] = act[l] != 0 ? xi : xi0;
        }
    }
}

/* x = loads(u) on the iterating lanes (closed-form models: see nrk_problem's lo .. lb); d: per lane the
 * largest change of a real or imaginary part of u from uo (NaN if any is NaN) */
static NRK_INLINE void CAT(loads_, SFX)(const nrk_problem *p, CAT(ws_, SFX) *w, double sg, const REAL *restrict u,
                                        const REAL *restrict uo, double *d)
{
    const int P = p->P, nz = p->nz, ni0 = p->ni0;
    const REAL *restrict act = w->act;
    REAL dm[NRK_L], nan[NRK_L];
    int i, l;
    for (i = 0; i < nz; i++) {
        const REAL *restrict c = w->cz + (size_t)i * ROW, *restrict ui = u + (size_t)i * ROW;
        REAL *restrict x = w->x + (size_t)i * ROW;
        for (l = 0; l < NRK_L; l++) {
            const REAL xr0 = x[l], xi0 = x[NRK_L + l];
            const REAL xr = c[l] * ui[l] - c[NRK_L + l] * ui[NRK_L + l];
            const REAL xi = c[l] * ui[NRK_L + l] + c[NRK_L + l] * ui[l];
            x[l] = act[l] != 0 ? xr : xr0;
            x[NRK_L + l] = act[l] != 0 ? xi : xi0;
        }
    }
    CAT(nonlinear_, SFX)(p, w, sg, u, nz, ni0, 1);
    CAT(nonlinear_, SFX)(p, w, sg, u, ni0, P, 0);
    if (!uo)
        return;
    for (l = 0; l < NRK_L; l++)
        dm[l] = nan[l] = 0;
    for (i = 0; i < P; i++) {
        const REAL *a = u + (size_t)i * ROW, *b = uo + (size_t)i * ROW;
        for (l = 0; l < NRK_L; l++) {
            const REAL er = a[l] - b[l], ei = a[NRK_L + l] - b[NRK_L + l];
            const REAL fr = er < 0 ? -er : er, fi = ei < 0 ? -ei : ei;
            const REAL f = fr > fi ? fr : fi;
            dm[l] = f > dm[l] ? f : dm[l];
            nan[l] += (REAL)((er != er) | (ei != ei));
        }
    }
    for (l = 0; l < NRK_L; l++)
        d[l] = nan[l] != 0 ? NAN : (double)dm[l];
}

/* Outputs of the block in double from its converged deviation currents */
NRK_TARGET static void CAT(outputs_, SFX)(const nrk_problem *p, CAT(ws_, SFX) *w, int nl, int anyf, long long g)
{
    const int n = p->n, P = p->P, k = p->k;
    const size_t nnzl = (size_t)p->lptr[n], nnzu = (size_t)p->uptr[n];
    const double *lv = p->lvd + 2 * g * nnzl, *uv = p->uvd + 2 * g * nnzu, *dv = p->dvd + 2 * (size_t)g * n;
    const double *vs = p->vs + 2 * (size_t)g * n;
    double *v = w->vd;
    int i, l, r, c, a, j;
    for (i = 0; i < P * ROW; i++)
        w->xd[i] = (double)w->x[i];
    CAT(injectd_, SFX)(p, w->iptr, w->iidx, w->xd, v);
    CAT(lud_, SFX)(p, lv, uv, dv, v);
    for (i = 0; i < n; i++) {
        const double *s = vs + 2 * (size_t)p->perm[i];
        for (l = 0; l < NRK_L; l++) {
            v[(size_t)i * ROW + l] += s[0];
            v[(size_t)i * ROW + NRK_L + l] += s[1];
        }
    }
    if (anyf) {
        /* v -= Z K (M v[K]): the fault's currents, through one more solve */
        double tr[NRK_KMAX][NRK_L], ti[NRK_KMAX][NRK_L];
        memset(w->bd, 0, (size_t)n * ROW * sizeof(double));
        for (r = 0; r < k; r++)
            for (l = 0; l < NRK_L; l++) {
                double sr = 0, si = 0;
                for (c = 0; c < k; c++) {
                    const double *m = w->md + (size_t)(r * k + c) * ROW;
                    const double *vk = v + (size_t)w->kpos[c][l] * ROW;
                    sr += m[l] * vk[l] - m[NRK_L + l] * vk[NRK_L + l];
                    si += m[l] * vk[NRK_L + l] + m[NRK_L + l] * vk[l];
                }
                tr[r][l] = sr;
                ti[r][l] = si;
            }
        for (r = 0; r < k; r++)
            for (l = 0; l < NRK_L; l++) {
                double *b = w->bd + (size_t)w->kpos[r][l] * ROW;
                b[l] += tr[r][l];
                b[NRK_L + l] += ti[r][l];
            }
        CAT(lud_, SFX)(p, lv, uv, dv, w->bd);
        for (i = 0; i < n * ROW; i++)
            v[i] -= w->bd[i];
    }
    for (l = 0; l < nl; l++) {
        const long long e = w->ep[l];
        REAL *xo = (REAL *)p->x + 2 * (size_t)e * P;
        for (i = 0; i < P; i++) {
            xo[2 * i] = w->x[(size_t)i * ROW + l];
            xo[2 * i + 1] = w->x[(size_t)i * ROW + NRK_L + l];
        }
        p->iters[e] = w->it[l];
        if (p->vn) {
            double *o = p->vn + 2 * (size_t)e * n;
            for (i = 0; i < n; i++) {
                o[2 * i] = v[(size_t)p->iperm[i] * ROW + l];
                o[2 * i + 1] = v[(size_t)p->iperm[i] * ROW + NRK_L + l];
            }
        }
    }
    /* relay currents: the line's sending-end YPrim rows times its node voltages, for all lanes at
     * once; the fault's change of a faulted relay line and open breakers per lane */
    for (r = 0; r < p->R; r++) {
        const int nph = p->r_nph[r];
        for (a = 0; a < nph; a++) {
            const double *y = p->r_y + 2 * (size_t)(18 * r + 6 * a);
            const int s = p->r_slot[3 * r + a];
            const double *va = v + (size_t)p->iperm[p->r_nodes[6 * r + a]] * ROW;
            CAT(vecd_, SFX) cv[2 * NHD];
            double cur[2 * NRK_L];
            int h;
            memset(cv, 0, sizeof cv);
            for (j = 0; j < 2 * nph; j++) {
                const CAT(vecd_, SFX) *sv = (const CAT(vecd_, SFX) *)(v + (size_t)p->iperm[p->r_nodes[6 * r + j]] * ROW);
                const double yr = y[2 * j], yi = y[2 * j + 1];
                for (h = 0; h < NHD; h++) {
                    cv[h] += yr * sv[h] - yi * sv[NHD + h];
                    cv[NHD + h] += yr * sv[NHD + h] + yi * sv[h];
                }
            }
            memcpy(cur, cv, sizeof cur);
            for (l = 0; l < nl; l++) {
                const long long e = w->ep[l];
                double *ia = p->ia + 2 * (((size_t)e * p->R + r) * 3 + s);
                double *vv = p->vv + 2 * (((size_t)e * p->R + r) * 3 + s);
                double cr = cur[l], ci = cur[NRK_L + l];
                if (k > 0 && p->fline[e] == p->r_line[r]) {
                    const double *dy = p->dY + 2 * ((size_t)e * k + a) * k;
                    for (j = 0; j < 2 * nph; j++) {
                        const double *sv = v + (size_t)p->iperm[p->r_nodes[6 * r + j]] * ROW;
                        cr += dy[2 * j] * sv[l] - dy[2 * j + 1] * sv[NRK_L + l];
                        ci += dy[2 * j] * sv[NRK_L + l] + dy[2 * j + 1] * sv[l];
                    }
                }
                if (p->open[(size_t)e * p->R + r])
                    cr = ci = 0.0;
                ia[0] = cr;
                ia[1] = ci;
                vv[0] = va[l];
                vv[1] = va[NRK_L + l];
            }
        }
    }
}

NRK_TARGET static int CAT(solve_, SFX)(const nrk_problem *p)
{
    const int n = p->n, P = p->P, nz = p->nz, k = p->k;
    const size_t nnzl = (size_t)p->lptr[n], nnzu = (size_t)p->uptr[n];
    const size_t nreal = (size_t)ROW * (4 * (size_t)P + n + (size_t)nz + (P - nz) + (size_t)P * k + (size_t)k * k);
    const size_t ndbl = (size_t)ROW * ((size_t)P + 2 * (size_t)n + (size_t)k * k);
    REAL *mem = (REAL *)calloc(nreal, sizeof(REAL));
    double *memd = (double *)calloc(ndbl, sizeof(double));
    CAT(ws_, SFX) w;
    long long s0 = 0;
    int worst = 0, err = 0;
    int *imem = (int *)malloc(((size_t)n + 1 + 2 * (size_t)P) * sizeof(int));
    if (!mem || !memd || !imem) {
        free(mem);
        free(memd);
        free(imem);
        return -1;
    }
    w.iptr = imem;
    w.iidx = imem + n + 1;
    {
        int i, q = 0;
        for (i = 0; i <= n; i++)
            w.iptr[i] = 0;
        for (i = 0; i < P; i++) {
            if (p->pa[i] >= 0)
                w.iptr[p->pa[i] + 1]++;
            if (p->pb[i] >= 0)
                w.iptr[p->pb[i] + 1]++;
        }
        for (i = 0; i < n; i++)
            w.iptr[i + 1] += w.iptr[i];
        for (i = 0; i < n; i++) {
            int j;
            for (j = 0; j < P; j++) {
                if (p->pa[j] == i)
                    w.iidx[q++] = j + 1;
                if (p->pb[j] == i)
                    w.iidx[q++] = -(j + 1);
            }
        }
    }
    w.x = mem;
    w.u[0] = w.x + (size_t)P * ROW;
    w.u[1] = w.u[0] + (size_t)P * ROW;
    w.us = w.u[1] + (size_t)P * ROW;
    w.v = w.us + (size_t)P * ROW;
    w.cz = w.v + (size_t)n * ROW;
    w.km = w.cz + (size_t)nz * ROW;
    w.ak = w.km + (size_t)(P - nz) * ROW;
    w.mm = w.ak + (size_t)P * k * ROW;
    w.xd = memd;
    w.vd = w.xd + (size_t)P * ROW;
    w.bd = w.vd + (size_t)n * ROW;
    w.md = w.bd + (size_t)n * ROW;
    while (s0 < p->b && !err) {
        const long long g = p->gid[p->order[s0]];
        const REAL *lv = (const REAL *)p->lv + 2 * g * nnzl, *uv = (const REAL *)p->uv + 2 * g * nnzu;
        const REAL *dv = (const REAL *)p->dv + 2 * (size_t)g * n;
        const double sg = p->gscale[g];
        double d[NRK_L];
        int nl = 0, anyf = 0, live, it, l, cur = 0;
        /* a block: the next episodes of this network, up to NRK_L; spare lanes repeat lane 0, inactive */
        while (nl < NRK_L && s0 + nl < p->b && p->gid[p->order[s0 + nl]] == g) {
            if (s0 == 0) {
                CAT(prefetch_, SFX)(p, p->order[s0 + nl]);
                if (s0 + NRK_L + nl < p->b)
                    CAT(prefetch_, SFX)(p, p->order[s0 + NRK_L + nl]);
            }
            nl++;
        }
        anyf = CAT(fill_block_, SFX)(p, &w, nl, p->order + s0, g);
        if (anyf < 0) {
            err = 1;
            anyf = 0;
        }
        /* the next blocks' input rows arrive while this one iterates: the episode rows two blocks
         * ahead, the network rows of the next block's faults (their K now in cache) */
        for (l = 0; l < NRK_L && s0 + nl + NRK_L + l < p->b; l++)
            CAT(prefetch_, SFX)(p, p->order[s0 + nl + NRK_L + l]);
        if (anyf && p->za_p == 1)
            for (l = 0; l < NRK_L && s0 + nl + l < p->b; l++)
                CAT(prefetch_fault_, SFX)(p, p->order[s0 + nl + l]);
        live = nl;
        for (it = 1; live > 0 && !err; it++) {
            REAL *u = w.u[cur];
            CAT(inject_, SFX)(p, w.iptr, w.iidx, w.x, w.v);
            CAT(lu_, SFX)(p, lv, uv, dv, w.v);
            CAT(voltages_, SFX)(p, &w, anyf, u);
            CAT(loads_, SFX)(p, &w, sg, u, it > 1 ? w.u[1 - cur] : NULL, d);
            for (l = 0; l < nl; l++) {
                if (w.act[l] == 0)
                    continue;
                w.it[l] = it;
                if ((it > 1 && !(d[l] > p->tol)) || it >= p->max_iter) {
                    w.act[l] = 0;
                    live--;
                    if (it > worst)
                        worst = it;
                }
            }
            cur = 1 - cur;
        }
        if (!err)
            CAT(outputs_, SFX)(p, &w, nl, anyf, g);
        s0 += nl;
    }
    free(mem);
    free(memd);
    free(imem);
    return err ? -1 : worst;
}

#undef ROW
#undef VEC
#undef NH
#undef NHD
#undef CAT
#undef CAT_
