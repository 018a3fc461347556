/* Lane-parallel sparse operations in one element type: included by nrk_impl.h with NRK_T (element
 * type), NRK_V (native SIMD vector of NRK_T, unaligned), NRK_NH (vectors per NRK_L lanes), NRK_LU and
 * NRK_INJ (function names) defined. A lane vector array is (rows, 2, NRK_L): per row the real parts of
 * the NRK_L lanes, then their imaginary parts, i.e. 2 * NRK_NH vectors. GCC vector extensions (not
 * loops over lanes) so that every lane operation is one vector operation whatever the optimiser makes
 * of the surrounding code; vectors of the native width, as wider generic vectors are lowered through
 * the stack. */

/* v = A x: each load phase's deviation current enters its first node and leaves its second (ground
 * dropped), gathered per node (every row of v written once, no clearing pass): iptr (n + 1), iidx:
 * per elimination position the load phases at it, phase + 1 entering, -(phase + 1) leaving.
 * x: (P, 2, NRK_L); v: (n, 2, NRK_L) by elimination position, overwritten. */
static NRK_INLINE void NRK_INJ(const nrk_problem *p, const int *restrict iptr, const int *restrict iidx,
                               const NRK_T *restrict x, NRK_T *restrict v)
{
    int i, q, h;
    for (i = 0; i < p->n; i++) {
        NRK_V acc[2 * NRK_NH];
        NRK_V *vi = (NRK_V *)(v + (size_t)i * 2 * NRK_L);
        memset(acc, 0, sizeof acc);
        for (q = iptr[i]; q < iptr[i + 1]; q++) {
            const int j = iidx[q] > 0 ? iidx[q] - 1 : -iidx[q] - 1;
            const NRK_V *xj = (const NRK_V *)(x + (size_t)j * 2 * NRK_L);
            if (iidx[q] > 0)
                for (h = 0; h < 2 * NRK_NH; h++)
                    acc[h] += xj[h];
            else
                for (h = 0; h < 2 * NRK_NH; h++)
                    acc[h] -= xj[h];
        }
        for (h = 0; h < 2 * NRK_NH; h++)
            vi[h] = acc[h];
    }
}

/* (ar, ai) -= sum_q c[q] v[col[q]] over q in [q0, q1) (complex), with the four real products of each
 * complex product, and even and odd q, in separate accumulators: the sum is latency-bound otherwise
 * (one dependent chain of multiply-adds per row). */
static NRK_INLINE void CAT(NRK_LU, _row)(const NRK_T *restrict c, const int *restrict col, int q0, int q1,
                                         const NRK_T *restrict v, NRK_V *ar, NRK_V *ai)
{
    NRK_V a0[NRK_NH], b0[NRK_NH], c0[NRK_NH], d0[NRK_NH], a1[NRK_NH], b1[NRK_NH], c1[NRK_NH], d1[NRK_NH];
    int q, h;
    for (h = 0; h < NRK_NH; h++) {
        a0[h] = ar[h];
        c0[h] = ai[h];
        b0[h] = d0[h] = a1[h] = b1[h] = c1[h] = d1[h] = ar[h] - ar[h];
    }
    for (q = q0; q + 1 < q1; q += 2) {
        const NRK_V *x = (const NRK_V *)(v + (size_t)col[q] * 2 * NRK_L);
        const NRK_V *y = (const NRK_V *)(v + (size_t)col[q + 1] * 2 * NRK_L);
        const NRK_T xr = c[2 * q], xi = c[2 * q + 1], yr = c[2 * q + 2], yi = c[2 * q + 3];
        for (h = 0; h < NRK_NH; h++) {
            a0[h] -= xr * x[h];
            b0[h] += xi * x[NRK_NH + h];
            c0[h] -= xr * x[NRK_NH + h];
            d0[h] += xi * x[h];
            a1[h] -= yr * y[h];
            b1[h] += yi * y[NRK_NH + h];
            c1[h] -= yr * y[NRK_NH + h];
            d1[h] += yi * y[h];
        }
    }
    if (q < q1) {
        const NRK_V *x = (const NRK_V *)(v + (size_t)col[q] * 2 * NRK_L);
        const NRK_T xr = c[2 * q], xi = c[2 * q + 1];
        for (h = 0; h < NRK_NH; h++) {
            a0[h] -= xr * x[h];
            b0[h] += xi * x[NRK_NH + h];
            c0[h] -= xr * x[NRK_NH + h];
            d0[h] += xi * x[h];
        }
    }
    for (h = 0; h < NRK_NH; h++) {
        ar[h] = (a0[h] + a1[h]) + (b0[h] + b1[h]);
        ai[h] = (c0[h] + c1[h]) - (d0[h] + d1[h]);
    }
}

/* In place: v <- U^-1 L^-1 v (unit lower L, upper U with inverse pivots dv), row by row so that the
 * lane accumulators stay in registers. lv, uv, dv: one network's values (interleaved complex). */
static NRK_INLINE void NRK_LU(const nrk_problem *p, const NRK_T *restrict lv, const NRK_T *restrict uv,
                              const NRK_T *restrict dv, NRK_T *restrict v)
{
    const int n = p->n;
    int i, h;
    for (i = 0; i < n; i++) {
        NRK_V *vi = (NRK_V *)(v + (size_t)i * 2 * NRK_L);
        CAT(NRK_LU, _row)(lv, p->lcol, p->lptr[i], p->lptr[i + 1], v, vi, vi + NRK_NH);
    }
    for (i = n - 1; i >= 0; i--) {
        NRK_V *vi = (NRK_V *)(v + (size_t)i * 2 * NRK_L);
        const NRK_T dr = dv[2 * i], di = dv[2 * i + 1];
        CAT(NRK_LU, _row)(uv, p->ucol, p->uptr[i], p->uptr[i + 1], v, vi, vi + NRK_NH);
        for (h = 0; h < NRK_NH; h++) {
            const NRK_V ar = vi[h], ai = vi[NRK_NH + h];
            vi[h] = ar * dr - ai * di;
            vi[NRK_NH + h] = ar * di + ai * dr;
        }
    }
}
